"""OpenCVCameraRig reads ROS camera_info YAML as the nominal intrinsics and distortion (never undistorting)."""

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.hardware.interfaces import OpenCVCameraRig
from durablevs.io.camera_info import read_camera_info

YAML = """image_width: 1280
image_height: 720
camera_name: wrist
camera_matrix:
  rows: 3
  cols: 3
  data: [905.1, 0, 641.5,
         0, 906.2, 359.0, 0, 0, 1]
distortion_model: {model}
distortion_coefficients:
  rows: 1
  cols: {n}
  data: [{d}]
"""


class _Cap:
    def read(self):
        return True, np.zeros((720, 1280, 3), np.uint8)


def test_read_camera_info_and_rig(tmp_path):
    p = tmp_path / "cam0.yaml"
    p.write_text(YAML.format(model="plumb_bob", n=5, d="-0.31, 0.12, 0.001, -0.0005, -0.02"))
    info = read_camera_info(str(p))
    assert np.allclose(info["intrinsics"], [905.1, 906.2, 641.5, 359.0])
    assert np.allclose(info["distortion"], [-0.31, 0.12, 0.001, -0.0005, -0.02])
    assert list(info["image_size"]) == [1280, 720]
    q = tmp_path / "cam1.yaml"
    q.write_text(YAML.format(model="rational_polynomial", n=8, d="0.1, 0, 0, 0, 0, 0.2, 0, 0"))
    rig = OpenCVCameraRig([_Cap(), _Cap(), _Cap()], [0], camera_info=[str(p), str(q), None])
    assert rig.distortion.shape == (3, 8) and rig.distortion[1, 5] == 0.2 and not rig.distortion[2].any()
    assert np.isnan(rig.intrinsics[2]).all() and rig.image_size is None
    img = rig.read_images()[0]
    assert img.shape == (720, 1280, 3)  # the raw frame, not undistorted
    p.write_text(YAML.format(model="fisheye", n=4, d="0, 0, 0, 0"))
    with pytest.raises(DVSError, match="distortion_model"):
        read_camera_info(str(p))
    with pytest.raises(DVSError, match="one path"):
        OpenCVCameraRig([_Cap()], [0], camera_info=[str(q), str(q)])
