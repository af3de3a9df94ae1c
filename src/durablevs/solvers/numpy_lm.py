"""A small batched numpy Levenberg-Marquardt for many independent least-squares problems at once.

Index letters: B problems, R residuals per problem, k unknowns per problem.

Used by inference (pose from image, joints from pose / image) and tracking, where the problems are tiny
(k <= 7 unknowns) and independent: a torch op costs ~10 us whatever its size, a numpy iteration over all B
problems is about a hundred small array operations. The caller supplies the residual, its Jacobian and the
retraction (``x + dx`` for joints, ``T exp(dx)`` for poses); the solver does the damping, the box projection and
the stopping rule.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.linalg import lapack

Residual = Callable[[np.ndarray], tuple]  # x (B, ...) -> (r (B, R), cache)
Jacobian = Callable[[np.ndarray, object], np.ndarray]  # (x, cache) -> J (B, R, k)
Retract = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (x, dx (B, k)) -> x'


def solve_small(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """H (k, k), b (k,) -> x (k,) with H x = b (LAPACK dgesv: LU with partial pivoting, as ``np.linalg.solve``,
    without its Python-level checks: 2.5 us instead of 10 us on 6 x 6). NaN where H is singular."""
    _, _, x, info = lapack.dgesv(H, b)
    return x if info == 0 else np.full(b.shape, np.nan)


def solve_batched(H: np.ndarray, b: np.ndarray) -> np.ndarray:
    """H (B, k, k), b (B, k) -> x (B, k) with H x = b per problem; NaN for a singular problem (the others are
    solved)."""
    try:
        return np.linalg.solve(H, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.stack([solve_small(H[i], b[i]) for i in range(H.shape[0])])


def levenberg_marquardt_np(res: Residual, jac: Jacobian, x0: np.ndarray, retract: Retract, *, lo=None, hi=None,
                           x_ref=None, reg: float = 0.0, max_iter: int = 50, ftol: float = 1e-10, xtol: float = 1e-6,
                           lam0: float = 1e-4):
    """Minimise |r(x)|^2 (+ reg |x - x_ref|^2, euclidean x) for B independent problems at once.

    x0 (B, ...) starts (joints (B, n) or poses (B, 4, 4): whatever ``res`` and ``retract`` take).
    res(x) -> (r (B, R), cache); jac(x, cache) -> J (B, R, k); retract(x, dx (B, k)) -> x'. With lo / hi (k,)
    every iterate is projected on the box and coordinates at a bound whose gradient points outward are frozen
    for the step (active set). Marquardt damping lam diag(J^T J) per problem: x10 after a rejected step, /3
    after an accepted one. A problem stops when an accepted step moved no coordinate more than ``xtol`` (the
    Gauss-Newton error after it is ~xtol^2 for a zero-residual problem), or decreased the cost by less than
    ``ftol`` relative. Returns x, r (B, R), cost (B,), iterations (B,).

    B = 1 (the common servo query) runs ``levenberg_marquardt_single``: the same iteration with its control
    logic on Python floats.
    """
    B = x0.shape[0]
    if B == 1:
        return levenberg_marquardt_single(res, jac, x0, retract, lo=lo, hi=hi, x_ref=x_ref, reg=reg,
                                          max_iter=max_iter, ftol=ftol, xtol=xtol, lam0=lam0)
    x = x0.copy()
    r, cache = res(x)
    J = jac(x, cache)
    k = J.shape[-1]
    eye = np.eye(k)

    def cost_of(r_, x_):
        c = (r_ * r_).sum(-1)
        if reg:
            d = x_ - x_ref
            c = c + reg * (d * d).sum(-1)
        return c

    cost = cost_of(r, x)
    lam = np.full(B, lam0)
    active = np.ones(B, dtype=bool)
    iters = np.zeros(B, dtype=np.int64)
    di = np.arange(k)
    for _ in range(max_iter):
        Jt = np.swapaxes(J, -1, -2)
        H = Jt @ J  # (B, k, k)
        g = (Jt @ r[..., None])[..., 0]
        if reg:
            H += reg * eye
            g += reg * (x - x_ref)
        if lo is not None:
            frozen = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
            if frozen.any():
                keep = 1.0 - frozen
                H = H * keep[:, :, None] * keep[:, None, :] + (frozen[:, :, None] * eye)
                g = g * keep
        H[:, di, di] = H[:, di, di] * (1.0 + lam[:, None]) + 1e-12  # Marquardt: lam diag(J^T J)
        dx = solve_batched(H, -g)
        x_new = retract(x, dx)
        if lo is not None:
            x_new = np.clip(x_new, lo, hi)
        r_new, cache_new = res(x_new)
        cost_new = cost_of(r_new, x_new)
        ok = active & (cost_new < cost)
        iters += active
        step = np.abs(dx).max(-1)
        done = ok & (((cost - cost_new) <= ftol * cost) | (step < xtol))
        if not ok.all():
            done |= active & ~ok & ((lam > 1e8) | (step < 1e-3 * xtol))
        if ok.all():
            x, r, cost = x_new, r_new, cost_new
            lam *= 1.0 / 3.0
            if done.all():
                break
            J = jac(x, cache_new)
        else:
            if ok.any():
                x[ok], r[ok], cost[ok] = x_new[ok], r_new[ok], cost_new[ok]
                need = ok & ~done
                if need.any():
                    J[need] = jac(x_new, cache_new)[need]
            lam = np.where(ok, lam * (1.0 / 3.0), lam * 10.0)
        np.maximum(lam, 1e-9, out=lam)
        active &= ~done
        if not active.any():
            break
    return x, r, cost, iters


def levenberg_marquardt_single(res: Residual, jac: Jacobian, x0: np.ndarray, retract: Retract, *, lo=None, hi=None,
                               x_ref=None, reg: float = 0.0, max_iter: int = 50, ftol: float = 1e-10,
                               xtol: float = 1e-6, lam0: float = 1e-4):
    """``levenberg_marquardt_np`` for a single problem (x0 with B = 1), with the control logic on Python floats.
    Same arguments and return (x, r (1, R), cost (1,), iterations (1,))."""
    x = x0.copy()
    r, cache = res(x)
    J = jac(x, cache)[0]
    k = J.shape[-1]
    dstride = slice(None, None, k + 1)

    def cost_of(r_, x_):
        c = float(r_[0] @ r_[0])
        if reg:
            d = (x_ - x_ref)[0]
            c += reg * float(d @ d)
        return c

    cost = cost_of(r, x)
    lam = lam0
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        H = J.T @ J
        g = J.T @ r[0]
        if reg:
            g += reg * (x - x_ref)[0]
        dH = H.flat[dstride] + reg
        if lo is not None:
            xv = x[0]
            frozen = ((xv <= lo) & (g > 0)) | ((xv >= hi) & (g < 0))
            if frozen.any():
                keep = 1.0 - frozen
                H = H * keep[:, None] * keep[None, :]
                g = g * keep
                dH = np.where(frozen, 1.0, dH)
        H.flat[dstride] = dH * (1.0 + lam) + 1e-12
        dx = solve_small(H, -g)
        x_new = retract(x, dx[None])
        if lo is not None:
            x_new = np.clip(x_new, lo, hi)
        r_new, cache_new = res(x_new)
        cost_new = cost_of(r_new, x_new)
        step = float(np.abs(dx).max())
        if cost_new < cost:
            done = (cost - cost_new) <= ftol * cost or step < xtol
            x, r, cost = x_new, r_new, cost_new
            lam = max(lam / 3.0, 1e-9)
            if done:
                break
            J = jac(x, cache_new)[0]
        else:
            if lam > 1e8 or step < 1e-3 * xtol:
                break
            lam *= 10.0
    return x, r, np.array([cost]), np.array([it])
