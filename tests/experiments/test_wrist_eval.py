"""The wrist-camera evaluation: its projection reproduces the cell's truth, its ratios are gauge-free."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from durablevs.core.geometry import np_T  # noqa: E402
from durablevs.experiments import wrist_eval as we  # noqa: E402
from durablevs.sim.pybullet.wrist import WristCameraCell, collect_wrist_dataset  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def mixed():
    cell = WristCameraCell("xarm6", fixed_cameras=1, image_size=(160, 120))
    yield cell, collect_wrist_dataset(cell, 3, seed=1)
    cell.close()


def true_fk(cell):
    return lambda q: np.stack([we.true_fk(cell, x) for x in q])


def test_mounted_projection_of_the_truth_is_the_cells_true_pixels(mixed):
    cell, d = mixed
    tp = cell.true_params()
    uv = we.mounted_pixels(d["true_T_world_ee"], tp["true_p_ee"], tp["true_intrinsics"], tp["true_T_cam_world"],
                           cell.camera_mount, cell.feature_mount)
    ok = np.isfinite(d["true_pixels"]).all(-1)
    assert ok[:, 0].sum() >= 8 and ok[:, 1].sum() >= 4  # the hand camera sees the board, the fixed one the flange
    assert np.abs(uv[ok] - d["true_pixels"][ok]).max() < 1e-4


def test_geometry_ratios_are_one_for_the_truth_in_any_scale_and_catch_a_longer_lever(mixed):
    cell, _ = mixed
    tp = cell.true_params()
    fk = true_fk(cell)
    args = (cell.camera_mount, cell.feature_mount, cell.home)
    true = we.geometry(fk, tp["true_p_ee"], tp["true_intrinsics"], tp["true_T_cam_world"], *args)
    assert true["side"] == pytest.approx(0.05) and true["cam_to_last_axis"] == pytest.approx(0.075, abs=1e-6)
    s = 3.0  # the same rig in other units, with a world moved and turned
    T_w = np_T(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), np.array([0.2, -0.1, 0.3]))

    def fk_s(q):
        T = T_w @ fk(q)
        T[:, :3, 3] *= s
        return T

    Tc = tp["true_T_cam_world"].copy()
    Tc[:, :3, 3] *= s
    p = tp["true_p_ee"].copy()
    w = np.array([ch == "W" for ch in cell.feature_mount])
    p[w] = p[w] @ T_w[:3, :3].T + T_w[:3, 3]
    p *= s
    Tc[1] = tp["true_T_cam_world"][1] @ np.linalg.inv(T_w)  # the fixed camera sees the moved world
    Tc[1][:3, 3] *= s
    r = we.geometry_ratios(we.geometry(fk_s, p, tp["true_intrinsics"], Tc, *args), true)
    for k in ("board_pairs_worst", "cam_to_board", "cam_to_last_axis", "board_to_first_axis", "focal_worst"):
        assert r[k] == pytest.approx(1.0, abs=1e-6), k
    assert r["scale_m_per_unit"] == pytest.approx(1 / s)
    # the camera 1 cm further out on its bracket: the lever ratio says so
    Tc2 = tp["true_T_cam_world"].copy()
    T_ee_cam = tp["true_T_ee_cam"].copy()
    T_ee_cam[0, 3] += 0.01
    Tc2[0] = np.linalg.inv(T_ee_cam)
    r2 = we.geometry_ratios(we.geometry(fk, tp["true_p_ee"], tp["true_intrinsics"], Tc2, *args), true)
    assert r2["cam_to_last_axis"] == pytest.approx(0.085 / 0.075, rel=1e-3)


def test_data_stats_and_section(mixed):
    _, d = mixed
    st = we.data_stats(d)
    assert st["board_markers_seen"]["min"] >= 2 and st["detection_error_px"]["median"] < 1.0
    res = {"command": we.COMMAND, "pass_ratio": we.PASS_RATIO, "passed": 0, "learned_cells": 1,
           "rows": [{"env": "xarm6", "seed": 4, "camera_mount": "HW", "samples": 3, "data": st,
                     "learned": {"error": "RuntimeError: no hand-camera learner", "pass": False}}]}
    md = we.section(res)
    assert "| xarm6 | 4 | HW | 3 |" in md and "not learned" in md


def test_evaluation_projection_agrees_with_the_mounted_model():
    """``mounted_pixels`` (cv2.projectPoints, the evaluation's) and the model's own mounted predict agree on a
    random mixed rig (hand camera + fixed camera, ee + world features, a lens on the hand camera)."""
    from durablevs.core.geometry import look_at
    from durablevs.core.model import DVSModel

    rng = np.random.default_rng(3)
    dh = np.column_stack([rng.uniform(-1, 1, 6), rng.uniform(0, 0.3, 6), rng.uniform(0, 0.4, 6),
                          rng.choice([-np.pi / 2, 0, np.pi / 2], 6)])
    learned = we.learned_pixels  # the same path the evaluation takes for a learned model
    T_cam_ee = np.linalg.inv(np_T(np.eye(3), np.array([0.05, 0.0, 0.0])))
    p_ee = np.concatenate([rng.normal(0, 0.03, (4, 3)) + [0, 0, 0.1], rng.normal(0, 0.1, (8, 3)) + [0.5, 0, -0.3]])
    K = np.array([[600.0, 600, 320, 240], [500, 510, 300, 250]])
    dist = np.zeros((2, 8))
    dist[0, :2] = [-0.1, 0.02]
    T_fixed = look_at(np.array([1.5, 1.0, 1.0]), np.zeros(3), np.array([0, 0, 1.0]))
    model = DVSModel.from_arrays(np.eye(4), dh, p_ee, K, np.stack([T_cam_ee, T_fixed]), dist=dist,
                                 camera_mount="HW", feature_mount="E" * 4 + "W" * 8)
    q = rng.uniform(-0.5, 0.5, (5, 6))
    ours = learned(model, q, "HW", "E" * 4 + "W" * 8)
    theirs = model.predict_np(q)
    ok = np.isfinite(ours).all(-1) & np.isfinite(theirs).all(-1)
    assert ok.sum() > 20
    np.testing.assert_allclose(ours[ok], theirs[ok], atol=1e-6)


def test_demo_section_renders_the_committed_runs():
    import json
    import os

    path = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "eye_in_hand_pybullet_demo.json")
    md = we.demo_section(json.load(open(path)))
    assert "dvs demo --hand-camera --env xarm6" in md and md.count("\n| `dvs demo") == 2
