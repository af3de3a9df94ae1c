"""Pose from image: end-effector poses whose predicted feature pixels match target pixels (a multi-view PnP
under the learned model).

Index letters: T targets, B = starts over all targets, m features, c cameras.

Three ways in, cheapest first: the closed-form multi-camera pose (``pose_dlt``: the algebraic error is linear in
[R | t], exact on exact pixels), PnP in one camera (OpenCV IPPE / SQPnP) and the Kabsch fit of triangulated
features (``pose_candidates``); then Gauss-Newton on the pixel residual, single-query (``pose_gauss_newton``, the
control-loop call) or batched and damped (``refine_poses``, ``durablevs.solvers.numpy_lm``).

Mounted models (hand cameras, world features; ``durablevs.core.mounts``): there is no closed-form multi-camera
pose (``ModelArrays.dlt`` is None) and no single-query Gauss-Newton (it reads fixed camera matrices); a hand
camera's PnP start comes from the world features it sees (T_cam_world, then T_world_ee = inv(T_cam_world)
T_cam_ee), a fixed camera's from the flange features, triangulation from flange features in fixed cameras only;
every start is refined on all cameras together by ``refine_poses``.

Residual conventions (as every query, see ``durablevs.core.kernels.PixelResidual``): NaN target pixels are
"don't care"; an observed feature at or behind its camera gets the cheirality residual.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.linalg import lapack

from durablevs.core.errors import DVSError
from durablevs.core.geometry import MIN_DEPTH, kabsch, np_inv, triangulate_dlt
from durablevs.core.kernels import (
    ModelArrays,
    PixelResidual,
    pose_retract,
    pose_twists,
    rms_per_target,
    undistort_pixels,
)
from durablevs.core.mounts import hand_cameras, world_features
from durablevs.inference.results import PoseResult, default_tolerance_px, explain
from durablevs.solvers.numpy_lm import levenberg_marquardt_np

POSE_TOL_PX = 1e-3  # the single-query pose solver stops when the next step would move pixels by less (RMS)
_ONES2 = np.ones(2)
_T_LAST_ROW = np.eye(4)  # copied, then [R | t] written over the top 3 rows


def full_targets(A: ModelArrays, uv, cameras=None, features=None) -> np.ndarray:
    """uv (T, c', m', 2) (or one target (c', m', 2)) for the given ``cameras`` / ``features`` indices (default all)
    -> (T, c, m, 2) float64 with NaN elsewhere. Raises DVSError on a wrong shape or index."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim == 3:
        uv = uv[None]
    if cameras is None and features is None and uv.shape[1:] == A.uv_shape:  # the control-loop call
        return uv
    cams = np.arange(A.c) if cameras is None else np.asarray(cameras, dtype=int).reshape(-1)
    feats = np.arange(A.m) if features is None else np.asarray(features, dtype=int).reshape(-1)
    if uv.ndim != 4 or uv.shape[1:] != (len(cams), len(feats), 2):
        raise DVSError(f"target pixels must have shape (T, {len(cams)}, {len(feats)}, 2) (T targets, cameras, "
                       f"features, [u, v]) for this model, found {tuple(uv.shape)}")
    if len(cams) and (cams.min() < 0 or cams.max() >= A.c):
        raise DVSError(f"camera indices must be in 0..{A.c - 1}, found {cams.tolist()}")
    if len(feats) and (feats.min() < 0 or feats.max() >= A.m):
        raise DVSError(f"feature indices must be in 0..{A.m - 1}, found {feats.tolist()}")
    if cameras is None and features is None:
        return uv
    full = np.full((uv.shape[0], A.c, A.m, 2), np.nan)
    full[:, cams[:, None], feats[None, :]] = uv
    return full


def refine_poses(A: ModelArrays, target: np.ndarray, w: np.ndarray, T0: np.ndarray, max_iter: int = 50):
    """Damped Gauss-Newton (numpy LM) on the pixel residual, B poses at once.

    target (B, c, m, 2) (NaN allowed), w (B, c, m) weights, T0 (B, 4, 4) starting T_world_ee -> T_world_ee
    (B, 4, 4), RMS px (B,), iterations (B,)."""
    ev = PixelResidual(A, np.nan_to_num(target), w)
    B = T0.shape[0]

    def jac(x, cache):
        return ev.jacobian(cache, pose_twists(x).reshape(B, 6, 12).transpose(0, 2, 1))

    Tb, r, _, it = levenberg_marquardt_np(ev.residual, jac, T0, pose_retract, max_iter=max_iter)
    return Tb, rms_per_target(r, w), it


def pose_dlt(A: ModelArrays, t: np.ndarray, tol_px: float = POSE_TOL_PX):
    """Closed-form pose from one target seen by any number of calibrated cameras (a multi-camera DLT).

    t (2 c m,) the target's pixels flattened from (c, m, 2), NaN where not observed. Minimizes the algebraic
    error sum |h_z u - h_u|^2 over the observed coordinates (the pixel error times the depth; linear in the
    unknowns of ``durablevs.core.kernels.DLT``): one (K, K) normal-equation solve, then the nearest rotation
    (SVD). Exact on noise-free pixels; on noisy ones a start a few Gauss-Newton steps from the optimum. With one
    camera (the scale of the fitted motion is free) or too few features the system is singular or the fit
    meaningless: ``dlt_start_ok`` says whether the result may start an iteration.

    Returns (T_world_ee (4, 4), sv (3,) the singular values of the fitted rotation block, rms), or None (no
    usable layout, a singular system). rms is the RMS pixel distance of T to the target when T explains it
    exactly: below ``tol_px^2`` RMS, with at least ``DLT.min_obs`` features seen, all in front of their
    cameras, a proper rotation (one (16,) @ (16, 4 c m) product of T with ``DLT.G16``, no Jacobian); else None.
    """
    D = A.dlt
    if D is None:
        return None
    ok = np.isfinite(t)
    tz = np.where(ok, t, 0.0)
    n = D.n
    S = np.concatenate((ok, tz, tz * tz)) @ D.O  # the normal matrix (packed) and the right-hand side
    x, info = lapack.dppsv(D.K, S[:n], S[n:, None])  # (LAPACK overwrites S[:n] with the factor)
    if info != 0:
        return None
    T = _T_LAST_ROW.copy()
    R = T[:3, :3]
    if D.k == 3:
        sv, U, Vt = cv2.SVDecomp(x[:9].reshape(3, 3))
        np.matmul(U, Vt, out=R)
        T[:3, 3] = x[9:, 0]
    else:  # R b3 = (R b1) x (R b2)
        a0, b0, a1, b1, a2, b2 = x[:6, 0].tolist()
        sv, U, Vt = cv2.SVDecomp(np.array([[a0, b0, a1 * b2 - a2 * b1], [a1, b1, a2 * b0 - a0 * b2],
                                           [a2, b2, a0 * b1 - a1 * b0]]) @ D.B3.T)
        np.matmul(U, Vt, out=R)
        T[:3, 3] = x[6:, 0] - R @ D.p_mean
    # the exactness check: pixels of T, then the residual over the observed coordinates
    h = T.reshape(16) @ D.G16  # [h_u, h_v] per camera, feature; then h_z twice
    q = len(tz)
    hz = h[q:]
    if not np.minimum.reduce(hz) > MIN_DEPTH:  # a feature at or behind a camera (also NaN)
        return T, sv, None
    r = (h[:q] / hz - tz)[ok]
    nf = 0.5 * len(r)
    cost = r @ r
    if nf < D.min_obs or not cost < tol_px ** 4 * nf or not cv2.determinant(R) > 0:
        return T, sv, None
    return T, sv, math.sqrt(cost / nf)


def dlt_start_ok(A: ModelArrays, T: np.ndarray, sv: np.ndarray, counts: list) -> bool:
    """Whether a ``pose_dlt`` fit may start Gauss-Newton: enough features (>= ``DLT.min_obs``) over two cameras
    or more that see two or more (``counts`` per camera), a fit near a rigid motion (singular values of the
    fitted rotation block in [0.25, 4]) and no reflection. T (4, 4), sv (3, 1)."""
    assert A.dlt is not None, "T, sv come from pose_dlt, which needs A.dlt"
    if sum(counts) < A.dlt.min_obs or sum(n >= 2 for n in counts) < 2:
        return False
    (s0,), _, (s2,) = sv.tolist()
    return s0 < 4.0 and s2 > 0.25 and cv2.determinant(T[:3, :3]) > 0


def pnp_in_camera(A: ModelArrays, uv: np.ndarray, obs: np.ndarray, i: int):
    """PnP from the features camera i sees in uv (c, m, 2) (obs (c, m) observed): OpenCV's IPPE when they are
    coplanar, SQPnP otherwise. A fixed camera uses the end-effector features (their pose in the camera is
    T_cam_ee: T_world_ee = T_world_cam T_cam_ee); a hand camera the world features (T_cam_world, then
    T_world_ee = inv(T_cam_world) T_cam_ee with the camera's hand-eye transform T_cam_ee). Returns T_world_ee
    (4, 4), or None with fewer than 4 such features or no solution."""
    hand = bool(hand_cameras(A.camera_mount, A.c)[i])
    moving = world_features(A.feature_mount, A.m) == hand  # the features whose pixel moves with the joints
    idx = np.flatnonzero(obs[i] & moving)
    if len(idx) < 4:
        return None
    P3, p2 = A.p_ee[idx], np.ascontiguousarray(uv[i, idx])
    ok = False
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):  # IPPE: coplanar features (one marker), 4x faster
        try:
            ok, rvec, tvec = cv2.solvePnP(P3, p2, A.K_mat[i], None, flags=flag)
        except cv2.error:
            ok = False
        if ok:
            break
    if not ok:
        return None
    T_cam_obj = np.eye(4)  # the features' frame in the camera: the end effector (fixed camera) or the world
    T_cam_obj[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_obj[:3, 3] = tvec.reshape(3)
    if hand:  # A.T_cam_world[i] holds T_cam_ee for a hand camera
        return np_inv(T_cam_obj) @ A.T_cam_world[i]
    return A.T_world_cam[i] @ T_cam_obj


def pose_gauss_newton(A: ModelArrays, target: np.ndarray, T0=None, max_iter: int = 20, tol_px: float = POSE_TOL_PX):
    """One pose solve, Gauss-Newton on the pixel residual with the least numpy work per step.

    target (c, m, 2) (NaN = don't care), T0 (4, 4) T_world_ee: the start; None: the closed-form pose
    (``pose_dlt``), returned at once when it explains the target to ``tol_px^2`` RMS (exact pixels), else
    the start when it is a usable one (``dlt_start_ok``), else PnP in the camera that sees the most
    (``pnp_in_camera``). (On noisy pixels a warm start one servo step away takes fewer steps than the
    closed-form start, so a given T0 is used as it is.) Each iteration is one (3c, 4) @ (4, 7m) product for
    the homogeneous pixels and their derivatives along the 6 body-twist generators (``ModelArrays.G_pose``),
    a 6 x 6 Cholesky solve (LAPACK dposv) and the retraction T exp([rho, phi]) (as ``refine_poses``). Stops
    when the residual is below ``tol_px^2`` RMS per feature (an exact fit: exact pixels), or when the last step
    moved the pixels by less than ``tol_px`` (the error left after it is then ~tol_px^2: quadratic
    convergence). Returns (T (4, 4), RMS px at T, to second order in the last step, iterations), or None
    whenever the plain iteration is not safe, so the caller can run the damped solver instead: no start, a
    feature at or behind a camera, a cost increase, a singular system, no convergence in ``max_iter``.
    """
    T = T0
    if T is None:  # the closed-form pose: on exact pixels the answer, checked by its pixel residual
        fit = pose_dlt(A, target.reshape(-1), tol_px)
        if fit is not None and fit[2] is not None:
            return fit[0], fit[2], 0
    c, m = A.c, A.m
    w = np.isfinite(target @ _ONES2)  # (c, m): both coordinates finite
    counts = [sum(row) for row in w.tolist()]  # features per camera (Python: cheaper than a reduction here)
    n_feat = sum(counts)  # the RMS is per observed feature (point distance), as ``rms_per_target``
    if n_feat < 3:
        return None
    tz = np.where(w[..., None], target, 0.0)  # (c, m, 2)
    if T is None:
        if fit is not None and dlt_start_ok(A, fit[0], fit[1], counts):
            T = fit[0]
        else:  # one camera sees (nearly) all: PnP there
            T = pnp_in_camera(A, target, w, max(range(c), key=counts.__getitem__))
        if T is None:
            return None
    t0 = tz.transpose(0, 2, 1)  # (c, 2, m)
    tol2 = tol_px * tol_px * n_feat
    fit2 = tol2 * tol_px * tol_px  # an exact fit: residual below tol_px^2 RMS, what a converged step leaves
    E = None
    cost_prev = np.inf
    for it in range(max_iter):
        HH = ((A.P_stacked @ T) @ A.G_pose).reshape(c, 3, m, 7)  # [h, dh/dxi_1..6] per camera row, feature
        Z = HH[:, 2, :, 0]
        if min(Z.ravel().tolist()) <= MIN_DEPTH and Z[w].min() <= MIN_DEPTH:
            return None
        HH *= (w / Z)[:, None, :, None]  # unobserved features: zero residual and Jacobian
        r = HH[:, :2, :, 0] - t0  # (c, 2, m)
        r1 = r.reshape(-1)
        cost = r1 @ r1
        if cost < fit2:  # an exact fit (the closed-form start on exact pixels): done before any step
            return T, math.sqrt(cost / n_feat), it
        if not cost <= cost_prev * (1.0 + 1e-9) + 1e-18:  # also NaN (an unobserved feature exactly at depth 0)
            return None
        # [r | J] per row: column 0 = uv - t0, columns 1..6 = d(uv)/d(xi) = (dh_uv - uv dh_z) / z; its Gram
        # matrix holds J^T r and J^T J at once
        RJ = HH[:, :2] - HH[:, :2, :, :1] * HH[:, 2:3]
        RJ[..., 0] = r
        RJ = RJ.reshape(-1, 7)
        G = RJ.T @ RJ
        g = G[1:, 0]
        _, dx, info = lapack.dposv(G[1:, 1:], g)
        if info != 0:
            return None
        if E is None:
            E = np.eye(4)
        E[:3, :3] = cv2.Rodrigues(-dx[3:])[0]
        E[:3, 3] = -dx[:3]
        T = T @ E
        dec = dx @ g  # |J dx|^2 (J^T J dx = g): how far the step moves the pixels, squared
        if dec < tol2:
            return T, math.sqrt(max(cost - dec, 0.0) / n_feat), it + 1
        cost_prev = cost
    return None


def pose_candidates(A: ModelArrays, uv: np.ndarray) -> list:
    """Starting poses for one target uv (c, m, 2): the closed-form multi-camera pose (when enough features are
    seen), PnP in each camera with >= 4 features, and the Kabsch fit of features triangulated from >= 2 cameras
    (when >= 3 are). Returns a list of T_world_ee (4, 4). Distorted cameras: these pinhole solvers see the
    target undistorted (``core.kernels.undistort_pixels``); the refinement fits the distorted model."""
    uv = undistort_pixels(A, uv)
    obs = np.isfinite(uv).all(-1)
    fit = pose_dlt(A, np.where(obs[..., None], uv, np.nan).reshape(-1))
    out = [fit[0]] if fit is not None and dlt_start_ok(A, fit[0], fit[1], obs.sum(1).tolist()) else []
    for i in range(A.c):
        T_ = pnp_in_camera(A, uv, obs, i)
        if T_ is not None:
            out.append(T_)
    # triangulation (linear, DLT) of flange features seen in >= 2 fixed cameras
    obs = obs & ~hand_cameras(A.camera_mount, A.c)[:, None] & ~world_features(A.feature_mount, A.m)[None, :]
    both = obs.sum(0) >= 2
    if both.sum() >= 3 and A.c >= 2:
        P = A.P  # K [R | t] per camera (c, 3, 4)
        pts = np.array([triangulate_dlt(P[obs[:, j]], uv[obs[:, j], j]) for j in np.flatnonzero(both)])
        good = np.isfinite(pts).all(-1)
        if good.sum() >= 3:
            out.append(kabsch(A.p_ee[np.nonzero(both)[0][good]], pts[good]))
    return out


def solve_poses(A: ModelArrays, tgt: np.ndarray, T0: np.ndarray | None = None, max_iter: int = 50):
    """The search behind ``infer_pose`` on checked inputs: tgt (T, c, m, 2) full targets (NaN = don't care),
    T0 (T, 4, 4) or None -> T_world_ee (T, 4, 4), RMS px (T,) (NaN: no usable features), iterations (T,)."""
    Tn = tgt.shape[0]
    if Tn == 1 and A.dist is None and not A.mounted:  # the control-loop query: closed form, plain Gauss-Newton
        fast = pose_gauss_newton(A, tgt[0], None if T0 is None else T0[0], max_iter)
        if fast is not None:
            return fast[0][None], np.array([fast[1]]), np.array([fast[2]])
    w = np.isfinite(tgt).all(-1).astype(float)
    if T0 is not None:
        Tb, res, it = refine_poses(A, tgt, w, T0.copy(), max_iter)
        return Tb, np.where(w.reshape(Tn, -1).sum(-1) > 0, res, np.nan), it
    starts: list[np.ndarray] = []
    owners: list[int] = []  # the target of each start
    for t in range(Tn):
        for T_ in pose_candidates(A, tgt[t]):
            starts.append(T_)
            owners.append(t)
    out = np.tile(np.eye(4), (Tn, 1, 1))
    res = np.full(Tn, np.nan)
    iters = np.zeros(Tn, dtype=np.int64)
    if starts:
        owner = np.array(owners)
        Tb, r, it = refine_poses(A, tgt[owner], w[owner], np.stack(starts), max_iter)
        for t in range(Tn):
            k = np.nonzero(owner == t)[0]
            if len(k):
                b = k[np.nanargmin(np.where(np.isfinite(r[k]), r[k], np.inf))]
                out[t], res[t], iters[t] = Tb[b], r[b], it[b]
    return out, res, iters


def infer_pose(model, uv, T0=None, *, cameras=None, features=None, max_iter: int = 50,
               tol_px: float | None = None) -> PoseResult:
    """End-effector poses whose predicted feature pixels match ``uv``: a multi-view PnP under the learned model.

    model: DVSModel or ``durablevs.core.kernels.prepare(model)``. uv (T, c, m, 2) target pixels, NaN = don't
    care (or a subset of ``cameras`` / ``features`` indices). T0 (T, 4, 4) (or (4, 4)) starting T_world_ee
    (warm start). Without T0, a target with enough features (>= 8 on a 3-D layout, >= 6 on a planar one, over
    two cameras or more) starts from the closed-form multi-camera pose (``pose_dlt``: exact on exact pixels,
    and for one target the fastest call); where that start fails or is not enough, each camera with >= 4
    features gives a PnP start (OpenCV IPPE or SQPnP) and features seen twice a triangulated start, and the best
    refined one is kept. tol_px: RMS pixel residual up to which a target counts as explained (default: 3 x the
    model's pixel-noise sigma, else 1 px; ``durablevs.inference.results.default_tolerance_px``).

    Returns a PoseResult: T_world_ee (T, 4, 4) (identity where nothing was found), rms_px (T,) (NaN where the
    target has no usable features), iterations (T,), explained (T,), reason.
    """
    A = ModelArrays.from_model(model)
    tgt = full_targets(A, uv, cameras, features)
    Tn = tgt.shape[0]
    if T0 is not None:
        T0 = np.asarray(T0, dtype=np.float64)
        if T0.ndim == 2:
            T0 = np.broadcast_to(T0, (Tn, 4, 4))
        if T0.shape != (Tn, 4, 4):
            raise DVSError(f"starting poses must have shape ({Tn}, 4, 4), found {T0.shape}")
    T, res, it = solve_poses(A, tgt, T0, max_iter)
    tol = default_tolerance_px(A, tol_px)
    ok, reason = explain(res, tol)
    return PoseResult(T, res, np.asarray(it), ok, tol, reason)
