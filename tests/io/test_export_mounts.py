"""dvs export of a rig with a hand camera and world-fixed markers (issue 20): the hand camera is exported in the
flange frame (eye-in-hand), world markers in base_link, and the exported files reproduce the model's pixels."""

import json

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core import kernels as kr
from durablevs.core.model import DVSModel
from durablevs.io.export import export_model, read_urdf_chain

EDGE = 0.04


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _square(centre, edge, R):
    h = edge / 2
    return centre + np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) @ R.T


def _look_at(eye, target):
    """T_cam_world of a camera at ``eye`` looking at ``target`` (OpenCV optical frame)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def _model():
    """A 6-joint arm (UR5-like DH, world = base gauge), a hand camera looking along the flange z at two board
    markers (W) 3 units ahead, and a fixed camera on one flange marker (E); marker edge 0.2 model units."""
    dh = np.array([[0, 0, 0, np.pi / 2], [0, 0, -2.1, 0], [0, 0, -1.9, 0], [0, 0.5, 0, np.pi / 2],
                   [0, 0.45, 0, -np.pi / 2], [0, 0, 0, 0]])
    unit = 0.2
    probe = DVSModel.from_arrays(np.eye(4), dh, np.zeros((4, 3)), np.ones((1, 4)), np.eye(4)[None])
    T0 = kr.fk(kr.prepare(probe), np.zeros((1, 6)))[0]  # T_world_ee at q = 0
    board = [T0[:3, :3] @ np.array([x, 0.1, 3.0]) + T0[:3, 3] for x in (-0.3, 0.3)]
    p = np.concatenate([_square(np.array([0, 0, 0.3]), unit, T0[:3, :3].T)] +
                       [_square(b, unit, T0[:3, :3]) for b in board])
    K = np.array([[600.0, 600.0, 320.0, 240.0], [800.0, 800.0, 640.0, 360.0]])
    T_cam_ee = _T([0.05, -0.03, 0.2], [0.05, 0.1, -0.3])
    flange = T0[:3, 3] + T0[:3, :3] @ np.array([0, 0, 0.3])
    T_cam_world = _look_at(flange + T0[:3, :3] @ np.array([0.5, 0.3, 6.0]), flange)
    return DVSModel.from_arrays(np.eye(4), dh, p, K, np.stack([T_cam_ee, T_cam_world]), camera_mount="HW",
                                feature_mount="EEEEWWWWWWWW", image_size=[[640, 480], [1280, 720]]), unit


def test_export_hand_camera_and_world_markers(tmp_path):
    model, unit = _model()
    cal = export_model(model, str(tmp_path / "out"), EDGE)
    assert np.isclose(cal.scale, EDGE / unit)
    q = np.random.default_rng(0).normal(0, 0.05, (6, 6))
    # the calibration's corners in each optical frame, projected with K, are the model's pixels
    p_cam = cal.corners_cam(q)
    uv = p_cam[..., :2] / p_cam[..., 2:] * cal.K[None, :, None, :2] + cal.K[None, :, None, 2:]
    ref = model.predict_np(q)
    seen = np.isfinite(ref).all(-1)
    assert seen[:, 0, 4:].all() and seen[:, 1, :4].all()  # the pairs that matter are in front of their cameras
    assert np.abs(uv - ref)[seen].max() < 1e-9 * max(1.0, np.abs(ref[seen]).max())
    # world markers do not move; the hand camera's optical frame is flange @ T_flange_cam
    assert np.abs(cal.corners_base(q)[:, 4:] - cal.corners_base(q[:1])[:, 4:]).max() == 0.0
    assert np.isnan(cal.T_base_cam[0]).all() and np.isfinite(cal.T_flange_cam[0]).all()
    he = (tmp_path / "out" / "handeye_camera_0.yaml").read_text()
    assert "eye_on_hand: true" in he
    assert "eye_on_hand: false" in (tmp_path / "out" / "handeye_camera_1.yaml").read_text()
    text = (tmp_path / "out" / "extrinsics.yaml").read_text().splitlines()
    parents = [s.split(":", 1)[1].strip() for s in text if s.strip().startswith("parent_frame")]
    assert parents == ["flange", "base_link"]
    tr = np.array([json.loads(s.split(":", 1)[1]) for s in text if s.strip().startswith("translation")])
    assert np.abs(tr[0] - cal.T_flange_cam[0][:3, 3]).max() < 1e-9
    markers = (tmp_path / "out" / "markers.yaml").read_text()
    assert markers.count("    frame: base_link") == 2 and markers.count("    frame: flange") == 1
    # the URDF: the hand camera's optical frame under the flange; a world corner under base_link
    urdf = (tmp_path / "out" / "robot.urdf").read_text()
    assert '<parent link="flange"/><child link="camera_0_optical_frame"/>' in urdf
    assert '<parent link="base_link"/><child link="marker_1_corner_0"/>' in urdf
    chain = read_urdf_chain(str(tmp_path / "out" / "robot.urdf"))
    assert len(chain.joints) == 6
