"""Learning: the paper's three subroutines, each a least-squares problem that frees some parameters.

Index letters: T samples, n joints, m features, c cameras.

=====  ==============================================  ==============================================
stage  free                                            data
=====  ==============================================  ==============================================
a      cameras (K, T_cam_world), structure p_ee,       pixels
       per-sample poses T_world_ee (Schur blocks)
b      base pose, DH table, ee offset G                joints, stage-a poses (measured on the features)
c      DH table, p_ee, K, T_cam_world                  joints, pixels
=====  ==============================================  ==============================================

Methods: ``dvs`` (a, b, c), ``nofull`` (a, b), ``onlyfull`` (c from a default start: the triangulated
cameras and structure, and the paper code's all-zero DH table), ``lbfgs`` (a, b, c, each with the
paper's L-BFGS instead of Levenberg-Marquardt, from the same initialisations).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from durablevs.io.dataset import Dataset
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.learning.triangulation_start import initialise_by_triangulation
from durablevs.core.jacobians import full_model_jacobians, kinematics_points_jacobians, stage_a_jacobians
from durablevs.learning.poe import _points_residual, axes_to_dh, fit_poe
from durablevs.core.model import GAUGE, DVSModel, Params, cameras, fk, predict, structure
from durablevs.solvers import RobustKernel, Var, lbfgs_minimize, levenberg_marquardt

Tensor = torch.Tensor
METHODS = ("dvs", "nofull", "onlyfull", "lbfgs")
SCALE_WEIGHT = 1e4  # weight of the scale-gauge residual (pixels per model unit); it pins a null direction
# Weak prior on the DH link offsets d_2..d_{n-1}, per model unit of d, in each stage's residual units.
# Between (nearly) parallel axes the common normal may slide along the axes (d_i + s, d_{i+1} - s) at
# almost no cost; without a prior LM drifts along that valley for ever. The weights are tiny next to the
# data (a d of 0.1 unit costs 0.05 px in stage c), so they only choose a point in the valley.
D_PRIOR = {"b": 0.03, "c": 0.5}
# "analytic": hand-derived Jacobians for stages a and c (src/durablevs/jacobians.py, the fast path);
# "autodiff": torch.func.jacfwd of the same residuals (the reference; tests compare the two).
JACOBIANS = "analytic"


@dataclass
class LearnResult:
    """``joints``: the joints used for the training samples (inferred ones when learning from actions)."""

    model: DVSModel
    stages: list = field(default_factory=list)  # per stage: dict(name, cost, iterations, seconds)
    seconds: float = 0.0
    train_error: dict = field(default_factory=dict)
    joints: np.ndarray | None = None


SNAP_ALPHA = math.radians(5.0)  # a learned twist this close to a multiple of 90 deg is a structure candidate
SNAP_LENGTH = 0.02  # model units (|camera 0 centre| = 1, ~2-3 cm in a 1-1.5 m cell): a d or a this small, too
SNAP_LEVEL = 0.99  # the likelihood-ratio test that accepts the snapped structure


def dh_free_mask(n: int) -> Tensor:
    """(n, 4) bool: gauge-fixed entries are theta_1, d_1 and the whole last row."""
    free = torch.ones(n, 4, dtype=torch.bool)
    free[0, 0] = free[0, 1] = False
    free[n - 1] = False
    return free


def structure_candidates(dh: torch.Tensor, free: torch.Tensor, alpha_tol: float = SNAP_ALPHA,
                         length_tol: float = SNAP_LENGTH, lengths: bool = True):
    """The kinematic structure a learned DH table (n, 4) suggests: twists within ``alpha_tol`` of a multiple of
    90 deg and (``lengths``) link offsets / lengths d, a within ``length_tol`` (model units) of 0, among the
    ``free`` (n, 4) entries. Returns (dh (n, 4) with those entries set exactly, snapped (n, 4) bool)."""
    dh = dh.clone()
    snapped = torch.zeros_like(free)
    right = math.pi / 2
    alpha_near = torch.round(dh[:, 3] / right) * right
    snapped[:, 3] = free[:, 3] & ((dh[:, 3] - alpha_near).abs() < alpha_tol)
    if lengths:
        snapped[:, 1:3] = free[:, 1:3] & (dh[:, 1:3].abs() < length_tol)
    dh[:, 3] = torch.where(snapped[:, 3], alpha_near, dh[:, 3])
    dh[:, 1:3] = torch.where(snapped[:, 1:3], torch.zeros_like(dh[:, 1:3]), dh[:, 1:3])
    return dh, snapped


def snap_kinematic_structure(P: Params, cost: float, sigma: float, refit, stages: list, log):
    """Hold the kinematic structure a learned model suggests (:func:`structure_candidates`) at its exact
    values, re-solve, and keep the result if the cost rose by no more than the ``SNAP_LEVEL`` quantile of
    chi-square with one degree of freedom per held entry (a likelihood-ratio test, costs in units of
    sigma_pixel^2); if all candidates fail, the twists alone are tried.

    P: the learned parameters, ``cost`` their stage cost, sigma the pixel noise (px). ``refit(P_s, dh_free)``
    re-solves from P_s with only the ``dh_free`` (n, 4) DH entries free and returns (P, extra, cost), appending
    a stage record to ``stages`` (marked here with ``kept``). Returns (P, extra or None, report).
    """
    from scipy.stats import chi2

    n = P.dh.shape[0]
    free = dh_free_mask(n)
    tried = []
    for lengths in (True, False):
        dh, snapped = structure_candidates(P.dh, free, lengths=lengths)
        k = int(snapped.sum())
        if k == 0 or (tried and k == tried[-1]["held"]):
            continue
        P2, extra, cost2 = refit(Params(P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world), free & ~snapped)
        d_chi2 = (cost2 - cost) / sigma ** 2
        limit = float(chi2.ppf(SNAP_LEVEL, k))
        rep = {"held": k, "delta_chi2": float(d_chi2), "limit": limit,
               "twists": [int(i) for i in torch.nonzero(snapped[:, 3]).reshape(-1)],
               "zero_d": [int(i) for i in torch.nonzero(snapped[:, 1]).reshape(-1)],
               "zero_a": [int(i) for i in torch.nonzero(snapped[:, 2]).reshape(-1)]}
        tried.append(rep)
        ok = d_chi2 <= limit
        stages[-1]["kept"] = bool(ok)
        log(f"  kinematic structure: {k} DH entries held ({len(rep['twists'])} twists at multiples of 90 deg, "
            f"{len(rep['zero_d']) + len(rep['zero_a'])} lengths at 0): cost +{d_chi2:.1f} sigma^2 "
            f"(limit {limit:.1f}) -> {'kept' if ok else 'rejected'}")
        if ok:
            return P2, extra, {"snapped": True, **rep, "tried": len(tried)}
    return P, None, {"snapped": False, "tried": tried}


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


def _tensors(ds: Dataset):
    obs = torch.as_tensor(ds.observed.astype(np.float64))
    uv = torch.as_tensor(np.nan_to_num(ds.pixels))
    return uv, obs


def nominal_intrinsics(ds: Dataset) -> np.ndarray:
    """The dataset's nominal intrinsics; without them a guess from the image size (60 deg horizontal FOV)."""
    if ds.intrinsics is not None:
        return ds.intrinsics.copy()
    if ds.image_size is not None:
        W, H = ds.image_size[:, 0], ds.image_size[:, 1]
        f = W / (2 * np.tan(np.radians(30)))
        return np.stack([f, f, (W - 1) / 2, (H - 1) / 2], 1)
    raise DVSError("the dataset has neither 'intrinsics' (c, 4) nor 'image_size' (c, 2); one is needed to start learning")


# ---------------------------------------------------------------------------------------------------
# stages


def initialise_stage_a(pixels: np.ndarray, K0: np.ndarray, log):
    """Triangulation when two cameras overlap; otherwise incremental structure from motion (one camera)."""
    try:
        return initialise_by_triangulation(pixels, K0)
    except DVSError as e:
        try:
            from durablevs.learning.sfm import initialise_by_sfm
        except ModuleNotFoundError:
            raise e from None
        log(f"  init: {e}; using single-camera structure from motion")
        return initialise_by_sfm(pixels, K0)


def stage_a(ds: Dataset, solver, robust, log, max_iter=100, marker_prior: float | None = None):
    """Cameras + structure + per-sample poses from pixels only. World = reference camera, scale = baseline."""
    K0 = nominal_intrinsics(ds)
    init = initialise_stage_a(ds.pixels, K0, log)
    for line in init.log:
        log(f"  init: {line}")
    uv, obs = _tensors(ds)
    obs = obs * torch.as_tensor(init.sample_ok, dtype=torch.float64)[:, None, None]
    obs = obs * torch.as_tensor(init.camera_ok, dtype=torch.float64)[None, :, None]
    c = ds.c
    cam_free = torch.ones(c, 6, dtype=torch.bool)
    cam_free[init.ref_camera] = False
    cam_free[~torch.as_tensor(init.camera_ok)] = False
    K_free = torch.as_tensor(init.camera_ok)[:, None].expand(c, 4).clone()
    others = [k for k in np.flatnonzero(init.camera_ok) if k != init.ref_camera]
    # scale gauge of stage a: the baseline to a second camera, or (one camera) the size of the structure
    s_cam = others[0] if others else None
    fok = torch.as_tensor(init.feature_ok)

    def scale_of(v):
        if s_cam is not None:
            return v["T_cam_world"][s_cam, :3, 3].norm()
        P = v["p_ee"][fok]
        return ((P - P.mean(0)) ** 2).sum(-1).mean().sqrt()

    gl = {
        "K": Var(torch.as_tensor(init.K), free=K_free),
        "T_cam_world": Var(torch.as_tensor(init.T_cam_world), "se3_left", free=cam_free),
        "p_ee": Var(torch.as_tensor(init.p_ee)),
    }
    bl = {"T_world_ee": Var(torch.as_tensor(init.T_world_ee), "se3_right")}
    s0 = float(scale_of({k: v.value for k, v in gl.items()}))

    def prior(v):
        rg = (SCALE_WEIGHT * (scale_of(v) - s0)).reshape(1)
        if marker_prior:
            rg = torch.cat([rg, square_marker_residual(v["p_ee"], marker_prior)])
        return rg

    def res(v):
        uvp, front, depth = cameras(structure(v["T_world_ee"], v["p_ee"]), v["K"], v["T_cam_world"])
        return pixel_residual(uvp, front, depth, uv, obs, v["K"]), prior(v)

    def jac(v):
        return stage_a_jacobians(v["T_world_ee"], v["p_ee"], v["K"], v["T_cam_world"], obs)

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, bl, robust=robust, max_iter=max_iter, ftol=1e-9, **fast)
    return out, init, obs


def stage_b(q: np.ndarray, T_world_ee: np.ndarray, p_ee: np.ndarray, ok: np.ndarray, solver, log, max_iter=100):
    """Base + DH (+ constant ee offset G) from joints and stage-a poses, starting from the POE axis fit."""
    qn, Tn_ = q[ok], T_world_ee[ok]
    # measure pose error on the structure's extent (centred feature points)
    pts = p_ee - p_ee.mean(0)
    pts = np.concatenate([pts, p_ee.mean(0, keepdims=True)])
    w, p, M, q_ref, rms, inl = fit_poe(qn, Tn_, p_ee)
    log(f"  init: POE axis fit rms {rms:.3g} (model units), {int((~inl).sum())} of {len(inl)} stage-a poses "
        "rejected as inconsistent with any kinematic chain")
    qn, Tn_ = qn[inl], Tn_[inl]
    T_base, dh, T_world_n_ref = axes_to_dh(w, p, q_ref, M[:3, :3] @ p_ee.mean(0) + M[:3, 3])
    G = np_inv(T_world_n_ref) @ M  # ee frame of stage a, in DH frame n
    n = q.shape[1]
    gl = {
        "T_world_base": Var(torch.as_tensor(T_base), "se3_right"),
        "dh": Var(torch.as_tensor(dh), free=dh_free_mask(n)),
        "G": Var(torch.as_tensor(G), "se3_right"),
    }
    q_t = torch.as_tensor(qn)
    T_obs = torch.as_tensor(Tn_)
    pts_t = torch.as_tensor(p_ee)

    def prior(v):
        return D_PRIOR["b"] * v["dh"][1:-1, 1]

    def res(v):
        return _points_residual(fk(q_t, v["T_world_base"], v["dh"]) @ v["G"], T_obs, pts_t), prior(v)

    def jac(v):
        return kinematics_points_jacobians(q_t, v["T_world_base"], v["dh"], v["G"], pts_t), {}

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, None, group=3, max_iter=max_iter, ftol=1e-6, **fast)
    return out


def intrinsics_prior_weights(ds: Dataset, rel_focal: float, rel_centre: float):
    """Per-entry weights (c, 4) of the prior pulling K to the nominal values, in pixels per pixel:
    a focal length off by rel_focal * f (or a principal point off by rel_centre * image size) costs as
    much as one pixel of residual. None when the dataset has no nominal intrinsics."""
    if ds.intrinsics is None or rel_focal <= 0:
        return None
    K0 = ds.intrinsics
    size = ds.image_size if ds.image_size is not None else 2 * K0[:, 2:]
    return np.concatenate([1.0 / (rel_focal * K0[:, :2]), 1.0 / (rel_centre * size)], 1)


def stage_c(q: np.ndarray, ds: Dataset, P: Params, solver, robust, max_iter=100, free=None, k_prior=None,
            marker_prior: float | None = None, dh_free: Tensor | None = None):
    """Full model from joints to pixels. ``free``: which groups to free (default all but the base).

    k_prior: optional (c, 4) weights of a Gaussian prior of K around the dataset's nominal intrinsics.
    dh_free: (n, 4) bool, the DH entries to free (default ``dh_free_mask``: all but the gauge)."""
    uv, obs = _tensors(ds)
    q_t = torch.as_tensor(q)
    n = q.shape[1]
    free = free or {"dh", "p_ee", "K", "T_cam_world"}
    gl = {
        "T_world_base": Var(P.T_world_base.clone(), "se3_right", free=torch.zeros(6, dtype=torch.bool)),
        "dh": Var(P.dh.clone(), free=(dh_free_mask(n) if dh_free is None else dh_free) if "dh" in free
                  else torch.zeros(n, 4, dtype=torch.bool)),
        "p_ee": Var(P.p_ee.clone(), free=None if "p_ee" in free else torch.zeros_like(P.p_ee, dtype=torch.bool)),
        "K": Var(P.K.clone(), free=None if "K" in free else torch.zeros_like(P.K, dtype=torch.bool)),
        "T_cam_world": Var(P.T_cam_world.clone(), "se3_left",
                           free=None if "T_cam_world" in free else torch.zeros(P.K.shape[0], 6, dtype=torch.bool)),
    }
    gl = {k: v for k, v in gl.items() if v.free is None or bool(v.free.any())}
    fixed = {"T_world_base": P.T_world_base, "dh": P.dh, "p_ee": P.p_ee, "K": P.K, "T_cam_world": P.T_cam_world}
    scale_free = "T_cam_world" in free
    s0 = float(P.T_cam_world[0, :3, 3].norm())
    kp = None if k_prior is None else torch.as_tensor(k_prior)
    K_nom = None if k_prior is None else torch.as_tensor(ds.intrinsics)

    def res(v):
        a = {**fixed, **v}
        uvp, front, depth = predict(q_t, a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"])
        return pixel_residual(uvp, front, depth, uv, obs, a["K"]), prior(v)

    def jac(v):
        a = {**fixed, **v}
        J = full_model_jacobians(q_t, a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"], obs)
        return {k: J[k] for k in v}, {}

    def prior(v):
        a = {**fixed, **v}
        rg = D_PRIOR["c"] * a["dh"][1:-1, 1]
        if marker_prior and "p_ee" in v:
            rg = torch.cat([rg, square_marker_residual(a["p_ee"], marker_prior)])
        if kp is not None:
            rg = torch.cat([rg, ((a["K"] - K_nom) * kp).reshape(-1)])
        if scale_free:
            # scale gauge: camera 0's optical centre stays at distance s0 from the world origin
            rg = torch.cat([rg, (SCALE_WEIGHT * (a["T_cam_world"][0, :3, 3].norm() - s0)).reshape(1)])
        return rg

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, None, robust=robust, max_iter=max_iter, ftol=1e-9, **fast)
    vals = {**fixed, **out.values}
    return out, Params(vals["T_world_base"], vals["dh"], vals["p_ee"], vals["K"], vals["T_cam_world"])


def to_base_gauge(T_world_base: np.ndarray, dh: np.ndarray, p_ee: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray) -> Params:
    """Re-express a model so that world = base frame and |camera 0 centre| = 1 (the documented gauge)."""
    T_cam = np.einsum("cij,jk->cik", T_cam_world, T_world_base)
    s = 1.0 / max(np.linalg.norm(T_cam[0, :3, 3]), 1e-12)
    dh = dh.copy()
    dh[:, 1:3] *= s
    T_cam = T_cam.copy()
    T_cam[:, :3, 3] *= s
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    return Params(t(np.eye(4)), t(dh), t(p_ee * s), t(K), t(T_cam))


def default_params(n: int, ds: Dataset, init) -> Params:
    """The ``onlyfull`` start: triangulated cameras and structure, all-zero DH, base at the ee centroid."""
    T_world_base = np.eye(4)
    ok = init.sample_ok
    T_world_base[:3, 3] = init.T_world_ee[ok, :3, 3].mean(0)
    return to_base_gauge(T_world_base, np.zeros((n, 4)), init.p_ee, init.K, init.T_cam_world)


# ---------------------------------------------------------------------------------------------------


def pixel_sigma(model: DVSModel, q: np.ndarray, pixels: np.ndarray, extra_dof: int = 0) -> float:
    """Learned pixel noise: RMS per coordinate of the training residuals, with the model's degrees of freedom
    (all parameters but the 13 of the gauge) and ``extra_dof`` more removed (negative: parameters held)."""
    pred = model.predict_np(q)
    obs = np.isfinite(pixels).all(-1)
    r = (pred - pixels)[obs]
    dof = max(1, 2 * int(obs.sum()) - (model.num_parameters() - 13) - extra_dof)
    return float(np.sqrt(np.nansum(r ** 2) / dof))


def error_stats(pred: np.ndarray, pixels: np.ndarray) -> dict:
    """Pixel error over observed features: pred, pixels (T, c, m, 2). Predicted-behind counts as missing."""
    obs = np.isfinite(pixels).all(-1)
    e = np.linalg.norm(pred - pixels, axis=-1)[obs]
    behind = int((~np.isfinite(e)).sum())
    e = np.where(np.isfinite(e), e, np.nan)
    if e.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "count": 0, "behind_camera": 0}
    return {"mean": float(np.nanmean(e)), "median": float(np.nanmedian(e)), "p95": float(np.nanpercentile(e, 95)),
            "count": int(e.size), "behind_camera": behind}


def learn(ds: Dataset, method: str = "dvs", seed: int = 0, log: Callable[[str], None] | None = None,
          robust: str = "huber", robust_scale: float = 3.0, max_iter: int = 100,
          intrinsics_prior: tuple[float, float] = (0.03, 0.02), marker_prior: float | None = 400.0,
          lbfgs_max_iter: int = 5000, snap_structure: bool | None = None, **from_actions) -> LearnResult:
    """Learn a DVSModel from a dataset with ``joints`` (T, n) and ``pixels`` (T, c, m, 2).

    ``snap_structure``: after stage c, hold the DH twists at multiples of 90 deg and small link lengths at 0
    where a likelihood-ratio test accepts it (:func:`snap_kinematic_structure`; report in
    ``model.meta["kinematic_structure"]``). Default: off with joints, on when learning from actions.
    A dataset with ``actions`` (T-1, n) and no joints goes to ``learn_deltas.learn_from_actions``;
    ``from_actions`` are its own options (``action_noise``, ``pixel_noise``, ``prefix``).
    """
    if method not in METHODS:
        raise DVSError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if ds.joints is None:
        if ds.actions is None:
            raise DVSError("learning needs 'joints' (T, n) or 'actions' (T-1, n)")
        try:
            from durablevs.learning.deltas import learn_from_actions
        except ModuleNotFoundError:
            raise DVSError("learning from 'actions' alone (no 'joints') is not available in this build") from None
        if snap_structure is not None:
            from_actions["snap_structure"] = snap_structure
        return learn_from_actions(ds, method=method, seed=seed, log=log, robust=robust, robust_scale=robust_scale,
                                  **from_actions)
    if from_actions:
        raise DVSError(f"options {', '.join(sorted(from_actions))} apply only when learning from 'actions' "
                       "(the dataset has 'joints')")
    log = log or (lambda s: None)
    torch.manual_seed(seed)
    rk = RobustKernel(robust, robust_scale)
    solver = lbfgs_minimize if method == "lbfgs" else levenberg_marquardt
    it_a = it_c = max_iter if method != "lbfgs" else lbfgs_max_iter
    it_b = 40 if method != "lbfgs" else lbfgs_max_iter
    t0 = time.perf_counter()
    stages = []
    q = ds.joints

    def record(name, out, t):
        stages.append({"stage": name, "cost": out.cost, "initial_cost": out.initial_cost, "iterations": out.iterations,
                       "seconds": time.perf_counter() - t, "stop": out.reason})
        log(f"stage {name}: cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations "
            f"({time.perf_counter() - t:.2f} s, {out.reason})")

    if int(ds.observed.any(1).any(1).sum()) < 3:
        raise DVSError("fewer than 3 samples observe any feature; nothing to learn from")
    t = time.perf_counter()
    if marker_prior and ds.m % 4:
        log(f"  {ds.m} features are not groups of 4 marker corners: no square-marker prior")
        marker_prior = None
    out_a, init, _ = stage_a(ds, solver, rk, log, it_a, marker_prior=marker_prior)
    if method != "onlyfull":
        record("a (cameras + structure + poses)", out_a, t)
        va = out_a.values
        t = time.perf_counter()
        out_b = stage_b(q, va["T_world_ee"].numpy(), va["p_ee"].numpy(), init.sample_ok, solver, log, it_b)
        record("b (kinematics from poses)", out_b, t)
        vb = out_b.values
        G = vb["G"].numpy()
        p_ee_n = va["p_ee"].numpy() @ G[:3, :3].T + G[:3, 3]
        P = to_base_gauge(vb["T_world_base"].numpy(), vb["dh"].numpy(), p_ee_n, va["K"].numpy(), va["T_cam_world"].numpy())
    else:
        P = default_params(ds.n, ds, init)
    if method != "nofull":
        t = time.perf_counter()
        kp = intrinsics_prior_weights(ds, *intrinsics_prior) if intrinsics_prior else None
        out_c, P = stage_c(q, ds, P, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior)
        record("c (full model)", out_c, t)
    structure, held = None, 0
    if snap_structure and method != "nofull":
        def refit(P_s, dh_free):
            t = time.perf_counter()
            out, P2 = stage_c(q, ds, P_s, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior, dh_free=dh_free)
            record("c (snapped kinematic structure)", out, t)
            return P2, None, out.cost

        sig = pixel_sigma(DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size), q, ds.pixels)
        P, _, structure = snap_kinematic_structure(P, out_c.cost, sig, refit, stages, log)
        held = structure.get("held", 0)
    model = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
    err = error_stats(model.predict_np(q), ds.pixels)
    sigma = pixel_sigma(model, q, ds.pixels, extra_dof=-held)
    secs = time.perf_counter() - t0
    model.meta = {"method": method, "seed": seed, "train_samples": int(ds.T), "train_error": err,
                  "noise_sigma_px": sigma, "seconds": secs, "stages": stages}
    if structure is not None:
        model.meta["kinematic_structure"] = structure
    log(f"learned in {secs:.2f} s: train error mean {err['mean']:.3f} px, median {err['median']:.3f}, "
        f"p95 {err['p95']:.3f}; noise sigma {sigma:.3f} px")
    return LearnResult(model, stages, secs, err)
