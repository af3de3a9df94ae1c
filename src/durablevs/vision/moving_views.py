"""A point fixed to a moving body (the end-effector), triangulated from views taken at several of its poses.

Index letters: T samples (body poses), c cameras. A camera is ``k4`` = [fx, fy, cx, cy] and ``T_cam_world``
(4, 4); all arrays float64.
"""

from __future__ import annotations

import numpy as np

from durablevs.vision.triangulation import in_front, normalise, triangulate_pair


def triangulate_body_point(px: np.ndarray, T_world_body: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray,
                           min_angle_deg: float = 2.0):
    """One point's position in the body frame (e.g. a feature in the end-effector frame) from its views.

    px (T, c, 2) its pixels, NaN where not seen; T_world_body (T, 4, 4); T_cam_world (c, 4, 4); K (c, 4).
    Each view (t, i) is a virtual camera T_cam_body = T_cam_world[i] T_world_body[t] looking at a static
    point; the pair of views with the widest angle between their rays is triangulated (OpenCV's two-view DLT).
    Returns p_body (3,), or None: fewer than two views, rays closer than ``min_angle_deg``, or the point
    behind either camera.
    """
    views = [(t, i) for t in range(px.shape[0]) for i in range(px.shape[1]) if np.isfinite(px[t, i]).all()]
    if len(views) < 2:
        return None
    Tv, x, d = [], [], []
    for t, i in views:
        T = T_cam_world[i] @ T_world_body[t]
        xn = normalise(px[t, i], K[i])
        ray = T[:3, :3].T @ np.array([xn[0], xn[1], 1.0])
        Tv.append(T)
        x.append(xn)
        d.append(ray / np.linalg.norm(ray))
    d = np.array(d)
    cosang = np.clip(d @ d.T, -1, 1)
    a, b = np.unravel_index(np.argmin(cosang), cosang.shape)
    if np.degrees(np.arccos(cosang[a, b])) < min_angle_deg:
        return None
    X = triangulate_pair(Tv[a], Tv[b], x[a][None], x[b][None])
    if not (in_front(Tv[a], X)[0] and in_front(Tv[b], X)[0]):
        return None
    return X[0]
