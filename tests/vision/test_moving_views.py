"""durablevs.vision.moving_views: a point on a moving body triangulated from views at several body poses."""

import numpy as np

from durablevs.core.geometry import matrix_from_rotvec, np_inv, np_T
from durablevs.vision.moving_views import triangulate_body_point


def test_body_point_from_two_poses_in_one_camera():
    k4 = np.array([[500.0, 500.0, 320.0, 240.0]])
    Tc = np_inv(np_T(np.eye(3), np.array([0.0, 0.0, -1.0])))[None]  # camera at z = -1 looking along +z
    p_body = np.array([0.05, -0.02, 0.03])
    T_wb = np.stack([np_T(matrix_from_rotvec(np.array([0.0, r, 0.0])), np.array([0.1 * r, 0.0, 0.0]))
                     for r in (-0.3, 0.0, 0.4)])
    px = np.full((3, 1, 2), np.nan)
    for t in range(3):
        Xc = (Tc[0] @ T_wb[t] @ np.append(p_body, 1.0))[:3]
        px[t, 0] = Xc[:2] / Xc[2] * k4[0, :2] + k4[0, 2:]
    assert np.allclose(triangulate_body_point(px, T_wb, Tc, k4), p_body, atol=1e-8)
    one = px.copy()
    one[1:] = np.nan
    assert triangulate_body_point(one, T_wb, Tc, k4) is None  # one view
