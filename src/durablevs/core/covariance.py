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

from durablevs.core.errors import DVSError

EIG_FLOOR_REL = 1e-14  # eigenvalues below this fraction of the largest are treated as this (huge variance)


def normal_matrix(J: np.ndarray, sigma: float = 1.0) -> np.ndarray:
    """J (T, R, p) per-sample residual Jacobians (rows of unobserved residuals zero) -> H (p, p) =
    sum_t J_t^T J_t / sigma^2 (the information of the samples)."""
    J = np.asarray(J, dtype=np.float64)
    if J.ndim != 3:
        raise DVSError(f"the residual Jacobian must have shape (T, R, p), found {J.shape}")
    return np.einsum("trp,trq->pq", J, J) / float(sigma) ** 2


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
    v = np.einsum("...ip,pq,...iq->...", J_pred, C, J_pred)
    return np.sqrt(np.maximum(v, 0.0) / J_pred.shape[-2])
