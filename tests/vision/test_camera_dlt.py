"""durablevs.vision.camera_dlt: a camera from 3-D/2-D points by the DLT."""

import numpy as np

from durablevs.core.geometry import matrix_from_rotvec, np_T
from durablevs.vision.camera_dlt import dlt_camera


def _camera(seed=0):
    rng = np.random.default_rng(seed)
    k4 = np.array([600.0, 620.0, 320.0, 240.0])
    T = np_T(matrix_from_rotvec(rng.normal(0, 0.2, 3)), np.array([0.1, -0.05, 1.5]))
    X = rng.uniform(-0.3, 0.3, (20, 3))
    Xc = X @ T[:3, :3].T + T[:3, 3]
    uv = Xc[:, :2] / Xc[:, 2:] * k4[:2] + k4[2:]
    return k4, T, X, uv


def test_dlt_recovers_intrinsics_and_pose_from_exact_points():
    k4, T, X, uv = _camera()
    got = dlt_camera(X, uv)
    assert got is not None
    k_est, T_est = got
    assert np.allclose(k_est, k4, rtol=1e-6)
    assert np.allclose(T_est, T, atol=1e-6)


def test_dlt_refuses_too_few_or_coplanar_points():
    k4, T, X, uv = _camera(1)
    assert dlt_camera(X[:5], uv[:5]) is None
    Xp = X.copy()
    Xp[:, 2] = 0.0  # a plane: the DLT system has a two-dimensional null space
    Xc = Xp @ T[:3, :3].T + T[:3, 3]
    assert dlt_camera(Xp, Xc[:, :2] / Xc[:, 2:] * k4[:2] + k4[2:]) is None
