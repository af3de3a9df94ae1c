"""PyBullet cells with a distorted camera: the render is warped through the exact OpenCV model, so the detected
corners match ``cv2.projectPoints`` of the true corners with the same coefficients."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from durablevs.core.errors import DVSError  # noqa: E402
from durablevs.sim.pybullet.cell import PyBulletCell  # noqa: E402

pytestmark = pytest.mark.sim


def test_distorted_render_detections_match_the_lens_model():
    with PyBulletCell("ur5", n_cameras=1, image_size=(480, 360), distortion=[-0.3, 0.1, 0.001, -0.001, 0.0]) as cell:
        assert cell.true_distortion.shape == (1, 8)
        rng = np.random.default_rng(0)
        for _ in range(6):  # poses away from home, where the markers are off the image centre
            cell.command_joints(cell.home + rng.uniform(-0.3, 0.3, cell.n_joints))
            det, true = cell.observe(), cell.true_pixels()
            e = np.linalg.norm(det - true, axis=-1)
            if np.isfinite(e).sum() >= 4:
                break
        assert np.isfinite(e).sum() >= 4
        assert np.nanmax(e) < 1.0
        # there the lens moves the corners by pixels: a pinhole projection would be off
        K4 = cell.true_intrinsics[0]
        p_cam = np.array([[0.4, 0.3, 1.0]])  # normalised radius 0.5
        T = cell.true_T_cam_world[0]
        uv, _ = cell.project_true((p_cam - T[:3, 3]) @ T[:3, :3])
        assert np.linalg.norm(uv[0, 0] - (K4[:2] * p_cam[0, :2] + K4[2:])) > 10.0
    with pytest.raises(DVSError, match="distortion"):
        PyBulletCell("ur5", n_cameras=1, distortion=np.zeros((2, 5)))


def test_a_lens_that_folds_inside_the_image_is_refused_with_its_numbers():
    from durablevs.sim.pybullet.cell import check_lens_unfolded, radial_fold

    r, rd = radial_fold([-0.3, 0, 0, 0, 0, 0, 0, 0])  # r (1 - 0.3 r^2) peaks at r^2 = 1 / 0.9
    assert abs(r - 1 / np.sqrt(0.9)) < 1e-3 and abs(rd - 2 / 3 / np.sqrt(0.9)) < 1e-6
    assert radial_fold([0.1, 0, 0, 0, 0, 0, 0, 0])[0] == float("inf")
    K = lambda f: [f, f, 639.5, 359.5]  # noqa: E731
    check_lens_unfolded(K(1200.0), [-0.3, 0, 0, 0, 0], 1280, 720)  # the corner at 0.61 < 0.70: fine
    with pytest.raises(DVSError, match=r"camera 1: lens -0.3,0,0,0,0 folds back .* 1280x720 .* f = 869 px; "
                                       r"use f >= 1044 px"):
        check_lens_unfolded(K(869.0), [-0.3, 0, 0, 0, 0], 1280, 720, camera=1)
    with pytest.raises(DVSError, match="folds back"):  # the cell refuses it before rendering anything
        PyBulletCell("ur5", n_cameras=1, image_size=(1280, 720), fov_deg=45.0, distortion=[-0.3, 0, 0, 0, 0])
