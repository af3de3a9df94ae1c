"""Two-view triangulation and the normalised image coordinates it works in (OpenCV's DLT underneath).

Index letters: N points. ``k4`` is a camera's [fx, fy, cx, cy]; ``T`` a camera's T_cam_world (4, 4).
The multi-view linear triangulation is ``durablevs.core.geometry.triangulate_dlt``.
"""

from __future__ import annotations

import cv2
import numpy as np


def normalise(uv: np.ndarray, k4: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) -> normalised image coordinates (x, y) = ((u - cx) / fx, (v - cy) / fy)."""
    return (uv - k4[2:]) / k4[:2]


def triangulate_pair(Ta, Tb, xa, xb):
    """Normalised image points xa, xb (N, 2) in cameras with T_cam_world Ta, Tb -> world points (N, 3)."""
    X = cv2.triangulatePoints(Ta[:3], Tb[:3], xa.T.astype(np.float64), xb.T.astype(np.float64))
    return (X[:3] / X[3]).T


def in_front(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(N,) bool: world points X (N, 3) in front of the camera T_cam_world."""
    return (X @ T[:3, :3].T + T[:3, 3])[:, 2] > 0
