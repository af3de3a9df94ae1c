"""Robot / camera interfaces, the shared ArUco detector, random-action collection, examples/real_robot.py."""

import importlib.util
import os

import cv2
import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.hardware.collection import collect
from durablevs.hardware.interfaces import CameraRig, Cell, OpenCVCameraRig, Robot
from durablevs.io.dataset import load_dataset
from durablevs.vision.markers import detect_markers, marker_image

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "..", "examples", "real_robot.py")


def _scene(placements, size=(320, 240)):
    """Markers pasted fronto-parallel: placements [(id, x0, y0, side_px)] -> (BGR image, {id: corners (4, 2)})."""
    W, H = size
    img = np.full((H, W), 120, np.uint8)
    truth = {}
    for mid, x0, y0, side in placements:
        tex = marker_image(mid, bit_px=side // 10, white_bits=2)  # 10 bits across: 6 of marker, 2 white each side
        s = tex.shape[0]
        img[y0: y0 + s, x0: x0 + s] = tex
        b = 2 * (side // 10)  # black square from pixel x0+b to x0+s-b-1: its outline is at pixel edges
        lo, hi = -0.5 + b, s - b - 0.5
        truth[mid] = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]]) + [x0, y0]
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), truth


def test_detector_orders_features_by_given_ids_then_corner():
    img, truth = _scene([(3, 20, 30, 80), (1, 150, 60, 100)])
    pix = detect_markers(img, [1, 2, 3])
    assert pix.shape == (12, 2)
    np.testing.assert_allclose(pix[0:4], truth[1], atol=0.3)
    assert np.isnan(pix[4:8]).all()  # id 2 absent
    np.testing.assert_allclose(pix[8:12], truth[3], atol=0.3)


def test_duplicate_marker_ids_are_not_guessed():
    img, _ = _scene([(0, 20, 30, 80), (0, 170, 60, 80)])
    assert np.isnan(detect_markers(img, [0])).all()


class _Frames:
    """A stand-in for cv2.VideoCapture."""

    def __init__(self, image):
        self.image = image

    def read(self):
        return True, self.image


def test_opencv_camera_rig_with_capture_objects():
    img, truth = _scene([(0, 40, 40, 100)])
    rig = OpenCVCameraRig([_Frames(img), _Frames(img[:, ::-1].copy())], marker_ids=[0])
    assert isinstance(rig, CameraRig)
    pix = rig.observe()
    assert pix.shape == (2, 4, 2)
    np.testing.assert_allclose(pix[0], truth[0], atol=0.3)
    assert np.isnan(pix[1]).all()  # a mirror image is not a marker


def test_opencv_camera_rig_reads_files_and_reports_bad_devices(tmp_path):
    img, truth = _scene([(2, 60, 50, 90)])
    cv2.imwrite(str(tmp_path / "frame_000.png"), img)
    rig = OpenCVCameraRig([str(tmp_path / "frame_%03d.png")], marker_ids=[2])
    np.testing.assert_allclose(rig.observe()[0], truth[2], atol=0.3)
    rig.close()
    with pytest.raises(DVSError, match="could not be opened"):
        OpenCVCameraRig([str(tmp_path / "missing_%03d.png")], marker_ids=[2])


class _Arm:
    n_joints = 2
    joint_limits = np.array([[-1.0, 1.0], [-1.0, 1.0]])

    def __init__(self, encoders=True):
        self.q = np.zeros(2)
        self.encoders = encoders

    def read_joints(self):
        return self.q.copy() if self.encoders else None

    def command_joints(self, q):
        self.q = np.asarray(q, float)


class _Rig:
    """Sees its one feature only when joint 0 is positive."""

    def __init__(self, arm):
        self.arm = arm

    def observe(self):
        q = self.arm.q
        uv = np.array([[[100 * q[0], 100 * q[1]]]]) if q[0] > 0 else np.full((1, 1, 2), np.nan)
        return uv


@pytest.mark.parametrize("encoders", [True, False])
def test_collect_redraws_blind_samples_and_is_seeded(encoders):
    arm = _Arm(encoders)
    cell = Cell(arm, _Rig(arm))
    assert isinstance(arm, Robot)
    a = collect(cell, 20, home=np.zeros(2), spread=0.5, seed=4)
    b = collect(cell, 20, home=np.zeros(2), spread=0.5, seed=4)
    np.testing.assert_array_equal(a.joints, b.joints)
    assert (a.joints[:, 0] > 0).all() and a.rejected > 0
    assert np.isfinite(a.pixels).all()
    np.testing.assert_allclose(a.actions, np.diff(a.joints, axis=0))
    assert np.abs(a.joints).max() <= 0.5


def test_collect_needs_a_home_without_encoders():
    arm = _Arm(encoders=False)
    with pytest.raises(DVSError, match="home"):
        collect(Cell(arm, _Rig(arm)), 2)


def test_real_robot_example_runs_headless(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("real_robot_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "real.npz"
    assert mod.main(["--samples", "5", "--out", str(out)]) == 0
    d = load_dataset(str(out))
    assert d.joints.shape == (5, 6) and d.pixels.shape == (5, 2, 12, 2)
    assert d.observed.any(axis=(1, 2)).all()
    # the fake cameras' detections agree with the fake arm's geometry
    cell = mod.make_fake_cell()
    cam = cell.cameras._captures[0]
    cell.command_joints(mod.HOME)
    pix = cell.observe()[0]
    T = cam.T_cam_world @ cell.robot.T_world_ee()
    h = mod.MARKER_SIZE / 2
    corners = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])
    fx, fy, cx, cy = cam.K4
    for k, T_ee_marker in enumerate(cam.T_ee_marker):
        p = corners @ (T @ T_ee_marker)[:3, :3].T + (T @ T_ee_marker)[:3, 3]
        uv = np.c_[fx * p[:, 0] / p[:, 2] + cx, fy * p[:, 1] / p[:, 2] + cy]
        if np.isfinite(pix[4 * k]).all():
            np.testing.assert_allclose(pix[4 * k: 4 * k + 4], uv, atol=1.0)


def test_pybullet_cell_without_pybullet_says_what_to_install(monkeypatch, tmp_path, capsys):
    import sys

    from durablevs.cli.main import main
    from durablevs.sim.pybullet.cell import PyBulletCell

    monkeypatch.setitem(sys.modules, "pybullet", None)  # import pybullet now raises ImportError
    with pytest.raises(DVSError, match=r"durablevs\[sim\]"):
        PyBulletCell("ur5")
    assert main(["collect", "--samples", "2", "--out", str(tmp_path / "x.npz")]) == 2
    assert "durablevs[sim]" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
