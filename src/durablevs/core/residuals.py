"""Residuals shared by learning, inference and online recalibration.

Index letters: T samples, c cameras, m features, k points. All tensors float64.
"""

from __future__ import annotations

import numpy as np
import torch

Tensor = torch.Tensor

DEFAULT_ACTION_NOISE = 0.002  # rad per joint and action: a controller's execution error, the prior of learning
# from actions (durablevs.learning.deltas) and of tracking (durablevs.inference.tracking)


def observation_tensors(pixels: np.ndarray) -> tuple[Tensor, Tensor]:
    """pixels (T, c, m, 2) with NaN where a feature is not observed -> (obs_uv (T, c, m, 2) with NaN replaced
    by 0, obs (T, c, m) float 0/1), the inputs of :func:`pixel_residual`."""
    pixels = np.asarray(pixels)
    obs = torch.as_tensor(np.isfinite(pixels).all(-1).astype(np.float64))
    uv = torch.as_tensor(np.nan_to_num(pixels))
    return uv, obs


def pixel_residual(uv: Tensor, front: Tensor, depth: Tensor, obs_uv: Tensor, obs: Tensor, K: Tensor) -> Tensor:
    """Masked pixel residuals (T, c*m*2).

    uv (T, c, m, 2) predicted, obs_uv (T, c, m, 2) with NaN replaced by 0, obs (T, c, m) float 0/1.
    An observed feature predicted at or behind its camera gets the cheirality residual
    f * (1 - depth) on both coordinates instead of a meaningless projection: it pulls the point to the
    front and vanishes as it gets there.
    """
    r = uv - obs_uv
    behind = (~front)[..., None].expand_as(r)
    fxy = K[:, None, :2].expand_as(r)
    pen = fxy * (1.0 - depth)[..., None].clamp_min(0.0) + 1.0
    r = torch.where(behind, pen, r)
    r = r * obs[..., None]
    return r.reshape(r.shape[0], -1)


def square_marker_residual(p_ee: Tensor, weight: float) -> Tensor:
    """Soft prior that every group of 4 consecutive features is the corners of a planar square marker.

    p_ee (m, 3) with m % 4 == 0, corners in cyclic order (ArUco: TL, TR, BR, BL). A quadrilateral is a
    square iff its diagonals bisect each other (3), have equal length (1) and are perpendicular (1):
    5 scale-free residuals per marker, divided by the diagonal length, times ``weight`` (1 / the relative
    accuracy of the printed marker: 400 = corners true to 0.25 % of the marker size). It takes 5 of each
    marker's 12 coordinates out of the fit, which lowers the variance of the learned structure. Returns (5 m/4,).
    """
    c = p_ee.reshape(-1, 4, 3)
    d1 = c[:, 2] - c[:, 0]
    d2 = c[:, 3] - c[:, 1]
    n1, n2 = d1.norm(dim=-1), d2.norm(dim=-1)
    L = 0.5 * (n1 + n2)
    mid = (c[:, 0] + c[:, 2] - c[:, 1] - c[:, 3]) / L[:, None]
    eq = (n1 - n2) / L
    perp = (d1 * d2).sum(-1) / (L * L)
    return weight * torch.cat([mid.reshape(-1), eq, perp])


def points_residual(T_pred: Tensor, T_obs: Tensor, pts: Tensor) -> Tensor:
    """Pose error measured on points: T_pred, T_obs (T, 4, 4), pts (k, 3) in the posed frame -> (T, k*3)."""
    a = pts @ T_pred[:, :3, :3].transpose(-1, -2) + T_pred[:, None, :3, 3]
    b = pts @ T_obs[:, :3, :3].transpose(-1, -2) + T_obs[:, None, :3, 3]
    return (a - b).reshape(a.shape[0], -1)


def intrinsics_prior_weights(intrinsics: np.ndarray | None, image_size: np.ndarray | None, rel_focal: float,
                             rel_centre: float) -> np.ndarray | None:
    """Per-entry weights (c, 4) of the prior pulling K to the nominal ``intrinsics`` (c, 4), in pixels per pixel:
    a focal length off by rel_focal * f (or a principal point off by rel_centre * image size (c, 2)) costs as
    much as one pixel of residual. None when there are no nominal intrinsics (or rel_focal <= 0)."""
    if intrinsics is None or rel_focal <= 0:
        return None
    K0 = intrinsics
    size = image_size if image_size is not None else 2 * K0[:, 2:]
    return np.concatenate([1.0 / (rel_focal * K0[:, :2]), 1.0 / (rel_centre * size)], 1)
