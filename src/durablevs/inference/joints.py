"""Joints from pose and joints from image: the paper's inference-by-optimisation (sec. "Inference", eq.
inf_optimization) over the joints, with the model's parameters held as data.

Index letters: T targets (queries), S starts per target, n joints, m features, c cameras, B = T * S problems.

Each query minimises the pixel (or 3-D point) residual over the joints only, each target independently, with
the batched numpy Levenberg-Marquardt (``durablevs.solvers.numpy_lm``) and the analytic Jacobians of
``durablevs.core.kernels``. The generic torch paths (``method="torch"`` / ``"lbfgs"``,
``durablevs.inference.reference``) are kept and the tests check that all of them agree.

Conventions (the same in every path):

* NaN target pixels are "don't care" (weight 0), so any subset of cameras and features can be given;
* joint limits (n, 2) are enforced by projection: every iterate is clipped to the box and joints at a bound
  whose gradient points outward are frozen for the step (projected LM with an active set);
* a tiny pull ``REG * |q - q_ref|^2`` (REG = 1e-3 px^2/rad^2, q_ref = the guess) makes the answer the solution
  nearest the guess along redundant directions (7-DoF arms) and costs ~1e-5 px elsewhere.
"""

from __future__ import annotations

import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.kernels import (
    ModelArrays,
    PixelResidual,
    frames_joint_major,
    joint_twist_columns,
    joint_twists,
    rms_per_target,
)
from durablevs.core.mounts import world_features
from durablevs.core.support import JointSupport, model_support
from durablevs.inference.pose import full_targets, solve_poses
from durablevs.inference.reference import REFERENCE_METHODS, torch_joints_solve
from durablevs.inference.results import JointsResult, default_tolerance_px, explain
from durablevs.solvers.numpy_lm import levenberg_marquardt_np

REG = 1e-3  # px^2 per rad^2: pull towards the guess (nearest solution along redundant directions)
TIE_PX = 0.25  # residuals closer than this to the best count as equally good explanations (with ``prefer``)
METHODS = ("numpy",) + REFERENCE_METHODS
POINTS_TOL_REL = 1e-3  # joints from pose: explained up to this fraction of the features' RMS radius


def check_limits(A: ModelArrays, limits):
    """limits (n, 2) [lower, upper] or None -> (lo (n,), hi (n,)) or (None, None); DVSError on a bad table."""
    if limits is None:
        return None, None
    lim = np.asarray(limits, dtype=np.float64)
    if lim.shape != (A.n, 2):
        raise DVSError(f"joint limits must have shape ({A.n}, 2) [lower, upper], found {lim.shape}")
    if not (lim[:, 0] <= lim[:, 1]).all():
        raise DVSError("joint limits must have lower <= upper in every row")
    return lim[:, 0].copy(), lim[:, 1].copy()


def check_guess(A: ModelArrays, q0, T: int):
    """q0 (T, n) or (n,) or None -> (T, n) float64 copy or None; DVSError on a bad shape or non-finite value."""
    if q0 is None:
        return None
    q0 = np.asarray(q0, dtype=np.float64)
    if q0.ndim == 1:
        q0 = np.broadcast_to(q0, (T, A.n))
    if q0.shape != (T, A.n):
        raise DVSError(f"starting joints must have shape ({T}, {A.n}) (one guess per target), found {q0.shape}")
    if not np.isfinite(q0).all():
        raise DVSError("starting joints must be finite")
    return q0.copy()


PRISMATIC_START_RANGE = 0.5
"""Metres: random starts of a prismatic joint without limits are uniform in [-0.5, 0.5] m (a revolute one's in
[-pi, pi]); with limits, in the limits clipped to this box."""


def random_starts(A: ModelArrays, count: int, lo=None, hi=None, rng=None) -> np.ndarray:
    """(count, n) joints uniform in the limits (each clipped to [-pi, pi] rad, or +-PRISMATIC_START_RANGE m for a
    prismatic joint) or in that box without limits."""
    rng = np.random.default_rng(0) if rng is None else rng
    box = np.where(A.prismatic, PRISMATIC_START_RANGE, np.pi)
    a = -box if lo is None else np.maximum(lo, -box)
    b = box.copy() if hi is None else np.minimum(hi, box)
    if lo is not None:  # limits entirely outside [-pi, pi]
        a, b = np.where(a > b, lo, a), np.where(a > b, hi, b)
    return a + rng.uniform(size=(count, A.n)) * (b - a)


def wrap_near(q: np.ndarray, ref: np.ndarray, lo=None, hi=None, prismatic=None) -> np.ndarray:
    """Shift each revolute joint of q (..., n) by multiples of 2 pi to be nearest ref (n,) or (..., n), where the
    shifted value stays within the limits: the same pose, the same pixels (the DH transform sees cos, sin only).
    ``prismatic`` (n,) bool: those joints (metres) are left as they are."""
    qn = ref + np.remainder(q - ref + np.pi, 2 * np.pi) - np.pi
    if lo is not None:
        qn = np.where((qn >= lo) & (qn <= hi), qn, q)
    if prismatic is not None:
        qn = np.where(prismatic, q, qn)
    return qn


def _add(x, d):
    return x + d


NO_SUPPORT_NOTE = ("the model records no training-joint support (learned before it was recorded): "
                   "'extrapolated' is not checked")


def support_check(sup: JointSupport | None, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """q (T, n) -> extrapolated (T,) bool, squared Mahalanobis distance (T,) under the support, note."""
    if sup is None:
        return np.zeros(q.shape[0], dtype=bool), np.full(q.shape[0], np.nan), NO_SUPPORT_NOTE
    d2 = sup.distance2(q)
    return sup.extrapolated(q, d2), d2, ""


# ---------------------------------------------------------------------------------------------------
# joints from pose


def pose_points(A: ModelArrays, T_world_ee: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    """The points that pin an end-effector pose, for inverse kinematics: T_world_ee (B, 4, 4) -> x_ee (B, m, 3)
    points fixed in the end-effector frame (None: the features p_ee themselves, a model without world features)
    and p_target (B, m, 3) where the pose puts them in the world.

    A flange feature is itself (x_ee = p_ee, p_target = T p_ee); a world feature (a mounted model's ``W`` rows,
    ``durablevs.core.mounts``) is the point the end effector sees it at (x_ee = inv(T) p_world,
    p_target = p_world): its distance weighs the pose as the scene a wrist camera sees does."""
    T = np.asarray(T_world_ee, dtype=np.float64)
    R, t = T[:, :3, :3], T[:, None, :3, 3]
    p_moved = A.p_ee @ np.swapaxes(R, -1, -2) + t
    world = world_features(A.feature_mount, A.m)
    if not world.any():
        return None, p_moved
    p_seen = (A.p_ee - t) @ R  # inv(T) p: R^T (p - t), per row
    x_ee = np.where(world[:, None], p_seen, A.p_ee)
    return x_ee, np.where(world[:, None], A.p_ee, p_moved)


def repeat_points(x_ee: np.ndarray | None, S: int, idx=None) -> np.ndarray | None:
    """x_ee (T, m, 3) or None (``pose_points``) -> each target's points S times (T S, m, 3), rows ``idx``."""
    if x_ee is None:
        return None
    x = np.repeat(x_ee, S, 0)
    return x if idx is None else x[idx]


class PointResidual:
    """3-D residuals of points fixed in the end effector against target positions p_target (B, m, 3), as a
    function of the joints q (B, n): ``residual(q)`` -> r (B, 3m), cache; ``jacobian(q, cache)`` -> J (B, 3m, n).
    x_ee (B, m, 3) the points in the end-effector frame (default the model's features ``p_ee``)."""

    def __init__(self, A: ModelArrays, p_target: np.ndarray, x_ee: np.ndarray | None = None):
        self.A, self.pt = A, p_target
        x = A.p_ee if x_ee is None else x_ee
        self.xh = np.concatenate([x, np.ones(x.shape[:-1] + (1,))], -1)  # (m, 4) or (B, m, 4)

    def residual(self, q):
        F = frames_joint_major(self.A, q)
        ph = self.xh @ np.swapaxes(F[-1], -1, -2)
        return (ph[..., :3] - self.pt).reshape(q.shape[0], -1), (F, ph)

    def jacobian(self, q, cache):
        F, ph = cache
        B, n = q.shape
        J = joint_twists(F, self.A.prismatic)[:, :, None] @ ph[None, :, :, :, None]  # (n, B, m, 3, 1)
        return J.reshape(n, B, -1).transpose(1, 2, 0)


def solve_joints_points(A: ModelArrays, p_target: np.ndarray, q0: np.ndarray, lo, hi, max_iter=50, reg=0.0,
                        x_ee: np.ndarray | None = None):
    """p_target (B, m, 3) world targets of the points x_ee (B, m, 3) (default the features p_ee) fixed in the
    end effector, q0 (B, n) starts -> q (B, n), RMS point distance (B,) in model units, iterations (B,)."""
    ev = PointResidual(A, p_target, x_ee)
    q, r, _, it = levenberg_marquardt_np(ev.residual, ev.jacobian, q0, _add, lo=lo, hi=hi,
                                         x_ref=q0.copy() if reg else None, reg=reg, max_iter=max_iter, xtol=1e-9)
    return q, np.sqrt((r * r).sum(-1) / A.m), it


def infer_joints_from_pose(model, T_world_ee, q0=None, limits=None, *, n_starts: int = 32, seed: int = 0,
                           max_iter: int = 100, tol: float | None = None) -> JointsResult:
    """Inverse kinematics under the learned model: joints whose end-effector pose is ``T_world_ee`` (T, 4, 4).

    The residual is the 3-D distance of the m features (``p_ee``) from where the target pose puts them, so
    position and orientation are weighted by the geometry of the features themselves (a mounted model's world
    features: where the end effector at the target pose sees them, ``pose_points``). With q0 (T, n) (or
    (n,)): one solve from there, which returns the solution nearest the guess; without: ``n_starts`` random
    starts per target and the best residual. limits (n, 2) optional. tol: the RMS 3-D residual (model units)
    up to which a pose counts as reached (default 1e-3 x the features' RMS distance from their centroid).
    Returns a JointsResult with q (T, n) and rms_points (T,) (RMS feature distance, model units).
    """
    t_start = time.perf_counter()
    A = ModelArrays.from_model(model)
    Tt = np.asarray(T_world_ee, dtype=np.float64)
    if Tt.ndim == 2:
        Tt = Tt[None]
    if Tt.ndim != 3 or Tt.shape[1:] != (4, 4):
        raise DVSError(f"target poses must have shape (T, 4, 4), found {Tt.shape}")
    Tn = Tt.shape[0]
    lo, hi = check_limits(A, limits)
    x_ee, p_t = pose_points(A, Tt)
    g = check_guess(A, q0, Tn)
    if g is not None:
        if lo is not None:
            g = np.clip(g, lo, hi)
        q, res, it = solve_joints_points(A, p_t, g, lo, hi, max_iter, reg=1e-9, x_ee=x_ee)
    else:
        S = int(n_starts)
        if S < 1:
            raise DVSError(f"n_starts must be >= 1, found {n_starts}")
        starts = random_starts(A, Tn * S, lo, hi, np.random.default_rng(seed))
        q, res, it = solve_joints_points(A, np.repeat(p_t, S, 0), starts, lo, hi, max_iter,
                                         x_ee=repeat_points(x_ee, S))
        best = np.argmin(res.reshape(Tn, S), 1)
        sel = np.arange(Tn) * S + best
        q, res, it = q[sel], res[sel], it[sel]
    if tol is None:
        tol = POINTS_TOL_REL * (A.feature_radius if A.feature_radius > 0 else 1.0)
    ok, reason = explain(res, tol, "units")
    ext, d2, note = support_check(model_support(A), q)
    return JointsResult(q, None, res, np.asarray(it), ok, float(tol), reason, time.perf_counter() - t_start,
                        ext, d2, note)


# ---------------------------------------------------------------------------------------------------
# joints from image


def solve_joints_image(A: ModelArrays, tgt: np.ndarray, w: np.ndarray, q0: np.ndarray, lo, hi, max_iter: int,
                       reg: float, robust=None, tgt0=None, x_ref=None):
    """The numpy joints-from-image solve on checked inputs.

    tgt (B, c, m, 2) (NaN allowed; ``tgt0`` = it with NaN -> 0 if at hand), w (B, c, m) weights, q0 (B, n),
    lo / hi (n,) or None -> q (B, n), RMS px (B,), iterations (B,). ``reg`` (px^2 / rad^2) adds
    reg |q - x_ref|^2 (x_ref (B, n), default q0): a Gaussian prior on the joints. ``robust``: Huber scale in px
    (iteratively reweighted least squares, weights min(1, k / |e|) per feature, from the residuals at the start:
    a warm start sees an outlier at once; an l2 solve first could be dragged away)."""
    B, n = q0.shape
    ev = PixelResidual(A, np.nan_to_num(tgt) if tgt0 is None else tgt0, w)

    def res(q):
        F = frames_joint_major(A, q)
        r, cache = ev.residual(F[-1])
        return r, (F, cache)

    def jac(q, cache):
        return ev.jacobian(cache[1], joint_twist_columns(cache[0], A.prismatic))

    x_ref = (q0 if x_ref is None else np.asarray(x_ref, dtype=np.float64)).copy() if reg else None
    if robust is None:
        q, r, _, it = levenberg_marquardt_np(res, jac, q0, _add, lo=lo, hi=hi, x_ref=x_ref, reg=reg,
                                             max_iter=max_iter)
        return q, rms_per_target(r, w), it
    k = float(robust)
    q, it = q0.copy(), np.zeros(B, dtype=np.int64)
    wk = w
    for p in range(8):
        r, _ = res(q)
        e = np.sqrt((r.reshape(B, A.c, A.m, 2) ** 2).sum(-1))
        e = np.where(w > 0, e / np.maximum(np.sqrt(wk), 1e-300), 0.0)  # unweighted error
        w_new = w * np.where(e > k, k / np.maximum(e, 1e-300), 1.0)
        if p and np.abs(w_new - wk).max() < 1e-3:
            break
        wk = w_new
        ev.set_weights(np.sqrt(wk))
        q, _, _, it2 = levenberg_marquardt_np(res, jac, q, _add, lo=lo, hi=hi, x_ref=x_ref, reg=reg,
                                              max_iter=max_iter)
        it = it + it2
    ev.set_weights(w)
    r, _ = res(q)
    return q, rms_per_target(r, w), it


def infer_joints(model, uv, q0=None, limits=None, *, n_starts: int = 16, cameras=None, features=None,
                 method: str = "numpy", max_iter: int = 50, seed: int = 0, fallback_px: float | None = None,
                 robust: float | None = None, prefer=None, tol_px: float | None = None) -> JointsResult:
    """Joints whose predicted feature pixels match ``uv`` (the paper's inference, eq. inf_optimization).

    model: DVSModel or ``durablevs.core.kernels.prepare(model)``. uv (T, c, m, 2) target pixels, NaN = don't
    care (or a subset given by ``cameras`` / ``features`` indices). q0 (T, n) or (n,) guesses: warm start, one
    solve per target, which returns the solution nearest the guess. Without q0, multi-start: the target pose is
    found by ``durablevs.inference.pose``, ``n_starts`` random configurations are pulled onto it by inverse
    kinematics and refined on the pixels, and the best pixel residual wins (targets with no pose start from the
    random configurations directly); with ``prefer`` (T, n) or (n,), e.g. the robot's home, the candidate
    nearest it among those whose residual is within max(1.5 x best, best + 0.25 px) (several IK branches
    explain an image about equally well; a learned model is most accurate on the branch it was trained on).
    limits (n, 2): every iterate stays inside. ``fallback_px``: with q0, targets whose warm residual is above it
    are re-solved multi-start, keeping, among candidates with residual <= max(fallback_px, 1.5 x best), the one
    nearest the guess. ``robust``: Huber scale in px (iteratively reweighted, from the start).
    method: "numpy" (fast path), "torch" (generic LM, forward-mode autodiff) or "lbfgs" (autograd + L-BFGS,
    the paper's method; no limits other than a clip at the end). tol_px: RMS pixel residual up to which a target
    counts as explained (default 3 x the model's pixel-noise sigma, else 1 px).

    Inside the data: when the model records its training joints' support (``model.meta["joint_support"]``,
    ``durablevs.core.support``) and no guess or ``prefer`` is given, half the starts are drawn from the training
    joints' distribution (and one is its mean), and among the candidates that explain the target (RMS residual
    <= the tolerance) the one nearest the training joints (Mahalanobis) wins: a learned model is validated only
    where it was trained. Every path reports whether its answer lies outside the support (``extrapolated``).

    Returns a JointsResult: q (T, n), rms_px (T,) (NaN where a target has no observed feature), iterations (T,)
    (-1 for multi-start), explained (T,), reason, seconds, extrapolated (T,), support_distance (T,), note.
    """
    t_start = time.perf_counter()
    A = ModelArrays.from_model(model)
    tgt = full_targets(A, uv, cameras, features)
    Tn = tgt.shape[0]
    lo, hi = check_limits(A, limits)
    fin = np.isfinite(tgt)
    w = fin.all(-1).astype(float)
    nobs = w.reshape(Tn, -1).sum(-1)
    g = check_guess(A, q0, Tn)
    sup = model_support(A)
    tol = default_tolerance_px(A, tol_px)
    if method not in METHODS:
        raise DVSError(f"unknown inference method {method!r}; expected one of {', '.join(METHODS)}")
    if method != "numpy":
        if g is None:
            raise DVSError(f"method {method!r} needs starting joints q0; the multi-start search uses the numpy path")
        q, res, it = torch_joints_solve(A, tgt, g, lo, hi, method, max_iter, REG)
    elif g is not None:
        if lo is not None:
            g = np.clip(g, lo, hi)
        q, res, it = solve_joints_image(A, tgt, w, g, lo, hi, max_iter, REG, robust, np.where(fin, tgt, 0.0))
        if fallback_px is not None:
            bad = np.nonzero(~(res <= fallback_px) & (nobs > 0))[0]
            if len(bad):
                qc, rc = multistart(A, tgt[bad], w[bad], lo, hi, n_starts, max_iter, seed, robust, keep_all=True,
                                    prefer=g[bad])
                for k, t in enumerate(bad):
                    cand_q = np.concatenate([q[t][None], qc[k]])
                    cand_r = np.concatenate([res[t][None], rc[k]])
                    ok = cand_r <= max(fallback_px, 1.5 * np.nanmin(cand_r))
                    d = np.linalg.norm(cand_q - g[t], axis=-1)
                    b = np.argmin(np.where(ok, d, np.inf))
                    q[t], res[t] = cand_q[b], cand_r[b]
    else:
        pref = None if prefer is None else check_guess(A, prefer, Tn)
        q, res = multistart(A, tgt, w, lo, hi, n_starts, max_iter, seed, robust, prefer=pref, support=sup,
                            tol=tol)
        it = np.full(Tn, -1)
    res = np.where(nobs > 0, res, np.nan)
    ok, reason = explain(res, tol)
    ext, d2, note = support_check(sup, q)
    return JointsResult(q, res, None, np.asarray(it), ok, tol, reason, time.perf_counter() - t_start, ext, d2, note)


def multistart(A: ModelArrays, tgt, w, lo, hi, n_starts, max_iter, seed, robust, keep_all=False, prefer=None,
               support: JointSupport | None = None, tol: float | None = None):
    """Multi-start search for T targets: pose -> IK from S random starts -> image refinement; best residual.

    tgt (T, c, m, 2), w (T, c, m), prefer (T, n) or None -> q (T, n), RMS px (T,); with ``keep_all`` every
    candidate: q (T, S, n), RMS px (T, S) (inf where not finite). With a ``support`` (and no ``prefer``):
    S // 2 of the starts are training-like draws and one more is the training mean; the answer is, among the
    candidates with residual <= ``tol`` px, the one of smallest Mahalanobis distance (the best residual when
    none is within ``tol``)."""
    Tn = tgt.shape[0]
    S = int(n_starts)
    if S < 1:
        raise DVSError(f"n_starts must be >= 1, found {n_starts}")
    rng = np.random.default_rng(seed)
    use_support = support is not None and prefer is None and not keep_all
    starts = random_starts(A, Tn * S, lo, hi, rng)
    if use_support:
        assert support is not None  # use_support checked it
        k = S // 2
        tl = support.draw(Tn * k, rng).reshape(Tn, k, A.n)
        starts = np.concatenate([starts.reshape(Tn, S, A.n)[:, :S - k], tl,
                                 np.broadcast_to(support.mean, (Tn, 1, A.n))], 1).reshape(-1, A.n)
        if lo is not None:
            starts = np.clip(starts, lo, hi)
        S += 1
    T_pose, pres, _ = solve_poses(A, tgt)
    have = np.isfinite(pres)
    if have.any():
        idx = np.nonzero(np.repeat(have, S))[0]
        x_ee, p_t = pose_points(A, T_pose)
        qi, _, _ = solve_joints_points(A, np.repeat(p_t, S, 0)[idx], starts[idx], lo, hi, 60,
                                       x_ee=repeat_points(x_ee, S, idx))
        starts[idx] = qi
    if prefer is not None:  # the preferred joints are a start too (a warm solve from there)
        p0 = prefer if lo is None else np.clip(prefer, lo, hi)
        starts = np.concatenate([starts.reshape(Tn, S, A.n), p0[:, None]], 1).reshape(-1, A.n)
        S += 1
    tb = np.repeat(tgt, S, 0)
    wb = np.repeat(w, S, 0)
    q, res, _ = solve_joints_image(A, tb, wb, starts, lo, hi, max(max_iter, 50), 0.0, robust)
    res = np.where(np.isfinite(res), res, np.inf).reshape(Tn, S)
    q = q.reshape(Tn, S, A.n)
    ref = (np.zeros(A.n) if support is None else support.mean) if prefer is None else prefer[:, None, :]
    q = wrap_near(q, ref, lo, hi, A.prismatic)
    if keep_all:
        return q, res
    best = np.argmin(res, 1)
    if use_support:  # among the explanations, the one nearest the training joints
        assert support is not None  # use_support checked it
        good = res <= (np.inf if tol is None else tol)
        d2 = np.where(good, support.distance2(q), np.inf)
        best = np.where(good.any(1), np.argmin(d2, 1), best)
    if prefer is not None:  # among equally good explanations, the one nearest the preferred joints
        tie = res <= np.maximum(1.5 * res[np.arange(Tn), best], res[np.arange(Tn), best] + TIE_PX)[:, None]
        d = np.linalg.norm(q - prefer[:, None, :], axis=-1)
        best = np.argmin(np.where(tie, d, np.inf), 1)
    return q[np.arange(Tn), best], res[np.arange(Tn), best]
