"""Parameter covariance from the Gauss-Newton normal equations, and the pixel uncertainty of predictions.

Index letters: T samples, R residuals per sample, p free (global) parameters, l local parameters per sample
(e.g. one end-effector pose each), k gauge directions, Q predicted points.

Near a least-squares optimum with residuals r of noise sigma per coordinate, the parameters' covariance is
C = sigma^2 (J^T J + W)^-1 (the Gauss-Newton / Laplace approximation; Hartley & Zisserman, "Multiple View
Geometry", sec. 5.2.3 and A6.4), with W the information of a Gaussian prior written as residuals of the same
units (``prior``: a residual w (x - x0) adds w^2 to the diagonal). Two things make J^T J singular:

* the gauge (a similarity of the world, and trades between modules): fix it by holding parameters at their
  value (``free`` mask: their rows and columns are dropped, their variance is 0) or by projecting the gauge
  directions out (``gauge`` (p, k) basis: C is the pseudo-inverse on the complement of its span);
* parameters the data do not determine (one view of a camera with free intrinsics): their eigenvalues are
  ~0 and C is huge along them, which is the point: the predicted pixel std of such a module is large.

The normal matrix is accumulated per sample (``normal_matrix``: sum_t J_t^T J_t, never one dense
(T R, p) matrix), and per-sample local parameters are eliminated by the Schur complement
(``schur_covariance``: S = H_gg - sum_t H_gl,t H_ll,t^-1 H_lg,t, C_gg = S^-1).

The pixel uncertainty of a prediction uv = f(x) at new joints is J_pred C J_pred^T (2 x 2 per point):
``prediction_std`` returns its RMS per coordinate, sqrt(tr / 2), per point.
"""

from __future__ import annotations

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.gauge import dh_free_mask
from durablevs.core.geometry import dist_mask
from durablevs.core.jacobians import full_model_jacobians
from durablevs.core.model import Params


def dist_free_mask(P: Params) -> np.ndarray:
    """(c, 8) bool: the distortion coefficients each camera's lens model frees (``P.dist_models``; without
    names, the nonzero coefficients)."""
    if P.dist_models is not None:
        return np.stack([dist_mask(mo) for mo in P.dist_models])
    return np.zeros((P.K.shape[0], 8), bool) if P.dist is None else (P.dist.numpy() != 0)

EIG_FLOOR_REL = 1e-14  # eigenvalues below this fraction of the largest are treated as this (huge variance)
GAUGE_RCOND = 1e-9  # model-level: directions with less relative information are the gauge, projected out
CHUNK_ELEMENTS = 1 << 22  # float64 entries of one chunk of per-sample Jacobians in ``model_pixel_std`` (~32 MB)


def normal_matrix(J: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """J (T, R, p) per-sample residual Jacobians (rows of unobserved residuals zero) -> H (p, p) =
    sum_t J_t^T J_t / sigma^2 (the information of the samples)."""
    J = np.asarray(J, dtype=np.float64)
    if J.ndim != 3:
        raise DVSError(f"the residual Jacobian must have shape (T, R, p), found {J.shape}")
    return np.tensordot(J, J, axes=([0, 1], [0, 1])) / float(sigma) ** 2  # one BLAS product over (t, r)


def symmetric_inverse(H: np.ndarray) -> np.ndarray:
    """(p, p) symmetric positive semi-definite -> its inverse by eigendecomposition, with eigenvalues floored at
    EIG_FLOOR_REL x the largest (a direction the data do not determine gets a huge, finite variance)."""
    H = 0.5 * (H + H.T)
    if H.shape[0] == 0:
        return H.copy()
    lam, V = np.linalg.eigh(H)
    top = max(float(lam.max()), 1e-300)
    lam = np.maximum(lam, EIG_FLOOR_REL * top)
    return (V / lam) @ V.T


def parameter_covariance(H: np.ndarray, sigma: float = 1.0, prior=None, free=None, gauge=None) -> np.ndarray:
    """The Gauss-Newton covariance of the parameters.

    H (p, p): J^T J of the pixel residuals (in px^2 per unit^2; ``normal_matrix`` with sigma = 1); sigma: the
    pixel noise per coordinate; prior: (p,) residual weights (a prior residual w (x - x0), in px) or (p, p)
    information, in the same units as H; free: (p,) bool, the parameters not held fixed by the gauge (fixed
    ones get zero rows and columns); gauge: (p, k) directions the residuals do not see (projected out).
    Returns C (p, p) = sigma^2 (H + W)^-1 on the free, gauge-fixed subspace.
    """
    H = np.array(H, dtype=np.float64)
    p = H.shape[0]
    if H.shape != (p, p):
        raise DVSError(f"the normal matrix must be square (p, p), found {H.shape}")
    if prior is not None:
        W = np.asarray(prior, dtype=np.float64)
        H = H + (np.diag(W * W) if W.ndim == 1 else W)
    mask = np.ones(p, dtype=bool) if free is None else np.asarray(free, dtype=bool).reshape(p)
    idx = np.flatnonzero(mask)
    Hf = H[np.ix_(idx, idx)]
    if gauge is not None:
        G = np.asarray(gauge, dtype=np.float64).reshape(p, -1)[idx]
        Q, _ = np.linalg.qr(G)
        N = np.linalg.svd(np.eye(len(idx)) - Q @ Q.T)[0][:, :len(idx) - Q.shape[1]]  # complement of the gauge
        Cf = N @ symmetric_inverse(N.T @ Hf @ N) @ N.T
    else:
        Cf = symmetric_inverse(Hf)
    C = np.zeros((p, p))
    C[np.ix_(idx, idx)] = Cf * float(sigma) ** 2
    return C


def schur_covariance(H_gg: np.ndarray, H_gl: np.ndarray, H_ll: np.ndarray, sigma: float = 1.0,
                     prior=None) -> np.ndarray:
    """The covariance of the global parameters with per-sample local ones eliminated (marginalised).

    H_gg (p, p), H_gl (T, p, l), H_ll (T, l, l): the blocks of J^T J (global / local); prior as
    ``parameter_covariance`` (on the global parameters). Returns C_gg (p, p) = sigma^2 S^-1,
    S = H_gg - sum_t H_gl,t H_ll,t^-1 H_lg,t (the reduced camera system of bundle adjustment)."""
    Hll_inv = np.stack([symmetric_inverse(h) for h in np.asarray(H_ll, dtype=np.float64)]) if len(H_ll) else H_ll
    S = np.asarray(H_gg, dtype=np.float64) - np.einsum("tpl,tlm,tqm->pq", H_gl, Hll_inv, H_gl)
    return parameter_covariance(S, sigma, prior)


def prediction_std(J_pred: np.ndarray, C: np.ndarray) -> np.ndarray:
    """J_pred (..., 2, p) Jacobians of predicted pixels, C (p, p) -> (...,) the RMS per coordinate of each
    prediction's standard deviation, sqrt(tr(J C J^T) / 2), in px."""
    J_pred = np.asarray(J_pred, dtype=np.float64)
    v = ((J_pred @ C) * J_pred).sum((-2, -1))
    return np.sqrt(np.maximum(v, 0.0) / J_pred.shape[-2])


def model_pixel_std(P: Params, q: np.ndarray, obs: np.ndarray, sigma: float, q_pred: np.ndarray | None = None,
                    base_fixed: bool = True) -> dict:
    """The predicted pixel uncertainty of a whole fitted model, per module.

    P: the model's parameters; q (T, n), obs (T, c, m) bool: the samples it was fitted on; sigma: pixel noise
    per coordinate; q_pred (Q, n): where to predict (default q). The gauge is fixed as the learned gauge fixes
    it (the base pose held when ``base_fixed``, the DH entries of ``core.gauge.dh_free_mask`` only) and the
    remaining similarity (scale) by projecting out the directions the data do not see (pseudo-inverse with
    relative cut GAUGE_RCOND; predictions do not move along them). Priors of the fit are left out, so the
    numbers are upper bounds where a prior helped.

    Distorted cameras (``P.dist``): the coefficients of each camera's lens model (``P.dist_models``) are
    parameters too (a column group of 8 per camera, the ones outside the model held).

    Returns {"overall": RMS std over every prediction, "cameras": [c] RMS std of each camera's predictions,
    "markers": [m // 4] of each marker's 4 corners (features in groups of 4; [] otherwise)}, in px.
    """
    n, m, c = P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]
    dist = getattr(P, "dist", None)
    groups = ("T_world_base", "dh", "p_ee", "K", "T_cam_world") + (("dist",) if dist is not None else ())

    def jac(qq: np.ndarray) -> np.ndarray:  # (T, c*m*2, p) pixel Jacobian of every parameter, all features
        with torch.no_grad():
            J = full_model_jacobians(torch.as_tensor(np.asarray(qq, dtype=np.float64)), P.T_world_base, P.dh,
                                     P.p_ee, P.K, P.T_cam_world, torch.ones(len(qq), c, m, dtype=torch.float64),
                                     P.joint_types, dist, P.camera_mount, P.feature_mount)
            return torch.cat([J[k].flatten(2) for k in groups], -1).numpy()

    dh_free = dh_free_mask(n, P.joint_types, P.dh).numpy().reshape(-1)
    mask = np.concatenate([np.full(6, not base_fixed), dh_free, np.ones(3 * m, bool),
                           np.ones(10 * c, bool)] + ([dist_free_mask(P).reshape(-1)] if dist is not None else []))
    # a chunk of samples at a time (the Jacobians of all samples are (T, c*m*2, p): 1 GB at 10^4 samples)
    step = max(1, CHUNK_ELEMENTS // (c * m * 2 * mask.size))
    rows = np.repeat(np.asarray(obs, dtype=np.float64).reshape(len(q), -1), 2, axis=1)  # (T, c*m*2)
    H = np.zeros((int(mask.sum()), int(mask.sum())))
    J = None
    for lo in range(0, len(q), step):
        J = jac(q[lo:lo + step])
        H += normal_matrix(J[..., mask] * rows[lo:lo + step, :, None])
    C = np.zeros((mask.size, mask.size))
    C[np.ix_(mask, mask)] = float(sigma) ** 2 * np.linalg.pinv(H, rcond=GAUGE_RCOND, hermitian=True)
    qp = q if q_pred is None else q_pred
    if q_pred is None and J is not None and len(q) <= step:  # one chunk: its Jacobians are those of the predictions
        std = prediction_std(J.reshape(-1, c, m, 2, mask.size), C)
    else:
        std = np.concatenate([prediction_std(jac(qp[lo:lo + step]).reshape(-1, c, m, 2, mask.size), C)
                              for lo in range(0, len(qp), step)]) if len(qp) else np.zeros((0, c, m))
    rms = lambda a: float(np.sqrt(np.mean(a**2))) if a.size else float("nan")  # noqa: E731
    markers = [rms(std[:, :, 4 * g:4 * g + 4]) for g in range(m // 4)] if m % 4 == 0 else []
    return {"overall": rms(std), "cameras": [rms(std[:, k]) for k in range(c)], "markers": markers}
