"""PyBullet cells: renderer pixel convention, detection vs analytic projection, collection, ``dvs collect``."""

import os

import numpy as np
import pytest

pytest.importorskip("pybullet")

from durablevs.cli.main import main  # noqa: E402
from durablevs.core.errors import DVSError  # noqa: E402
from durablevs.core.geometry import np_dh  # noqa: E402
from durablevs.io.dataset import load_dataset  # noqa: E402
from durablevs.sim.pybullet.cell import PyBulletCell  # noqa: E402
from durablevs.sim.pybullet.client import intrinsics_from_projection, projection_from_intrinsics, view_matrix  # noqa: E402
from durablevs.sim.pybullet.collection import collect_dataset  # noqa: E402
from durablevs.sim.pybullet.robots import ASSETS  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def ur5():
    cell = PyBulletCell("ur5", seed=0)
    yield cell
    cell.close()


def _edge_bias(s: int, axis: str) -> float:
    """Mean (estimated - true) position of a black half-plane's edge, over sub-pixel edge positions."""
    import cv2
    import pybullet as p

    W, H = 64, 48
    K4 = np.array([50.0, 52.0, 30.3, 22.7])  # off-centre principal point on purpose
    cid = p.connect(p.DIRECT)
    try:
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=[5, 5, 0.001], rgbaColor=[0, 0, 0, 1], physicsClientId=cid)
        body = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)
        proj = projection_from_intrinsics(K4, W, H, s)
        np.testing.assert_allclose(intrinsics_from_projection(proj, W, H, s), K4, atol=1e-9)
        view = view_matrix(np.eye(4))  # camera at the origin, OpenCV axes = world axes
        Z, errs = 2.0, []
        for f in np.arange(0.05, 1.0, 0.1):
            edge = (40.0 if axis == "u" else 30.0) + f  # OpenCV pixel coordinate of the edge
            if axis == "u":
                pos = [(edge - K4[2]) * Z / K4[0] + 5, 0, Z]
            else:
                pos = [0, (edge - K4[3]) * Z / K4[1] + 5, Z]
            p.resetBasePositionAndOrientation(body, pos, [0, 0, 0, 1], physicsClientId=cid)
            rgba = p.getCameraImage(W * s, H * s, view, proj, shadow=0, lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0,
                                    renderer=p.ER_TINY_RENDERER, physicsClientId=cid)[2]
            g = np.asarray(rgba, np.uint8).reshape(H * s, W * s, 4)[..., 0]
            if s > 1:
                g = cv2.resize(g, (W, H), interpolation=cv2.INTER_AREA)
            dark = 1.0 - g.astype(float) / 255.0
            line = dark[H // 3] if axis == "u" else dark[:, W // 3]
            # pixel i covers [i - 1/2, i + 1/2]: the dark length from the edge to the far border is N - 1/2 - edge
            estimated = len(line) - 0.5 - line.sum()
            errs.append(estimated - edge)
        return float(np.mean(errs)), float(np.max(np.abs(errs)))
    finally:
        p.disconnect(cid)


@pytest.mark.parametrize("s", [1, 2])
def test_renderer_pixel_convention(s):
    """The true camera (with TinyRenderer's measured (+1/2, -1/2) px shift corrected) puts edges where the
    OpenCV convention says; without the correction the bias would be 1/2 px on each axis."""
    for axis in "uv":
        bias, worst = _edge_bias(s, axis)
        assert abs(bias) < 0.06, (axis, s, bias)
        assert worst <= 0.5 / s + 1e-6, (axis, s, worst)


def test_own_ur5_urdf_follows_its_dh_table(ur5):
    d = [0.089159, 0, 0, 0.10915, 0.09465, 0.0823]
    a = [0, -0.425, -0.39225, 0, 0, 0]
    alpha = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = rng.uniform(-3, 3, 6)
        ur5.command_joints(q)
        T = np.eye(4)
        for i in range(6):
            T = T @ np_dh(q[i], d[i], a[i], alpha[i])
        np.testing.assert_allclose(ur5.T_world_ee(), T, atol=1e-5)
        np.testing.assert_allclose(ur5.read_joints(), q, atol=1e-12)
    ur5.command_joints(ur5.home)


def test_cell_renders_markers_and_detects_them_at_home(ur5):
    ur5.command_joints(ur5.home)
    pix = ur5.observe()
    images = ur5.last_images
    assert images.shape == (2, 480, 640, 3) and images.dtype == np.uint8
    assert pix.shape == (2, 12, 2)
    seen = np.isfinite(pix).all(-1).reshape(2, 3, 4).all(-1)  # (c, K)
    assert seen.any(1).all(), "every camera sees a marker at home"
    for i in range(2):  # the image really has a black-and-white marker where it was detected
        k = int(np.argmax(seen[i]))
        u, v = pix[i, 4 * k: 4 * k + 4].mean(0).astype(int)
        patch = images[i, v - 6: v + 7, u - 6: u + 7].mean(-1)
        assert patch.min() < 40 and patch.max() > 120  # black vs (shaded) white


def test_detections_match_the_analytic_projection(ur5):
    rng = np.random.default_rng(1)
    errs, hit, visible = [], 0, 0
    for _ in range(4):
        q = ur5.home + rng.uniform(-1, 1, 6) * ur5.spread * 0.5
        ur5.command_joints(q)
        pix = ur5.observe()
        true = ur5.true_pixels()
        vis = np.isfinite(true).all(-1)
        det = np.isfinite(pix).all(-1)
        visible += vis.sum()
        hit += (vis & det).sum()
        e = np.linalg.norm(pix - true, axis=-1)[vis & det]
        errs.append(e)
        # corners 0..3 of each marker go around it in the image (OpenCV order TL, TR, BR, BL, clockwise)
        for i, k in zip(*np.where(vis.reshape(2, 3, 4).all(-1))):
            c = true[i, 4 * k: 4 * k + 4]
            area = 0.5 * np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
            assert area > 0
    e = np.concatenate(errs)
    assert visible >= 8 and hit == visible
    assert e.max() < 1.5 and np.mean(e) < 0.6, (e.mean(), e.max())
    assert np.percentile(e, 90) < 1.0
    ur5.command_joints(ur5.home)


def test_true_pixels_for_other_joints_leave_the_state_alone(ur5):
    ur5.command_joints(ur5.home)
    q = ur5.home + 0.1
    p1 = ur5.marker_corners_world(q)
    np.testing.assert_allclose(ur5.read_joints(), ur5.home, atol=1e-12)
    ur5.command_joints(q)
    np.testing.assert_allclose(ur5.marker_corners_world(), p1, atol=1e-12)
    uv = ur5.true_pixels(mask=False)
    assert np.isfinite(uv).all()
    ur5.command_joints(ur5.home)


def test_nominal_intrinsics_are_a_few_percent_off(ur5):
    true, nom = ur5.true_intrinsics, ur5.nominal_intrinsics
    np.testing.assert_allclose(np.abs(nom[:, :2] / true[:, :2] - 1), 0.02, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(nom[:, 2:] - true[:, 2:], axis=1), 3.0, atol=1e-9)
    np.testing.assert_allclose(true[:, 2:], [[319.5, 239.5]] * 2)  # the image centre, OpenCV convention


def test_collection_is_deterministic_and_follows_the_dataset_format(tmp_path):
    outs = []
    for _ in range(2):
        with PyBulletCell("xarm6", seed=3) as cell:
            outs.append(collect_dataset(cell, 3, seed=5, images_dir=str(tmp_path / "img")))
    a, b = outs
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    T, n, c, m = 3, 6, 2, 12
    assert a["joints"].shape == (T, n) and a["pixels"].shape == (T, c, m, 2) and a["actions"].shape == (T - 1, n)
    assert a["true_pixels"].shape == (T, c, m, 2) and a["true_p_world"].shape == (T, m, 3)
    assert a["true_intrinsics"].shape == (c, 4) and a["true_T_cam_world"].shape == (c, 4, 4)
    assert np.isfinite(a["pixels"]).all(-1).any((1, 2)).all(), "every sample sees something"
    names = sorted(os.listdir(tmp_path / "img"))
    assert "overlay.png" in names and "sample0002_cam1.png" in names


def test_dvs_collect_writes_a_valid_dataset(tmp_path, capsys):
    out = tmp_path / "panda.npz"
    rc = main(["collect", "--env", "panda", "--samples", "2", "--cameras", "1", "--markers", "2", "--seed", "1",
               "--out", str(out), "--json", "--quiet"])
    assert rc == 0
    import json

    summary = json.loads(capsys.readouterr().out)
    assert summary["joints"] == 7 and summary["features"] == 8
    d = load_dataset(str(out))
    assert d.joints.shape == (2, 7) and d.pixels.shape == (2, 1, 8, 2)
    assert d.image_size.shape == (1, 2) and d.intrinsics.shape == (1, 4) and d.actions.shape == (1, 7)
    assert not np.allclose(d.intrinsics, d.extra["true_intrinsics"])


@pytest.mark.parametrize("argv", [
    ["--env", "kuka"],
    ["--samples", "0"],
    ["--cameras", "0"],
    ["--markers", "9"],
    ["--urdf", "/no/such.urdf", "--ee-link", "tool0"],
    ["--urdf", os.path.join(ASSETS, "ur5_dh.urdf")],
    ["--samples", "many"],
])
def test_dvs_collect_bad_input_is_one_line_and_no_file(tmp_path, capsys, argv):
    out = tmp_path / "x.npz"
    rc = main(["collect", *argv, "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith("dvs: error:")
    assert not out.exists()


def test_user_urdf_and_bad_link():
    urdf = os.path.join(ASSETS, "ur5_dh.urdf")
    with PyBulletCell(urdf=urdf, ee_link="link6", n_cameras=1, n_markers=1) as cell:
        assert cell.n_joints == 6 and cell.n_features == 4
        assert cell.observe().shape == (1, 4, 2)
    with pytest.raises(DVSError, match="not in the URDF"):
        PyBulletCell(urdf=urdf, ee_link="gripper")


def test_panda_has_seven_arm_joints():
    with PyBulletCell("panda", n_cameras=1) as cell:
        assert cell.n_joints == 7 and cell.joint_limits.shape == (7, 2)
        assert np.isfinite(cell.observe()).all(-1).any()


def test_marker_window_matches_a_fully_supersampled_render(ur5):
    """render() super-samples only a window around the markers; inside it the pixels are those of a
    whole-frame super-sampled render (same grid), up to rounding at the window's edge."""
    import cv2

    ur5.command_joints(ur5.home)
    pix = ur5.observe()
    for i in range(ur5.n_cameras):
        proj = projection_from_intrinsics(ur5.true_intrinsics[i], 640, 480, 2)
        hi, _ = ur5._render_window(ur5._view[i], proj, 1280, 960)
        full = cv2.resize(hi, (640, 480), interpolation=cv2.INTER_AREA)
        seg, x0, y0, s = ur5._last.segmentation[i]
        h, w = seg.shape[0] // s, seg.shape[1] // s
        a = ur5.last_images[i][y0 + 1: y0 + h - 1, x0 + 1: x0 + w - 1].astype(int)
        b = full[y0 + 1: y0 + h - 1, x0 + 1: x0 + w - 1].astype(int)
        assert np.abs(a - b).max() <= 8 and np.abs(a - b).mean() < 0.05
        np.testing.assert_allclose(ur5.detect(full[None])[0], pix[i], atol=1e-3)
