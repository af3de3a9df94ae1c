"""The eye-in-hand comparison (issue 20): the OpenCV baseline on a known answer and our scoring on the true model."""

import numpy as np

from durablevs.core.model import DVSModel
from durablevs.experiments.handeye_hand_eval import opencv_eye_in_hand, run_cell, section, summarize
from durablevs.sim.zoo_hand import make_hand_cell


def _true_model(cell):
    a = cell.true_arrays()
    return DVSModel.from_arrays(a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"],
                                camera_mount=a["camera_mount"], feature_mount=a["feature_mount"])


def test_opencv_eye_in_hand_recovers_the_mount_on_clean_data():
    cell = make_hand_cell("ur5", 1)
    ds = cell.dataset(20, 5, noise=0.0)
    X, T_bb, info = opencv_eye_in_hand(cell, ds, cell.K_true[0])
    assert info["views"] == 20
    assert np.abs(X - cell.T_ee_cam).max() < 1e-6
    assert np.abs(T_bb - np.eye(4)).max() < 1e-6  # the board frame is the world frame


def test_scores_of_the_true_model_are_zero_and_the_baseline_is_scored():
    cell = make_hand_cell("iiwa7", 0)
    r = run_cell("iiwa7", 0, 30, model=_true_model(cell))
    assert max(r["ours"].values()) < 1e-9
    b = r["opencv_true_K"]
    assert 0 < b["corner_mm"] < 5 and b["views"] == 30
    # 2 % off intrinsics hurt the classic pipeline: its corners are worse than with the true ones
    assert r["opencv_nominal_K"]["corner_mm"] > b["corner_mm"]
    s = summarize([r])
    assert s[0]["ours_le_opencv_true_K"]["corner_mm"] == 1
    assert "| iiwa7 | 1 | OpenCV, true K |" in section({"command": "x", "noise_px": 0.4, "summary": s})
