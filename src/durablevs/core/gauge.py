"""The model's gauge (``core.model.GAUGE``): which DH entries are free, and re-expressing a model in the gauge.

Index letters: n joints, m features, c cameras.
"""

from __future__ import annotations

import numpy as np
import torch

from durablevs.core.model import Params

Tensor = torch.Tensor


def dh_free_mask(n: int) -> Tensor:
    """(n, 4) bool: gauge-fixed entries are theta_1, d_1 and the whole last row."""
    free = torch.ones(n, 4, dtype=torch.bool)
    free[0, 0] = free[0, 1] = False
    free[n - 1] = False
    return free


def to_base_gauge(T_world_base: np.ndarray, dh: np.ndarray, p_ee: np.ndarray, K: np.ndarray,
                  T_cam_world: np.ndarray) -> Params:
    """Re-express a model so that world = base frame and |camera 0 centre| = 1 (the documented gauge).

    T_world_base (4, 4), dh (n, 4), p_ee (m, 3), K (c, 4), T_cam_world (c, 4, 4) -> Params (float64 tensors)."""
    T_cam = np.einsum("cij,jk->cik", T_cam_world, T_world_base)
    s = 1.0 / max(np.linalg.norm(T_cam[0, :3, 3]), 1e-12)
    dh = dh.copy()
    dh[:, 1:3] *= s
    T_cam = T_cam.copy()
    T_cam[:, :3, 3] *= s
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    return Params(t(np.eye(4)), t(dh), t(p_ee * s), t(K), t(T_cam))
