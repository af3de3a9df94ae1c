"""dvs bench (Table II): the JSON contract, the timed rows are the library's own code paths, the start-up row."""

import json

import pytest

from durablevs import cli
from durablevs.experiments import bench as bn
from durablevs.experiments import paper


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
        from durablevs.sim.synthetic import make_synthetic_cell

        calls.append(method)
        return L.LearnResult(make_synthetic_cell("ur5", 2, seed).true_model())

    class Done:
        returncode = 0

    cli_runs = []
    monkeypatch.setattr(L, "learn", fake_learn)
    monkeypatch.setattr(bn.subprocess, "run", lambda cmd, **kw: cli_runs.append(cmd) or Done())
    b = bn.bench(2, learn_repeats=2, lbfgs_learn_repeats=1, skip=("forward_kinematics", "forward_camera_feature",
                 "forward_full_model", "gradient_full_model", "gradient_kinematics", "gradient_camera_feature", "infer",
                 "startup"))
    # ur5 row: one warm-up + 2 for ours, none for the reference; zoo row: one warm-up + 2
    assert calls.count("dvs") == 6 and calls.count("lbfgs") == 1
    assert b["queries"]["learn_50_samples"]["test_error_px"] > 0
    assert b["speedup"]["learn_50_samples"] > 0
    zoo = b["queries"]["learn_50_samples_zoo"]
    assert len(cli_runs) == 2 and all(c[-4] == "learn" and c[-2] == "--out" for c in cli_runs)
    assert zoo["cli_returncode"] == 0 and zoo["cli_wall_s"] >= 0 and zoo["test_error_over_floor"] > 0
    md = bn.bench_markdown(b)
    assert "Learn from 50 samples" in md and "less than a minute" in md and "zoo random6" in md


def test_bench_bad_skip_is_one_line():
    assert cli.main(["bench", "--skip", "nonsense"]) == 2


def test_bench_times_the_library_functions(bench_json):
    b = bench_json
    impl = {row: b["queries"][row]["implementation"] for row in b["queries"] if "implementation" in b["queries"][row]}
    assert "durablevs.inference.pose.infer_pose" in impl["infer_pose_from_image"]
    assert "durablevs.inference.joints.infer_joints" in impl["infer_joints_from_image"]
    for row in ("forward_kinematics", "gradient_full_model", "gradient_kinematics", "gradient_camera_feature"):
        assert any("durablevs.core.kernels" in v for v in b["queries"][row]["variants"])
    assert "not available" not in json.dumps(b)


def test_startup_row(monkeypatch):
    """The start-up row runs each CLI command as a subprocess and reports the median against the target."""
    calls = []

    class Done:
        returncode = 0

    monkeypatch.setattr(bn.subprocess, "run", lambda cmd, **kw: calls.append(cmd) or Done())
    s = bn.startup_times(3)
    assert len(calls) == 6 and calls[0][1:] == ["-m", "durablevs.cli", "--help"]
    assert calls[-1][-2:] == ["learn", "--help"]
    assert s["target_s"] == 0.3 and s["cli_help"]["repeats"] == 3 and s["cli_learn_help"]["median_s"] >= 0
    md = bn.bench_markdown({"queries": {}, "reference": {}, "speedup": {}, "vs_paper": {}, "startup": s})
    assert "Process start-up" in md and "learn --help" in md


def test_bench_skips_the_start_up_row_on_request(capsys):
    assert cli.main(["bench", "--json", "--repeats", "1", "--skip", "learn,infer,startup"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert "startup" not in b


def test_bench_json_has_the_start_up_row(bench_json):
    s = bench_json["startup"]
    assert s["target_s"] == 0.3
    for row in ("cli_help", "cli_learn_help"):
        assert s[row]["returncode"] == 0 and s[row]["median_s"] > 0
