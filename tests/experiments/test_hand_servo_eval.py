"""``durablevs.experiments.hand_servo_eval``: the pieces it is built of and its markdown section."""

import numpy as np

from durablevs.experiments.hand_servo_eval import BASELINE, hand_calibration, section, stats, target_median_errors
from durablevs.sim.zoo_hand import make_hand_cell


def test_calibration_is_off_by_the_requested_amounts():
    cell = make_hand_cell("ur5", 0, "hand")
    cal = hand_calibration(cell, 0.01, 0.005, 0.5, seed=2)
    a = cell.true_arrays()
    np.testing.assert_allclose(np.abs(cal.K[:, :2] / a["K"][:, :2] - 1), 0.01, rtol=1e-9)
    T_ee_cam, T_ee_cam_cal = np.linalg.inv(a["T_cam_world"][0]), np.linalg.inv(cal.T_cam[0])
    assert abs(np.linalg.norm(T_ee_cam[:3, 3] - T_ee_cam_cal[:3, 3]) - 0.005) < 1e-9  # the hand-eye transform
    np.testing.assert_allclose(cal.p, a["p_ee"])  # the board where it was measured
    assert cal.camera_mount == "H"


def test_errors_are_measured_by_the_cell_itself():
    cell = make_hand_cell("ur5", 0, "hand")
    q, uv = cell.target_views(2, 1)
    np.testing.assert_allclose(target_median_errors(cell.project, q, uv), 0.0, atol=1e-9)
    assert (target_median_errors(cell.project, q + 0.01, uv) > 0.1).all()
    s = stats([1.0, np.nan, 3.0])
    assert s["median"] == 2.0 and s["count"] == 2


def test_section_renders_every_method_and_the_learned_row():
    m = {"converged_count": 49, "final_true_error_px": {"median": 0.2, "p95": 0.4}}
    inf = {"noisy_views_px": {"median": 0.18, "p95": 0.37}, "exact_views_px": {"median": 0.0},
           "learned_noisy_views_px": {"median": 0.21, "p95": None}}
    res = {"rig": "hand", "cells_per_robot": 5, "noise_px": 0.4, "converged_px": 0.5, "learned": True,
           "train_samples": 50, "seconds": 60.0, "command": "dvs hand-servo-eval --learned",
           "calibration_error": {"focal": 0.01, "trans_m": 0.005, "rot_deg": 0.5},
           "robots": {"ur5": {"targets": 50, "inference": inf, "methods": {"dvs": m, "dvs-learned": m, BASELINE: m},
                              "paired": {"dvs": {"at_or_below_baseline": 0.6}}}}}
    md = section(res)
    assert "| ur5 | 0.180 / 0.370 |" in md and "learned model: 0.210 / - |" in md
    assert md.count("49/50") == 3 and "60%" in md and "`dvs hand-servo-eval --learned`" in md
