"""A pinhole camera, intrinsics and pose, from 3-D points and their pixels by the direct linear transform.

Index letters: N points. A camera is ``k4`` = [fx, fy, cx, cy] (4,) and ``T_cam_world`` (4, 4), float64.
"""

from __future__ import annotations

import cv2
import numpy as np

from durablevs.core.geometry import np_T
from durablevs.vision.triangulation import in_front

MIN_DLT = 6  # a 3x4 projection matrix has 11 degrees of freedom: 2 equations per point


def dlt_camera(X: np.ndarray, uv: np.ndarray, min_in_front: float = 0.9):
    """Camera from >= 6 non-coplanar world points X (N, 3) and their pixels uv (N, 2).

    The projection matrix is the null vector of the DLT system (Hartley & Zisserman, "Multiple view geometry",
    sec. 7.1, with Hartley's normalisation of both point sets), decomposed by OpenCV's
    ``decomposeProjectionMatrix`` into K, R and the camera centre. Returns (k4 (4,), T_cam_world (4, 4)), or
    None when the points are too few or degenerate (coplanar, collinear) or fewer than ``min_in_front`` of them
    lie in front of the recovered camera.
    """
    if len(X) < MIN_DLT:
        return None
    mX, sX = X.mean(0), np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean() / 3) + 1e-12
    mu, su = uv.mean(0), np.sqrt(((uv - uv.mean(0)) ** 2).sum(1).mean() / 2) + 1e-12
    Xn, un = (X - mX) / sX, (uv - mu) / su
    A = []
    for (x, y, z), (u, v) in zip(Xn, un):
        A.append([x, y, z, 1, 0, 0, 0, 0, -u * x, -u * y, -u * z, -u])
        A.append([0, 0, 0, 0, x, y, z, 1, -v * x, -v * y, -v * z, -v])
    _, s, Vt = np.linalg.svd(np.array(A))
    if s[-2] < 1e-9 * s[0]:
        return None
    Pn = Vt[-1].reshape(3, 4)
    Tu = np.array([[1 / su, 0, -mu[0] / su], [0, 1 / su, -mu[1] / su], [0, 0, 1]])
    TX = np.diag([1 / sX, 1 / sX, 1 / sX, 1.0])
    TX[:3, 3] = -mX / sX
    Pm = np.linalg.inv(Tu) @ Pn @ TX
    Kc, R, C = cv2.decomposeProjectionMatrix(Pm)[:3]
    Kc = Kc / Kc[2, 2]
    # decomposeProjectionMatrix may return a K with negative diagonal: fold the signs into R
    S = np.diag(np.sign(np.diag(Kc)))
    Kc, R = Kc @ S, S @ R
    if np.linalg.det(R) < 0:
        R = -R
    C = (C[:3] / C[3]).reshape(3)
    T = np_T(R, -R @ C)
    if not in_front(T, X).mean() > min_in_front:
        return None
    return np.array([Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]]), T
