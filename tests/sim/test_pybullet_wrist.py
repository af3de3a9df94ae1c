"""PyBullet wrist-camera cells: the hand camera follows the flange, the board is detected, the mounts are written."""

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")

from durablevs.cli.main import main  # noqa: E402
from durablevs.core.errors import DVSError  # noqa: E402
from durablevs.core.geometry import np_inv  # noqa: E402
from durablevs.sim.pybullet.client import URDFKinematics  # noqa: E402
from durablevs.sim.pybullet.robots import robot_specs  # noqa: E402
from durablevs.sim.pybullet.wrist import MIN_BOARD_MARKERS, WristCameraCell, collect_wrist_dataset  # noqa: E402

pytestmark = pytest.mark.sim

SMALL = dict(image_size=(160, 120), supersample=2)


@pytest.fixture(scope="module")
def xarm():
    cell = WristCameraCell("xarm6", **SMALL)
    yield cell
    cell.close()


def _project(K4, T_cam_world, p_world):
    """cv2.projectPoints of p_world (N, 3): an independent projection, (N, 2)."""
    import cv2

    fx, fy, cx, cy = K4
    Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    uv, _ = cv2.projectPoints(p_world, cv2.Rodrigues(T_cam_world[:3, :3])[0], T_cam_world[:3, 3].copy(), Km, None)
    return uv.reshape(-1, 2)


def test_wrist_camera_moves_with_the_flange(xarm):
    """At two joint configurations the detected board corners sit where the flange pose (from a separate
    kinematics client) times the fixed T_ee_cam projects them, and the view has moved between the two."""
    spec = robot_specs()["xarm6"]
    kin = URDFKinematics(spec.urdf, spec.ee_link)
    truth = xarm.true_params()
    board = truth["board_corners_world"]
    seen = []
    try:
        for q in (xarm.home, xarm.home + np.array([0.08, -0.05, 0.04, 0.1, -0.06, 0.5])):
            xarm.command_joints(q)
            px = xarm.observe()[0]
            assert xarm.board_detected(px[None]) >= MIN_BOARD_MARKERS
            T_cam_world = np_inv(kin.pose(q) @ truth["true_T_ee_cam"])
            uv = _project(xarm.true_intrinsics[0], T_cam_world, board)
            ok = np.isfinite(px).all(-1)
            assert ok.sum() >= 4 * MIN_BOARD_MARKERS
            err = np.linalg.norm(px[ok] - uv[ok], axis=-1)  # 160 x 120 px: small markers, ~0.5 px noise
            assert np.median(err) < 0.6 and err.max() < 2.0
            seen.append(px)
    finally:
        kin.close()
        xarm.command_joints(xarm.home)
    both = np.isfinite(seen[0]).all(-1) & np.isfinite(seen[1]).all(-1)
    assert np.linalg.norm(seen[0][both] - seen[1][both], axis=-1).min() > 3.0


def test_board_lies_on_the_table_at_the_asked_distance(xarm):
    corners = xarm.true_params()["board_corners_world"]
    assert corners.shape == (4 * 6, 3)
    assert np.abs(corners[:, 2] - corners[0, 2]).max() < 1e-9 and 0 < corners[0, 2] < 0.01
    eye = np_inv(xarm.true_T_cam_world[0])[:3, 3]
    d = np.linalg.norm(corners.mean(0) - eye)
    assert 0.3 <= d <= 0.7


def test_collection_keeps_only_views_of_the_board_and_writes_the_mounts(xarm):
    d = collect_wrist_dataset(xarm, 3, seed=2)
    T, c, m = 3, 1, 24
    assert d["pixels"].shape == (T, c, m, 2) and d["true_T_world_ee"].shape == (T, 4, 4)
    assert str(d["camera_mount"]) == "H" and str(d["feature_mount"]) == "W" * m
    seen = np.isfinite(d["pixels"][:, 0]).all(-1).reshape(T, -1, 4).all(-1)
    assert (seen.sum(1) >= MIN_BOARD_MARKERS).all()
    # the world-fixed board: the same corners in every sample, and they are the W rows of true_p_ee
    np.testing.assert_allclose(d["true_p_world"], np.broadcast_to(d["true_p_ee"], (T, m, 3)), atol=1e-12)
    np.testing.assert_allclose(d["true_T_cam_world"][0], np_inv(d["true_T_ee_cam"]), atol=1e-12)


def test_mixed_rig_orders_the_hand_camera_and_the_flange_markers_first():
    with WristCameraCell("xarm6", fixed_cameras=1, ee_markers=2, board_markers=4, **SMALL) as cell:
        assert cell.camera_mount == "HW" and cell.feature_mount == "E" * 8 + "W" * 16
        assert cell.marker_ids[:2] == [0, 1] and cell.marker_ids[2:] == [10, 11, 12, 13]
        p_ee = cell.true_params()["true_p_ee"]
        corners = cell.marker_corners_world()
        T = cell.T_world_ee()
        np.testing.assert_allclose(corners[:8], p_ee[:8] @ T[:3, :3].T + T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(corners[8:], p_ee[8:], atol=1e-12)
        # the fixed camera keeps its pose when the arm moves; the hand camera does not
        T0 = cell.true_T_cam_world.copy()
        cell.command_joints(cell.home + 0.05)
        np.testing.assert_array_equal(cell.true_T_cam_world[1], T0[1])
        assert np.abs(cell.true_T_cam_world[0] - T0[0]).max() > 1e-3


def test_bad_wrist_cells_raise():
    with pytest.raises(DVSError, match="fixed cameras need markers"):
        WristCameraCell("xarm6", fixed_cameras=1, ee_markers=0)
    with pytest.raises(DVSError, match="0.25-0.8 m"):
        WristCameraCell("xarm6", board_distance=2.0)


def test_dvs_collect_hand_camera_writes_a_valid_dataset(tmp_path, capsys):
    from durablevs.io.dataset import load_dataset

    out = tmp_path / "wrist.npz"
    rc = main(["collect", "--env", "panda", "--hand-camera", "--samples", "2", "--width", "160", "--height", "120",
               "--board-markers", "4", "--out", str(out), "--json", "--quiet"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["camera_mount"] == "H" and summary["board_markers_seen_min"] >= MIN_BOARD_MARKERS
    z = np.load(out)
    assert str(z["camera_mount"]) == "H" and str(z["feature_mount"]) == "W" * 16
    d = load_dataset(str(out))
    assert d.joints.shape == (2, 7) and d.pixels.shape == (2, 1, 16, 2)
    assert d.camera_mounts == "H" and d.feature_mounts == "W" * 16 and d.mounted


@pytest.mark.parametrize("argv", [
    ["--fixed-cameras", "1"],
    ["--hand-camera", "--fixed-cameras", "9"],
    ["--hand-camera", "--active"],
    ["--hand-camera", "--board-markers", "0"],
])
def test_dvs_collect_hand_camera_bad_input(tmp_path, capsys, argv):
    out = tmp_path / "x.npz"
    rc = main(["collect", "--env", "xarm6", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("dvs: error:")
    assert not out.exists()
