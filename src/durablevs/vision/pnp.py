"""Camera pose from known 3-D points (PnP): OpenCV's SQPnP / EPnP + RANSAC, then iterative refinement."""

from __future__ import annotations

import cv2
import numpy as np

from durablevs.core.geometry import np_T

MIN_PNP = 4  # one marker's four corners


def camera_matrix(k4: np.ndarray) -> np.ndarray:
    """[fx, fy, cx, cy] (4,) -> the 3x3 pinhole matrix K."""
    return np.array([[k4[0], 0, k4[2]], [0, k4[1], k4[3]], [0, 0, 1.0]])


def pnp(X, uv, k4):
    """T_cam_obj (4, 4) from 3-D points X (N, 3) in the object frame and pixels uv (N, 2), or None."""
    if len(X) < MIN_PNP:
        return None
    if len(X) < 8:  # too few for RANSAC to help: the globally optimal SQPnP solution, then refine
        X, uv, K = X.astype(np.float64), uv.astype(np.float64), camera_matrix(k4)
        ok, rvec, tvec = cv2.solvePnP(X, uv, K, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        ok, rvec, tvec = cv2.solvePnP(X, uv, K, None, rvec, tvec, useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        R, _ = cv2.Rodrigues(rvec)
        T = np_T(R, tvec[:, 0])
        proj = (X @ R.T + tvec[:, 0])
        if (proj[:, 2] <= 0).any():
            return None
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] * k4[:2] + k4[2:] - uv, axis=1)
        return T if err.max() < 8.0 else None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X.astype(np.float64), uv.astype(np.float64), camera_matrix(k4), None,
                                             reprojectionError=4.0, iterationsCount=200, flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < MIN_PNP:
        return None
    inl = inl[:, 0]
    X_in, uv_in = X[inl].astype(np.float64), uv[inl].astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(X_in, uv_in, camera_matrix(k4), None, rvec, tvec, useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return None
    R, _ = cv2.Rodrigues(rvec)
    return np_T(R, tvec[:, 0])
