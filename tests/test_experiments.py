"""dvs bench / reproduce: the JSON contract, tiny runs of Table I, the fast-path kernels and the results page."""

import json
import os

import numpy as np
import pytest
import torch

from durablevs import cli
from durablevs.experiments import bench as bn
from durablevs.experiments import common
from durablevs.experiments import paper
from durablevs.experiments import report
from durablevs.experiments import table1 as t1
from durablevs.core.geometry import se3_exp
from durablevs.core.model import cameras, structure


# ---------------------------------------------------------------------------------------------------
# the numpy kernels of the bench agree with autograd


def _pose_setup(ur5_cell):
    model = ur5_cell.true_model()
    P = model.params()
    q = torch.as_tensor(ur5_cell.robot.home)
    with torch.no_grad():
        T = model.kinematics(q)
    return P, T


def test_np_camera_feature_matches_the_model(ur5_cell):
    P, T = _pose_setup(ur5_cell)
    with torch.no_grad():
        uv = cameras(structure(T, P.p_ee), P.K, P.T_cam_world)[0].numpy()
    got = bn.np_camera_feature(T.numpy()[None], P.p_ee.numpy(), P.K.numpy(), P.T_cam_world.numpy())[0]
    np.testing.assert_allclose(got, uv, atol=1e-9)


def test_np_pose_pixel_jacobian_matches_jacfwd(ur5_cell):
    from torch.func import jacfwd

    P, T = _pose_setup(ur5_cell)
    f = lambda d: cameras(structure(T @ se3_exp(d), P.p_ee), P.K, P.T_cam_world)[0]  # noqa: E731
    J = jacfwd(f)(torch.zeros(6, dtype=torch.float64)).numpy()
    uv, Jn = bn.np_pose_pixel_jacobian(T.numpy(), P.p_ee.numpy(), P.K.numpy(), P.T_cam_world.numpy())
    np.testing.assert_allclose(uv, f(torch.zeros(6, dtype=torch.float64)).detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(Jn, J, rtol=1e-7, atol=1e-6)


def test_np_pose_loss_gradient_matches_autograd(ur5_cell):
    from durablevs.core.model import fk

    model = ur5_cell.true_model()
    P = model.params()
    q0 = ur5_cell.robot.home + 0.1
    with torch.no_grad():
        Tg = fk(torch.as_tensor(ur5_cell.robot.home - 0.2), P.T_world_base, P.dh).numpy()
    q = torch.as_tensor(q0).requires_grad_()
    T = fk(q, P.T_world_base, P.dh)
    ((T[:3, :] - torch.as_tensor(Tg[:3, :])) ** 2).sum().backward()
    # geometric Jacobian by central differences of the pose (linear: origin; angular: vee(dR R^T))
    eps = 1e-6
    J = np.zeros((6, 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = eps
        with torch.no_grad():
            Tp = fk(torch.as_tensor(q0 + d), P.T_world_base, P.dh).numpy()
            Tm = fk(torch.as_tensor(q0 - d), P.T_world_base, P.dh).numpy()
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * eps) @ T.detach().numpy()[:3, :3].T
        J[3:, i] = [W[2, 1], W[0, 2], W[1, 0]]
    g = bn.np_pose_loss_gradient(T.detach().numpy(), J, Tg)
    np.testing.assert_allclose(g, q.grad.numpy(), rtol=1e-5, atol=1e-7)


def test_time_call_counts_and_warms_up():
    calls = []
    st = common.time_call(lambda i: calls.append(i), 5, warmup=2)
    assert calls == [0, 1, 0, 1, 2, 3, 4]
    assert st["repeats"] == 5 and 0 <= st["min_s"] <= st["median_s"] <= st["p95_s"]


# ---------------------------------------------------------------------------------------------------
# dvs bench


@pytest.fixture(scope="module")
def bench_json():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["bench", "--json", "--repeats", "2", "--skip", "learn"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_bench_json_has_the_exact_keys(bench_json):
    b = bench_json
    assert {"queries", "reference", "speedup"} <= set(b)
    for row in paper.TABLE2:
        assert row in b["queries"]
        assert "median_s" in b["queries"][row]
    assert b["queries"]["learn_50_samples"]["status"] == "skipped"
    timed = [r for r in paper.TABLE2 if r != "learn_50_samples"]
    for row in timed:
        assert row in b["reference"] and b["reference"][row]["median_s"] > 0
        if b["queries"][row]["median_s"] is None:  # inference before durablevs.inference.infer exists
            assert b["queries"][row]["status"] == "not available" and row.startswith("infer")
        else:
            assert b["queries"][row]["median_s"] > 0
            assert b["speedup"][row] == pytest.approx(b["reference"][row]["median_s"] / b["queries"][row]["median_s"])
    # every gradient implementation computes the same gradient
    for row in ("gradient_full_model", "gradient_kinematics", "gradient_camera_feature"):
        diffs = b["queries"][row]["max_abs_difference_to_autograd"]
        assert len(diffs) >= 2 and max(diffs.values()) < 1e-6
    assert b["setup"]["n"] == 6 and b["setup"]["m"] == 12 and b["setup"]["c"] == 2


def test_bench_learning_rows(monkeypatch):
    """The learning rows with a stand-in learner (the real L-BFGS reference takes minutes)."""
    import durablevs.learning.learn as L

    calls = []

    def fake_learn(ds, method="dvs", seed=0, **kw):
        from durablevs.sim.synthetic import make_cell

        calls.append(method)
        return L.LearnResult(make_cell("ur5", 2, seed).true_model())

    monkeypatch.setattr(L, "learn", fake_learn)
    b = bn.bench(2, learn_repeats=2, lbfgs_learn_repeats=1, skip=("forward_kinematics", "forward_camera_feature",
                 "forward_full_model", "gradient_full_model", "gradient_kinematics", "gradient_camera_feature", "infer"))
    assert calls.count("dvs") == 3 and calls.count("lbfgs") == 1  # one warm-up for ours, none for the reference
    assert b["queries"]["learn_50_samples"]["test_error_px"] > 0
    assert b["speedup"]["learn_50_samples"] > 0
    md = bn.bench_markdown(b)
    assert "Learn from 50 samples" in md and "less than a minute" in md


def test_bench_bad_skip_is_one_line():
    assert cli.main(["bench", "--skip", "nonsense"]) == 2


# ---------------------------------------------------------------------------------------------------
# dvs reproduce table1


@pytest.fixture(scope="module")
def tiny_table1(tmp_path_factory):
    import contextlib
    import io

    out = tmp_path_factory.mktemp("t1")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["reproduce", "table1", "--sizes", "14", "--cells", "1", "--envs", "ur5-synthetic",
                       "--methods", "nn4,nofull,true", "--json", "--out", str(out)])
    assert rc == 0
    return json.loads(buf.getvalue()), out


def test_reproduce_table1_tiny(tiny_table1):
    t, out = tiny_table1
    assert {r["method"] for r in t["rows"]} == {"nn4", "nofull", "true"}
    by = {r["method"]: r for r in t["rows"]}
    assert by["true"]["test_px"]["mean"] == pytest.approx(0.5, abs=0.15)  # the 0.4 px noise floor
    assert by["nofull"]["test_px"]["mean"] < by["nn4"]["test_px"]["mean"]
    assert t["checks"][0]["env"] == "ur5-synthetic" and t["checks"][0]["samples"] == 14
    for f in ("table1.json", "table1.md", "table1_error_vs_samples.png"):
        assert os.path.getsize(out / f) > 0
    md = (out / "table1.md").read_text()
    assert "NN4" in md and "DVS-NoFull" in md and "true model (floor)" in md


def test_table1_markdown_quotes_the_paper():
    rows = []
    for m, v in (("dvs", 0.52), ("true", 0.5), ("nn2", 9.0)):
        rows.append({"env": "ur5-synthetic", "samples": 50, "method": m, "seconds_median": 1.0,
                     "test_px": t1._summary([v, v + 0.02]), "per_cell": [{"test": v}, {"test": v + 0.02}]})
    t = {"config": {"envs": ["ur5-synthetic"], "sizes": [50], "methods": ["nn2", "dvs", "true"], "cells": 2},
         "rows": rows}
    md = t1.table1_markdown(t)
    assert "(13.87)" in md and "(0.64)" in md  # the paper's NN2 and DVS at 50 samples, UR5 (sim)
    c = t1.table1_checks(rows)[0]
    assert c["dvs_within_1.1x_floor"] and c["dvs_5x_better_than_best_nn"] and c["best_nn"] == "nn2"


def test_reproduce_bad_input_is_one_line():
    assert cli.main(["reproduce", "table1", "--envs", "mars"]) == 2
    assert cli.main(["reproduce", "table1", "--methods", "nn1,magic"]) == 2
    assert cli.main(["reproduce", "nothing"]) == 2


def test_failed_fit_is_a_failure_not_a_crash(ur5_cell):
    from durablevs.io.dataset import Dataset

    te = ur5_cell.dataset(5, 3, 0.4)
    bad = Dataset(te.joints[:2], np.full((2, 2, 12, 2), np.nan))
    r = t1.run_method("dvs", bad, te, 0)
    assert r["test"] == float("inf") and "error" in r


# ---------------------------------------------------------------------------------------------------
# the results page, from stored parts (no rerun)


def test_results_page_from_stored_parts(tmp_path, tiny_table1, bench_json):
    t, _ = tiny_table1
    m = common.machine_info()
    store = {"table1": {"data": t, "seconds": 12.0, "command": "dvs reproduce table1 --quick", "quick": True,
                        "machine": m, "date": "2026-01-01 00:00"},
             "table2": {"data": bench_json, "seconds": 3.0, "command": "dvs bench --quick", "quick": True,
                        "machine": m, "date": "2026-01-01 00:00"}}
    (tmp_path / "results.json").write_text(json.dumps(common.jsonable(store)))
    res = report.results_page(str(tmp_path), parts=(), quick_cfg={}, full_cfg={})
    page = open(res["page"]).read()
    assert "## Table I" in page and "## Table II" in page and "took **12 s**" in page
    assert "paper (quoted" in page
    for f in ("table1_error_vs_samples.png", "table2_speed.png"):
        assert os.path.getsize(tmp_path / "figures" / f) > 0

