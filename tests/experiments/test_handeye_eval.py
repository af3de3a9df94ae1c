"""The hand-eye comparison's parts: OpenCV's hand-eye on exact data recovers the truth, the gauge-free numbers
do not change with the base frame's turn about / slide along joint 1's axis, and the report renders."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from durablevs.experiments.handeye_eval import GOALS, checks, gauge_free, opencv_handeye, section, summarize
from durablevs.sim.zoo import make_zoo_cell


def test_opencv_handeye_exact_on_noise_free_data():
    cell = make_zoo_cell("ur5", 2, 1, marker_size=0.04)
    ds = cell.dataset(25, 1, 0.0)
    T_cb, T_fm, info = opencv_handeye(cell, ds, cell.K_true)
    assert np.abs(T_cb - cell.T_cam_world @ cell.T_world_base).max() < 1e-6
    h = 0.02
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    for k, T in T_fm.items():
        assert np.abs(sq @ T[:3, :3].T + T[:3, 3] - cell.p_flange[4 * k : 4 * k + 4]).max() < 1e-6
    assert len(info["views"]) == 2


def test_gauge_free_numbers_ignore_the_base_turn_and_height():
    r = np.random.default_rng(0)
    T = np.stack([np.eye(4)] * 2)
    T[:, :3, :3] = Rotation.random(2, random_state=1).as_matrix()
    T[:, :3, 3] = r.normal(0, 1, (2, 3))
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("z", 0.7).as_matrix()
    G[2, 3] = 0.3
    a, b = gauge_free(T), gauge_free(G @ T)
    assert a["cam_cam_distance"] == pytest.approx(b["cam_cam_distance"], abs=1e-12)
    assert np.allclose(a["R_c0_c1"], b["R_c0_c1"], atol=1e-12)
    assert np.allclose(a["axis_distance"], b["axis_distance"], atol=1e-12)
    assert np.allclose(a["axis_angle"], b["axis_angle"], atol=1e-9)
    assert a["axis_distance"][0] == pytest.approx(np.linalg.norm(T[0, :2, 3]))
    T2 = T.copy()
    T2[1] = T[0]  # camera 1 = camera 0
    assert gauge_free(T2)["cam_cam_distance"] == 0.0


def test_summary_checks_and_section():
    def row(fam, seed, ours, cv):
        e = lambda v: {"cam_cam_distance_mm": v, "cam_cam_rotation_deg": v / 10, "axis_distance_mm": [v, v],  # noqa: E731
                       "axis_angle_deg": [v / 10, 0.0], "marker_cam_mm": v / 2}
        return {"family": fam, "seed": seed, "ours": e(ours), "opencv_nominal": e(cv), "opencv_true": e(cv)}

    rows = [row("ur5", s, 1.0, 5.0 if s else 0.5) for s in range(20)]
    s = summarize(rows)
    assert s[0]["better_than_opencv_nominal"]["cam_cam_distance_mm"] == 19
    c = {x["quantity"]: x for x in checks(s)}
    assert set(c) == set(GOALS) and all(x["passed"] for x in c.values())
    rows[3]["ours"]["cam_cam_distance_mm"] = 50.0  # a second cell worse than OpenCV: 18/20 still passes
    assert {x["quantity"]: x for x in checks(summarize(rows))}["cam_cam_distance_mm"]["passed"]
    rows[4]["ours"]["cam_cam_distance_mm"] = 50.0  # a third: 17/20
    assert not {x["quantity"]: x for x in checks(summarize(rows))}["cam_cam_distance_mm"]["passed"]
    text = section({"config": {"cells": 20, "cameras": 2, "marker_size_m": 0.04, "samples": 50, "noise_px": 0.4,
                               "test_joints": 100}, "summary": s, "checks": checks(s), "seconds": 60.0})
    assert "| ur5 | camera-camera distance (mm) | 1.00 | 5.00 | 5.00 |" in text  # medians: ours, OpenCV x 2
    assert "| ur5 | camera-camera distance (mm) | 19/20 | 19/20 |" in text  # ours <= OpenCV nominal / true K


def test_oracle_refinement_recovers_the_truth_on_exact_data():
    """Stage c started at the truth on noise-free pixels (true K as the nominal one) stays at the truth."""
    from durablevs.experiments.handeye_eval import KNOWN_K_PRIOR, held_out, known_k, model_errors, oracle_fit

    cell = make_zoo_cell("ur5", 2, 1, marker_size=0.04)
    ds = known_k(cell.dataset(15, 1, 0.0), cell)
    model, info = oracle_fit(cell, ds, KNOWN_K_PRIOR)
    e = model_errors(model, held_out(cell, 1))
    assert e["cam_cam_distance_mm"] < 1e-3 and e["cam_cam_rotation_deg"] < 1e-4 and e["marker_cam_mm"] < 1e-3


def test_crb_scales_with_the_noise_and_the_prior_bias_vanishes_at_the_truth():
    from durablevs.experiments.handeye_eval import LEARN_PRIOR, crb_prediction, known_k

    cell = make_zoo_cell("ur5", 2, 1, marker_size=0.04)
    ds = cell.dataset(15, 1, 0.0)
    a, b = crb_prediction(cell, ds, 0.4, LEARN_PRIOR, seed=1), crb_prediction(cell, known_k(ds, cell), 0.1,
                                                                              LEARN_PRIOR, seed=1)
    assert a["cam_cam_distance_sigma_mm"] > 0 and a["bias_cam_cam_distance_mm"] > 1e-3  # nominal K is 2 % off
    # prior centred on the truth: only the DH-offset prior's tiny pull is left
    assert b["bias_cam_cam_distance_mm"] < 1e-3 * a["bias_cam_cam_distance_mm"]
    assert b["bias_marker_cam_mm"] < 1e-3 * a["bias_marker_cam_mm"]
    # C = sigma^2 (J^T J + W)^+: a quarter of the noise, a quarter of the std (W differs by the 2 % K shift only)
    assert b["cam_cam_distance_sigma_mm"] == pytest.approx(a["cam_cam_distance_sigma_mm"] / 4, rel=0.03)


def test_diagnosis_summary_and_section():
    from durablevs.experiments.handeye_eval import diagnosis_section, merge_diagnosis

    e = lambda v: {"cam_cam_distance_mm": v, "cam_cam_rotation_deg": v / 10, "marker_cam_mm": 2 * v}  # noqa: E731
    rows = [{"family": "ur5", "seed": s, "ours": e(1.0 + s)} for s in range(3)]
    r = {"rows": rows}
    for s in range(3):
        merge_diagnosis(r, "ur5", s, {"base": {"oracle": e(1.0 + s if s else 3.0)},
                                      "known_K": {"oracle": e(0.1), "ours": e(0.2)}})
    ds = r["diagnosis_summary"]
    assert ds["base"]["ours_at_oracle"]["cam_cam_distance_mm"] == 2 and ds["base"]["pairs"] == 3
    assert ds["base"]["oracle"]["cam_cam_distance_mm"] == 3.0 and ds["base"]["ours"]["cam_cam_distance_mm"] == 2.0
    assert ds["known_K"]["ours"]["marker_cam_mm"] == pytest.approx(0.4)
    text = diagnosis_section(r)
    assert "| known intrinsics | 3 | 0.10 / 0.20 | 0.010 / 0.020 | 0.20 / 0.40 | n/a |" in text
    assert "distance 2/3" in text and "| known intrinsics | 3 |" in text
