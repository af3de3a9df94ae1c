"""Stage-b initialisation: joint axes from end-effector poses, then DH parameters from the axes.

Index letters: T samples, n joints.

Random joint samples never move one joint at a time, so the classic circle-point analysis does not
apply. Instead we fit the product-of-exponentials (POE) model (Brockett 1984; Park & Okamura's
POE calibration) about a reference sample r,

    T_world_ee(q) = exp([xi_1] (q_1 - q_r1)) ... exp([xi_n] (q_n - q_rn)) T_world_ee(q_r),

where each revolute joint is a line (unit direction w_i, point p_i) in the world at configuration q_r.
POE has no parallel-axis singularity, so its least-squares fit is well conditioned; it is started from
the linear regression log(T_t T_r^-1) ~ sum_i xi_i (q_ti - q_ri) (first-order BCH), from a few reference
samples near the centre of the data, and the start with the lowest residual wins. The fitted lines are
then converted exactly to a standard DH table (common normals between consecutive axes) in our gauge
(theta_1 = d_1 = 0, last row zero), so that the DH model reproduces the POE fit exactly.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from durablevs.core.geometry import make_T, np_inv, np_T, so3_exp
from durablevs.core.jacobians import poe_points_jacobians
from durablevs.core.residuals import points_residual
from durablevs.solvers import Var, levenberg_marquardt

Tensor = torch.Tensor


def se3_log_np(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) [v, w] twist coordinates of the true SE(3) logarithm (spatial twist)."""
    R = T[..., :3, :3].reshape(-1, 3, 3)
    t = T[..., :3, 3].reshape(-1, 3)
    w = Rotation.from_matrix(R).as_rotvec().reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    z = np.zeros(len(w))
    W = np.stack([np.stack([z, -w[:, 2], w[:, 1]], 1), np.stack([w[:, 2], z, -w[:, 0]], 1),
                  np.stack([-w[:, 1], w[:, 0], z], 1)], 1)  # (N, 3, 3) the hat of w
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = ths / 2 / np.tan(ths / 2)
    coef = np.where(small, 0.0, (1 - a) / ths**2)
    Vinv = np.eye(3) - 0.5 * W + coef[:, None, None] * (W @ W)
    out = np.concatenate([np.einsum("nij,nj->ni", Vinv, t), w], 1)
    return out.reshape(T.shape[:-2] + (6,))


def poe_fk(dq: Tensor, w: Tensor, p: Tensor, M: Tensor) -> Tensor:
    """dq (T, n), axis directions w (n, 3) (normalised inside), points p (n, 3), M (4, 4) -> (T, 4, 4)."""
    wn = w / w.norm(dim=-1, keepdim=True)
    R = so3_exp(wn * dq[..., None])  # (T, n, 3, 3)
    eye = torch.eye(3, dtype=dq.dtype)
    t = ((eye - R) @ p[:, :, None])[..., 0]  # (T, n, 3)
    E = make_T(R, t)
    out = E[:, 0]
    for i in range(1, dq.shape[1]):
        out = out @ E[:, i]
    return out @ M


def fit_poe(q: np.ndarray, T_obs: np.ndarray, pts: np.ndarray, n_starts: int = 4, max_iter: int = 60,
            outlier_factor: float = 4.0):
    """Fit POE axes. q (T, n), T_obs (T, 4, 4), pts (k, 3) points in the ee frame used to measure pose error.

    Stage-a poses of samples seen by few features (one marker in one camera) can be wrong while fitting
    their pixels (the planar-pose ambiguity), so after each fit the samples whose residual exceeds
    ``outlier_factor`` x the median are dropped and the fit repeated (twice).
    Returns (w (n, 3) unit, p (n, 3), M (4, 4), q_ref (n,), rms, inliers (T,) bool) of the best start.
    """
    Tn, n = q.shape
    centre = np.median(q, 0)
    order = np.argsort(np.linalg.norm(q - centre, axis=1))
    best = None
    T_obs_t = torch.as_tensor(T_obs)
    pts_t = torch.as_tensor(pts)
    for r in order[: min(n_starts, Tn)]:
        dq = q - q[r]
        Y = se3_log_np(np.einsum("tij,jk->tik", T_obs, np_inv(T_obs[r])))  # (T, 6) spatial twists [v, w]
        wts = np.exp(-0.5 * (np.linalg.norm(dq, axis=1) / (np.median(np.linalg.norm(dq, axis=1)) + 1e-9)) ** 2)
        A = dq * wts[:, None]
        J, *_ = np.linalg.lstsq(A, Y * wts[:, None], rcond=None)  # (n, 6)
        w0 = J[:, 3:]
        nrm = np.linalg.norm(w0, axis=1, keepdims=True)
        w0 = np.where(nrm > 1e-6, w0 / np.maximum(nrm, 1e-12), np.array([0, 0, 1.0]))
        v0 = J[:, :3] / np.maximum(nrm, 1e-6)
        p0 = np.cross(w0, v0)  # point on the axis closest to the origin: v = -w x p = p x w
        gl = {
            "w": Var(torch.as_tensor(w0.copy())),
            "p": Var(torch.as_tensor(p0.copy())),
            "M": Var(torch.as_tensor(T_obs[r].copy()), "se3_right"),
        }
        dq_t = torch.as_tensor(dq)
        inl = np.ones(Tn, bool)
        for _round in range(3):
            sel = torch.as_tensor(inl, dtype=torch.float64)[:, None]

            def res(v, dq_t=dq_t, sel=sel):
                return points_residual(poe_fk(dq_t, v["w"], v["p"], v["M"]), T_obs_t, pts_t) * sel, None

            def jac(v, dq_t=dq_t, sel=sel):
                J = poe_points_jacobians(dq_t, v["w"], v["p"], v["M"], pts_t)
                return {k: J[k] * sel.reshape(-1, *([1] * (J[k].dim() - 1))) for k in J}, {}

            out = levenberg_marquardt(res, gl, max_iter=max_iter, group=3, jac_fn=jac)
            with torch.no_grad():
                e = points_residual(poe_fk(dq_t, gl["w"].value, gl["p"].value, gl["M"].value), T_obs_t, pts_t)
            e_t = np.sqrt((e.numpy() ** 2).mean(1))
            new_inl = e_t <= outlier_factor * np.median(e_t[inl]) + 1e-12
            if new_inl.sum() < max(n + 2, Tn // 2) or (new_inl == inl).all():
                break
            inl = new_inl
        rms = float(np.sqrt((e_t[inl] ** 2).mean()))
        prev = None if best is None else best[4]
        if best is None or rms < best[4]:
            w = out.values["w"].numpy()
            w = w / np.linalg.norm(w, axis=1, keepdims=True)
            best = (w, out.values["p"].numpy(), out.values["M"].numpy(), q[r].copy(), rms, inl.copy())
        if prev is not None and abs(rms - prev) <= 0.05 * max(rms, prev):
            break  # two starts agree: the same basin, further starts would find it again
    return best


PARALLEL_SIN = np.sin(np.radians(3.0))
"""Consecutive axes are treated as parallel when closer than 3 deg, or when their common normal would
meet the previous axis farther than the arm's reach from the previous origin: between nearly parallel
axes the common normal runs off towards infinity (DH's parallel-axis singularity) and a fitted axis a few
degrees off its true parallel direction would give link offsets d of several arm lengths. The normal is
then placed through the previous origin (d = 0), the parametrisation a parallel-axis robot (UR, xArm
joints 2-3) has by design, and stage b refines the small twist that remains."""


def _common_normal(p1, u1, p2, u2, x_prev, o_prev, reach=np.inf):
    """Common normal from line (p1, u1) to line (p2, u2): (foot on line 1, foot on line 2, x direction)."""
    cr = np.cross(u1, u2)
    far = False
    if np.linalg.norm(cr) >= PARALLEL_SIN:
        x = cr / np.linalg.norm(cr)
        s, t, a = np.linalg.solve(np.stack([u1, -u2, x], 1), p2 - p1)
        far = np.linalg.norm(p1 + s * u1 - o_prev) > reach
    if np.linalg.norm(cr) < PARALLEL_SIN or far:  # (nearly) parallel: the normal through the previous origin
        f1 = o_prev
        d = (p2 - f1) - np.dot(p2 - f1, u1) * u1
        if np.linalg.norm(d) < 1e-6:  # coincident
            return f1, f1, x_prev
        return f1, f1 + d, d / np.linalg.norm(d)
    x = cr / np.linalg.norm(cr)
    # solve p1 + s u1 + a x = p2 + t u2
    A = np.stack([u1, -u2, x], 1)
    s, t, a = np.linalg.solve(A, p2 - p1)
    return p1 + s * u1, p2 + t * u2, x


def axes_to_dh(w: np.ndarray, p: np.ndarray, q_ref: np.ndarray, centre: np.ndarray | None = None):
    """Lines of the n joint axes at configuration q_ref -> (T_world_base (4, 4), dh (n, 4), T_world_n(q_ref)).

    Gauge: theta_offset_1 = d_1 = 0 and the last row zero (frame n = frame n-1 turned by q_n).
    ``centre``: a point on the arm at q_ref, e.g. the features' centroid (sets where "near the arm" is;
    default: the centroid of the axes' points).
    """
    n = len(w)
    # points on each axis closest to the end-effector, and the arm's reach from there
    e = np.asarray(centre, float) if centre is not None else p.mean(0)
    p = p + ((e - p) * w).sum(1, keepdims=True) * w
    reach = 1.5 * max(float(np.linalg.norm(p - e, axis=1).max()), 1e-9)
    frames = []  # frames 0 .. n-1 (z_i = axis i+1)
    z0 = w[0]
    if n >= 2:
        f1, _, x1 = _common_normal(p[0], w[0], p[1], w[1], _perp(z0), p[0], reach)
    else:
        f1, x1 = p[0], _perp(z0)
    # frame 0: origin at the foot of the first common normal (d_1 = 0), x_0 such that theta_1 = 0
    c, s = np.cos(-q_ref[0]), np.sin(-q_ref[0])
    x0 = c * x1 + s * np.cross(z0, x1) + (1 - c) * np.dot(z0, x1) * z0
    frames.append(_frame(x0, z0, f1))
    o_prev, x_prev = f1, x0
    for i in range(1, n):
        foot1, foot2, x = _common_normal(p[i - 1], w[i - 1], p[i], w[i], x_prev, o_prev, reach)
        frames.append(_frame(x, w[i], foot2))
        o_prev, x_prev = foot2, x
    dh = np.zeros((n, 4))
    for i in range(1, n):
        Fp, Fi = frames[i - 1], frames[i]
        zp, xp, op = Fp[:3, 2], Fp[:3, 0], Fp[:3, 3]
        xi, zi, oi = Fi[:3, 0], Fi[:3, 2], Fi[:3, 3]
        theta = np.arctan2(np.dot(np.cross(xp, xi), zp), np.dot(xp, xi))
        d = np.dot(oi - op, zp)
        a = np.dot(oi - op, xi)
        alpha = np.arctan2(np.dot(np.cross(zp, zi), xi), np.dot(zp, zi))
        dh[i - 1] = [theta - q_ref[i - 1], d, a, alpha]
    dh[0, 0] = 0.0
    dh[0, 1] = 0.0
    T_base = frames[0]
    Fn1 = frames[n - 1]
    cz, sz = np.cos(q_ref[n - 1]), np.sin(q_ref[n - 1])
    Rz = np_T(np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]]), np.zeros(3))
    return T_base, dh, Fn1 @ Rz


def _perp(z):
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = a - np.dot(a, z) * z
    return x / np.linalg.norm(x)


def _frame(x, z, o):
    x = x - np.dot(x, z) * z
    x /= np.linalg.norm(x)
    return np_T(np.stack([x, np.cross(z, x), z], 1), o)
