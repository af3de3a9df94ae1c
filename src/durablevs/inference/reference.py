"""The generic torch paths of joints-from-image (a switch back to autograd): LM with forward-mode autodiff
(``method="torch"``) and autograd + L-BFGS as in the paper (``method="lbfgs"``). The tests check that they
agree with the numpy fast path (``durablevs.inference.joints``).

Index letters: T targets, n joints, m features, c cameras.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from durablevs.core.kernels import ModelArrays, PixelResidual, fk, rms_per_target
from durablevs.core.model import predict
from durablevs.core.residuals import pixel_residual
from durablevs.solvers import Var, lbfgs_minimize, levenberg_marquardt

REFERENCE_METHODS = ("torch", "lbfgs")


def image_rms(model, q: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """RMS pixel distance (T,) between the model's pixels at joints q (T, n) and uv (T, c, m, 2) (NaN ignored;
    NaN for a target with no observed feature)."""
    A = ModelArrays.from_model(model)
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    w = np.isfinite(uv).all(-1).astype(float)
    r, _ = PixelResidual(A, np.nan_to_num(uv), w).residual(fk(A, q))
    return np.where(w.reshape(w.shape[0], -1).sum(-1) > 0, rms_per_target(r, w), np.nan)


def torch_joints_solve(A: ModelArrays, tgt: np.ndarray, q0: np.ndarray, lo, hi, method: str, max_iter: int,
                       reg: float):
    """Joints from image through the torch model: tgt (T, c, m, 2) (NaN = don't care), q0 (T, n) starts, lo / hi
    (n,) or None, method "torch" | "lbfgs", reg (px^2 / rad^2) the pull towards q0 -> q (T, n), RMS px (T,),
    iterations (T,). Limits are an exterior penalty (the generic solvers have no bounds) and a clip at the end."""
    P = A.torch_model().params()
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    obs = torch.as_tensor(np.isfinite(tgt).all(-1).astype(np.float64))
    obs_uv = t(np.nan_to_num(tgt))
    q_ref = t(q0)
    lo_t = None if lo is None else t(lo)
    hi_t = None if hi is None else t(hi)
    sreg = math.sqrt(reg)

    def residual(v):
        q = v["q"]
        uv, front, depth = predict(q, P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world, P.joint_types, P.dist,
                                   P.camera_mount, P.feature_mount)
        parts = [pixel_residual(uv, front, depth, obs_uv, obs, P.K), sreg * (q - q_ref)]
        if lo_t is not None:  # exterior penalty: the generic solvers have no bounds (the numpy path projects)
            parts.append(1e4 * (torch.relu(q - hi_t) + torch.relu(lo_t - q)))
        if sum(p.shape[1] for p in parts) % 2:
            parts.append(torch.zeros(q.shape[0], 1, dtype=q.dtype))
        return torch.cat(parts, 1), None

    var = Var(t(q0).clone())
    if method == "torch":
        out = levenberg_marquardt(residual, {}, {"q": var}, max_iter=max_iter, ftol=1e-14)
    else:
        out = lbfgs_minimize(residual, {}, {"q": var}, max_iter=max(max_iter, 500), ftol=1e-14)
    q = out.values["q"].detach().numpy().copy()
    if lo is not None:
        q = np.clip(q, lo, hi)
    return q, image_rms(A, q, tgt), np.full(q.shape[0], out.iterations)
