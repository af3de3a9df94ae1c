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
