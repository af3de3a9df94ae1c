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

Prismatic joints: a slide's twist is a pure translation, exp([xi_i] dq_i) = translation by v_i dq_i, with v_i
its direction times the scale of the stage-a world (model units per metre, q in metres). Without declared
joint types (``fit_poe_typed(..., joint_types=None)``) each joint is classified from the linear regression: a
revolute joint turns by exactly dq_i, so its fitted rotation rate |w_i| is near 1, a slide's near 0; when some
joint looks prismatic, the chain is fitted both ways (those joints as slides, and all revolute) and the slides are
kept when they explain the poses at least as well (at most 1.25 x the all-revolute residual; a slide has 3
parameters against the screw's 6). The slides' mean |v_i| is the metric scale of the stage-a world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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


def poe_fk(dq: Tensor, w: Tensor, p: Tensor, M: Tensor, prismatic=None) -> Tensor:
    """dq (T, n), axis directions w (n, 3) (normalised inside), points p (n, 3), M (4, 4) -> (T, 4, 4).
    prismatic (n,) bool or None: those joints translate by w_i dq_i (w_i not normalised, p_i unused)."""
    n = dq.shape[1]
    pm = torch.zeros(n, dtype=torch.bool) if prismatic is None else torch.as_tensor(prismatic, dtype=torch.bool)
    wn = w / w.norm(dim=-1, keepdim=True)
    R = so3_exp(wn * dq[..., None] * (~pm)[:, None])  # (T, n, 3, 3)
    eye = torch.eye(3, dtype=dq.dtype)
    t = torch.where(pm[:, None], w * dq[..., None], ((eye - R) @ p[:, :, None])[..., 0])  # (T, n, 3)
    E = make_T(R, t)
    out = E[:, 0]
    for i in range(1, dq.shape[1]):
        out = out @ E[:, i]
    return out @ M


@dataclass
class PoeFit:
    """The POE fit of a chain (``fit_poe_typed``). w (n, 3): unit axis (revolute) or slide direction (prismatic);
    p (n, 3): a point on each revolute axis; M (4, 4) the ee pose at q_ref (n,); rms the pose residual (model
    units of the stage-a world); inliers (T,) bool; joint_types (n letters, "R"/"P"); scale: model units per metre
    (the slides' mean |v|; 1.0 without slides); rms_by_types: the residual of each type string tried."""

    w: np.ndarray
    p: np.ndarray
    M: np.ndarray
    q_ref: np.ndarray
    rms: float
    inliers: np.ndarray
    joint_types: str
    scale: float = 1.0
    rms_by_types: dict = field(default_factory=dict)


ROTATION_RATE_SPLIT = 0.5
"""A joint whose regressed rotation rate |w_i| (rad per unit q) is below this looks prismatic (revolute: 1)."""
SLIDE_PREFERENCE = 1.25
"""Detected slides are kept when their fit's residual is at most this multiple of the all-revolute one."""
COMPARE_ITER = 20
"""Iterations of the quick all-revolute comparison fit (a full fit follows when it comes within 2x)."""


def fit_poe(q: np.ndarray, T_obs: np.ndarray, pts: np.ndarray, n_starts: int = 4, max_iter: int = 60,
            outlier_factor: float = 4.0):
    """Fit POE axes of a revolute chain. q (T, n), T_obs (T, 4, 4), pts (k, 3) points in the ee frame used to
    measure pose error. Returns (w (n, 3) unit, p (n, 3), M (4, 4), q_ref (n,), rms, inliers (T,) bool) of the
    best start; see ``fit_poe_typed`` (chains with slides, detection)."""
    f = _fit(q, T_obs, pts, "R" * q.shape[1], n_starts, max_iter, outlier_factor)
    return f.w, f.p, f.M, f.q_ref, f.rms, f.inliers


def regressed_rotation_rates(q: np.ndarray, T_obs: np.ndarray) -> np.ndarray:
    """(n,) |w_i| of the linear regression log(T_t T_r^-1) ~ sum_i xi_i dq_i about the most central sample."""
    r = int(np.argmin(np.linalg.norm(q - np.median(q, 0), axis=1)))
    J = _regression(q, T_obs, r)
    return np.linalg.norm(J[:, 3:], axis=1)


def fit_poe_typed(q: np.ndarray, T_obs: np.ndarray, pts: np.ndarray, joint_types: str | None = None,
                  n_starts: int = 4, max_iter: int = 60, outlier_factor: float = 4.0) -> PoeFit:
    """Fit the POE chain with the given joint types (n letters R/P), or detect them (None); see the module
    docstring. q (T, n), T_obs (T, 4, 4), pts (k, 3) -> PoeFit."""
    n = q.shape[1]
    if joint_types is not None:
        return _fit(q, T_obs, pts, joint_types, n_starts, max_iter, outlier_factor)
    rates = regressed_rotation_rates(q, T_obs)
    guess = "".join("P" if r < ROTATION_RATE_SPLIT else "R" for r in rates)
    if "P" not in guess:
        best = _fit(q, T_obs, pts, guess, n_starts, max_iter, outlier_factor)
        best.rms_by_types = {guess: best.rms}
        return best
    fit_p = _fit(q, T_obs, pts, guess, n_starts, max_iter, outlier_factor)
    # the all-revolute alternative gets one start and COMPARE_ITER iterations: a screw turning q_i radians
    # per metre cannot mimic a slide, so its residual stays far above; a full fit only when it comes close
    fit_r = _fit(q, T_obs, pts, "R" * n, 1, COMPARE_ITER, outlier_factor)
    if fit_p.rms > SLIDE_PREFERENCE * fit_r.rms / 2:
        fit_r = _fit(q, T_obs, pts, "R" * n, n_starts, max_iter, outlier_factor)
    best = fit_p if fit_p.rms <= SLIDE_PREFERENCE * fit_r.rms else fit_r
    best.rms_by_types = {guess: fit_p.rms, "R" * n: fit_r.rms}
    return best


def _regression(q, T_obs, r):
    """(n, 6) twists [v, w] per unit joint motion from the weighted linear regression about sample r."""
    dq = q - q[r]
    Y = se3_log_np(np.einsum("tij,jk->tik", T_obs, np_inv(T_obs[r])))  # (T, 6) spatial twists [v, w]
    wts = np.exp(-0.5 * (np.linalg.norm(dq, axis=1) / (np.median(np.linalg.norm(dq, axis=1)) + 1e-9)) ** 2)
    J, *_ = np.linalg.lstsq(dq * wts[:, None], Y * wts[:, None], rcond=None)  # (n, 6)
    return J


def _fit(q, T_obs, pts, types, n_starts, max_iter, outlier_factor) -> PoeFit:
    Tn, n = q.shape
    pm = np.array([t == "P" for t in types])
    centre = np.median(q, 0)
    order = np.argsort(np.linalg.norm(q - centre, axis=1))
    best = None
    T_obs_t = torch.as_tensor(T_obs)
    pts_t = torch.as_tensor(pts)
    p_free = torch.as_tensor(~pm)[:, None].expand(n, 3).clone()
    for r in order[: min(n_starts, Tn)]:
        dq = q - q[r]
        J = _regression(q, T_obs, r)
        w0 = J[:, 3:]
        nrm = np.linalg.norm(w0, axis=1, keepdims=True)
        w0 = np.where(nrm > 1e-6, w0 / np.maximum(nrm, 1e-12), np.array([0, 0, 1.0]))
        v0 = J[:, :3] / np.maximum(nrm, 1e-6)
        p0 = np.cross(w0, v0)  # point on the axis closest to the origin: v = -w x p = p x w
        # a slide: its translation per unit q (not normalised; its length is the world's scale)
        w0[pm] = J[pm, :3] + np.where(np.linalg.norm(J[pm, :3], axis=1, keepdims=True) > 1e-9, 0.0, 1e-3)
        p0[pm] = 0.0
        gl = {
            "w": Var(torch.as_tensor(w0.copy())),
            "p": Var(torch.as_tensor(p0.copy()), free=p_free if pm.any() else None),
            "M": Var(torch.as_tensor(T_obs[r].copy()), "se3_right"),
        }
        dq_t = torch.as_tensor(dq)
        inl = np.ones(Tn, bool)
        for _round in range(3):
            sel = torch.as_tensor(inl, dtype=torch.float64)[:, None]

            def res(v, dq_t=dq_t, sel=sel):
                return points_residual(poe_fk(dq_t, v["w"], v["p"], v["M"], pm), T_obs_t, pts_t) * sel, None

            def jac(v, rows=slice(None), dq_t=dq_t, sel=sel):  # rows: the solver's chunk of samples
                J = poe_points_jacobians(dq_t[rows], v["w"], v["p"], v["M"], pts_t, pm)
                return {k: J[k] * sel[rows].reshape(-1, *([1] * (J[k].dim() - 1))) for k in J}, {}

            out = levenberg_marquardt(res, gl, max_iter=max_iter, group=3, jac_fn=jac)
            with torch.no_grad():
                e = points_residual(poe_fk(dq_t, gl["w"].value, gl["p"].value, gl["M"].value, pm), T_obs_t, pts_t)
            e_t = np.sqrt((e.numpy() ** 2).mean(1))
            new_inl = e_t <= outlier_factor * np.median(e_t[inl]) + 1e-12
            if new_inl.sum() < max(n + 2, Tn // 2) or (new_inl == inl).all():
                break
            inl = new_inl
        rms = float(np.sqrt((e_t[inl] ** 2).mean()))
        prev = None if best is None else best.rms
        if best is None or rms < best.rms:
            w = out.values["w"].numpy()
            lens = np.linalg.norm(w, axis=1)
            scale = float(lens[pm].mean()) if pm.any() else 1.0
            w = w / lens[:, None]
            best = PoeFit(w, out.values["p"].numpy(), out.values["M"].numpy(), q[r].copy(), rms, inl.copy(), types,
                          scale)
        if prev is not None and abs(rms - prev) <= 0.05 * max(rms, prev):
            break  # two starts agree: the same basin, further starts would find it again
    assert best is not None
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


def axes_to_dh(w: np.ndarray, p: np.ndarray, q_ref: np.ndarray, centre: np.ndarray | None = None,
               joint_types: str | None = None):
    """Lines of the n joint axes at configuration q_ref -> (T_world_base (4, 4), dh (n, 4), T_world_n(q_ref)).

    Gauge: theta_offset_1 = d_1 = 0 and the last row zero (frame n = frame n-1 moved by q_n), and for slides
    (``joint_types`` n letters R/P, None: all R; w is their direction, p unused) the placement of
    ``durablevs.core.gauge.dh_free_mask``: a slide's axis through the previous frame's origin, a leading block
    of slides meeting the first revolute axis at the foot of its common normal with the next axis.
    ``centre``: a point on the arm at q_ref, e.g. the features' centroid (sets where "near the arm" is;
    default: the centroid of the axes' points).
    """
    n = len(w)
    types = joint_types or "R" * n
    rev = np.array([t == "R" for t in types])
    # points on each axis closest to the end-effector, and the arm's reach from there
    e = np.asarray(centre, float) if centre is not None else (p[rev].mean(0) if rev.any() else np.zeros(3))
    p = p + ((e - p) * w).sum(1, keepdims=True) * w
    reach = 1.5 * max(float(np.linalg.norm(p[rev] - e, axis=1).max()) if rev.any() else 0.0, 1e-9)
    frames: list = [None] * n  # frames 0 .. n-1 (z_i = axis i+1)
    k = int(np.argmax(rev)) if rev.any() else n  # the first revolute joint
    if k == 0:
        z0 = w[0]
        if n >= 2 and types[1] == "P":  # the slide's axis passes through the origin (d_1 = a_1 = 0)
            f1, x1 = p[0], _normal_direction(w[0], w[1], _perp(z0))
        elif n >= 2:
            f1, _, x1 = _common_normal(p[0], w[0], p[1], w[1], _perp(z0), p[0], reach)
        else:
            f1, x1 = p[0], _perp(z0)
        # frame 0: origin at the foot of the first common normal (d_1 = 0), x_0 such that theta_1 = 0
        c, s = np.cos(-q_ref[0]), np.sin(-q_ref[0])
        x0 = c * x1 + s * np.cross(z0, x1) + (1 - c) * np.dot(z0, x1) * z0
        frames[0] = _frame(x0, z0, f1)
        start = 1
    else:  # leading slides: all their frames' origins on the first revolute axis' foot o, shifted by q_ref
        top = min(k, n - 1)
        if k < n - 1:
            o = _common_normal(p[k], w[k], p[k + 1], w[k + 1], _perp(w[k]), p[k], reach)[0]
        else:
            o = p[k] if k < n else e
        xs = [_perp(w[0])]
        for j in range(1, top + 1):
            xs.append(_normal_direction(w[j - 1], w[j], xs[-1]))
        if top >= 1:
            xs[0] = xs[1]
        og = [o] * (top + 1)
        for j in range(top - 1, -1, -1):
            og[j] = og[j + 1] - q_ref[j] * w[j]
        for j in range(top + 1):
            frames[j] = _frame(xs[j], w[j], og[j])
        start = top + 1
    for i in range(start, n):
        o_prev, x_prev = frames[i - 1][:3, 3], frames[i - 1][:3, 0]
        if types[i] == "P":
            origin = o_prev + (q_ref[i - 1] * w[i - 1] if types[i - 1] == "P" else 0.0)
            frames[i] = _frame(_normal_direction(w[i - 1], w[i], x_prev), w[i], origin)
            continue
        p_prev = o_prev if types[i - 1] == "P" else p[i - 1]
        _, foot2, x = _common_normal(p_prev, w[i - 1], p[i], w[i], x_prev, o_prev, reach)
        frames[i] = _frame(x, w[i], foot2)
    dh = np.zeros((n, 4))
    for i in range(1, n):
        Fp, Fi = frames[i - 1], frames[i]
        zp, xp, op = Fp[:3, 2], Fp[:3, 0], Fp[:3, 3]
        xi, zi, oi = Fi[:3, 0], Fi[:3, 2], Fi[:3, 3]
        theta = np.arctan2(np.dot(np.cross(xp, xi), zp), np.dot(xp, xi))
        d = np.dot(oi - op, zp)
        a = np.dot(oi - op, xi)
        alpha = np.arctan2(np.dot(np.cross(zp, zi), xi), np.dot(zp, zi))
        if types[i - 1] == "P":
            dh[i - 1] = [theta, d - q_ref[i - 1], a, alpha]
        else:
            dh[i - 1] = [theta - q_ref[i - 1], d, a, alpha]
    dh[0, 0] = 0.0
    dh[0, 1] = 0.0
    T_base = frames[0]
    Fn1 = frames[n - 1]
    if types[n - 1] == "P":
        last = np_T(np.eye(3), np.array([0.0, 0.0, q_ref[n - 1]]))
    else:
        cz, sz = np.cos(q_ref[n - 1]), np.sin(q_ref[n - 1])
        last = np_T(np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1.0]]), np.zeros(3))
    return T_base, dh, Fn1 @ last


def _normal_direction(u1, u2, x_prev):
    """The common normal's direction u1 x u2 of two intersecting axes (x_prev when they are parallel)."""
    cr = np.cross(u1, u2)
    nr = np.linalg.norm(cr)
    return cr / nr if nr > 1e-9 else x_prev


def _perp(z):
    a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = a - np.dot(a, z) * z
    return x / np.linalg.norm(x)


def _frame(x, z, o):
    x = x - np.dot(x, z) * z
    x /= np.linalg.norm(x)
    return np_T(np.stack([x, np.cross(z, x), z], 1), o)
