"""The three stages of learning from joints, each a least-squares problem that frees some parameters.

Index letters: T samples, n joints, m features, c cameras.

=====  ==============================================  ==============================================
stage  free                                            data
=====  ==============================================  ==============================================
a      cameras (K, T_cam_world), structure p_ee,       pixels
       per-sample poses T_world_ee (Schur blocks)
b      base pose, DH table, ee offset G                joints, stage-a poses (measured on the features)
c      DH table, p_ee, K, T_cam_world                  joints, pixels
=====  ==============================================  ==============================================
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from durablevs.core.gauge import dh_free_mask, to_base_gauge
from durablevs.core.geometry import dist_mask, np_inv
from durablevs.core.jacobians import full_model_jacobians, kinematics_points_jacobians, stage_a_jacobians
from durablevs.core.model import Params, cameras, fk, predict, structure
from durablevs.core.residuals import observation_tensors, pixel_residual, points_residual, square_marker_residual
from durablevs.io.dataset import Dataset
from durablevs.learning.poe import axes_to_dh, fit_poe_typed
from durablevs.learning.starts import initialise_stage_a, starting_intrinsics
from durablevs.learning.triangulation_start import StageAInit
from durablevs.solvers import Var

log = logging.getLogger(__name__)
Tensor = torch.Tensor
SCALE_WEIGHT = 1e4  # weight of the scale-gauge residual (pixels per model unit); it pins a null direction
# Weak prior on the DH link offsets d_2..d_{n-1}, per model unit of d, in each stage's residual units.
# Between (nearly) parallel axes the common normal may slide along the axes (d_i + s, d_{i+1} - s) at
# almost no cost; without a prior LM drifts along that valley for ever. The weights are tiny next to the
# data (a d of 0.1 unit costs 0.05 px in stage c), so they only choose a point in the valley.
D_PRIOR = {"b": 0.03, "c": 0.5}
# Metric models (a prismatic joint): no scale gauge, and when every revolute axis after the slides is parallel
# (a SCARA; a gantry with one wrist axis) the world and the features may slide together along that axis at no
# cost. A weak pull of camera 0's optical centre towards its start (pixels per metre; the data constrain a
# camera's position by ~f / depth ~ 400 px per metre per observation) pins that valley and is negligible elsewhere.
CENTRE_PRIOR = 10.0
# "analytic": hand-derived Jacobians for stages a and c (core/jacobians.py, the fast path);
# "autodiff": torch.func.jacfwd of the same residuals (the reference; tests compare the two).
JACOBIANS = "analytic"
# Prior of the lens distortion coefficients around zero (or the dataset's nominal ones): pixels of residual per
# unit of coefficient. A k1 of 0.1 costs 0.2 px against thousands of pixel residuals: only the data move it,
# and it keeps the rational model's nearly degenerate k4..k6 from wandering.
DIST_PRIOR_WEIGHT = 2.0


def stage_a(ds: Dataset, solver, robust, max_iter=100, marker_prior: float | None = None,
            init: StageAInit | None = None, dist: DistSpec | None = None):
    """Cameras + structure + per-sample poses from pixels only. World = reference camera, scale = baseline.

    ``init``: the start (default ``initialise_stage_a``; alternatives: ``starts.stage_a_candidates``).
    ``dist``: the cameras' lens distortion (start, free mask, prior); None: pinholes. Its result is in
    ``out.values["dist"]`` when free."""
    if init is None:
        init = initialise_stage_a(ds.pixels, starting_intrinsics(ds))
    for line in init.log:
        log.info(f"  init: {line}")
    uv, obs = observation_tensors(ds.pixels)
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
    dist_fixed = None
    if dist is not None and dist.any_free:
        gl["dist"] = Var(dist.value.clone(), free=dist.free & torch.as_tensor(init.camera_ok)[:, None])
    elif dist is not None:
        dist_fixed = dist.fixed_value()
    bl = {"T_world_ee": Var(torch.as_tensor(init.T_world_ee), "se3_right")}
    s0 = float(scale_of({k: v.value for k, v in gl.items()}))

    def prior(v):
        rg = (SCALE_WEIGHT * (scale_of(v) - s0)).reshape(1)
        if marker_prior:
            rg = torch.cat([rg, square_marker_residual(v["p_ee"], marker_prior)])
        if "dist" in v:
            rg = torch.cat([rg, dist.prior(v["dist"])])  # type: ignore[union-attr]  # set with "dist"
        return rg

    def res(v):
        d = v.get("dist", dist_fixed)
        uvp, front, depth = cameras(structure(v["T_world_ee"], v["p_ee"]), v["K"], v["T_cam_world"], d)
        return pixel_residual(uvp, front, depth, uv, obs, v["K"]), prior(v)

    def jac(v, rows=slice(None)):  # rows: the samples of v's blocks (the solver's chunk)
        return stage_a_jacobians(v["T_world_ee"], v["p_ee"], v["K"], v["T_cam_world"], obs[rows],
                                 v.get("dist", dist_fixed))

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, bl, robust=robust, max_iter=max_iter, ftol=1e-9, **fast)
    return out, init, obs


def stage_b(q: np.ndarray, T_world_ee: np.ndarray, p_ee: np.ndarray, ok: np.ndarray, solver, max_iter=100,
            joint_types: str | None = "", info: dict | None = None):
    """Base + DH (+ constant ee offset G) from joints and stage-a poses, starting from the POE axis fit.

    joint_types: n letters R/P; None: detect them (``learning.poe.fit_poe_typed``); "" (default): all revolute.
    With a slide the stage-a world is rescaled to metres first: T_world_ee and p_ee are taken in stage-a units
    and ``info`` (a dict, filled when given) gets "joint_types" (n letters), "scale" (stage-a units per metre:
    divide stage a's translations by it), "poe_rms" and "poe_rms_by_types". The returned solution is in the
    rescaled (metric) world."""
    n = q.shape[1]
    qn, Tn_ = q[ok], T_world_ee[ok]
    fit = fit_poe_typed(qn, Tn_, p_ee, "R" * n if joint_types == "" else joint_types)
    types = fit.joint_types
    log.info(f"  init: POE axis fit rms {fit.rms:.3g} (model units), joint types {types}"
             f"{' (detected)' if joint_types is None else ''}, {int((~fit.inliers).sum())} of {len(fit.inliers)} "
             "stage-a poses rejected as inconsistent with any kinematic chain")
    s = fit.scale if "P" in types else 1.0
    if info is not None:
        info.update(joint_types=types, scale=s, poe_rms=fit.rms,
                    poe_rms_by_types={k: float(v) for k, v in fit.rms_by_types.items()})
    qn, Tn_ = qn[fit.inliers], Tn_[fit.inliers].copy()
    Tn_[:, :3, 3] /= s
    p_ee = p_ee / s
    M = fit.M.copy()
    M[:3, 3] /= s
    T_base, dh, T_world_n_ref = axes_to_dh(fit.w, fit.p / s, fit.q_ref, M[:3, :3] @ p_ee.mean(0) + M[:3, 3],
                                           types)
    G = np_inv(T_world_n_ref) @ M  # ee frame of stage a, in DH frame n
    jt = types if "P" in types else None
    gl = {
        "T_world_base": Var(torch.as_tensor(T_base), "se3_right"),
        "dh": Var(torch.as_tensor(dh), free=dh_free_mask(n, jt, dh)),
        "G": Var(torch.as_tensor(G), "se3_right"),
    }
    q_t = torch.as_tensor(qn)
    T_obs = torch.as_tensor(Tn_)
    pts_t = torch.as_tensor(p_ee)

    def prior(v):
        return D_PRIOR["b"] * v["dh"][1:-1, 1]

    def res(v):
        return points_residual(fk(q_t, v["T_world_base"], v["dh"], jt) @ v["G"], T_obs, pts_t), prior(v)

    def jac(v, rows=slice(None)):
        return kinematics_points_jacobians(q_t[rows], v["T_world_base"], v["dh"], v["G"], pts_t, jt), {}

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, None, group=3, max_iter=max_iter, ftol=1e-6, **fast)
    return out


def stage_c(q: np.ndarray, ds: Dataset, P: Params, solver, robust, max_iter=100, free=None, k_prior=None,
            marker_prior: float | None = None, dh_free: Tensor | None = None, dist: DistSpec | None = None):
    """Full model from joints to pixels. ``free``: which groups to free (default all but the base).

    k_prior: optional (c, 4) weights of a Gaussian prior of K around the dataset's nominal intrinsics.
    dh_free: (n, 4) bool, the DH entries to free (default ``dh_free_mask``: all but the gauge).
    dist: the lens distortion to fit (start, free mask, prior; ``DistSpec``); None: ``P.dist`` held (None:
    pinholes). The joint types are ``P.joint_types``; with a slide the model is metric and the scale is not
    held."""
    uv, obs = observation_tensors(ds.pixels)
    q_t = torch.as_tensor(q)
    n = q.shape[1]
    jt = P.joint_types
    free = free or {"dh", "p_ee", "K", "T_cam_world"}
    gl = {
        "T_world_base": Var(P.T_world_base.clone(), "se3_right", free=torch.zeros(6, dtype=torch.bool)),
        "dh": Var(P.dh.clone(), free=(dh_free_mask(n, jt, P.dh) if dh_free is None else dh_free) if "dh" in free
                  else torch.zeros(n, 4, dtype=torch.bool)),
        "p_ee": Var(P.p_ee.clone(), free=None if "p_ee" in free else torch.zeros_like(P.p_ee, dtype=torch.bool)),
        "K": Var(P.K.clone(), free=None if "K" in free else torch.zeros_like(P.K, dtype=torch.bool)),
        "T_cam_world": Var(P.T_cam_world.clone(), "se3_left",
                           free=None if "T_cam_world" in free else torch.zeros(P.K.shape[0], 6, dtype=torch.bool)),
    }
    if dist is not None and dist.any_free:
        gl["dist"] = Var(dist.value.clone(), free=dist.free)
    gl = {k: v for k, v in gl.items() if v.free is None or bool(v.free.any())}
    fixed = {"T_world_base": P.T_world_base, "dh": P.dh, "p_ee": P.p_ee, "K": P.K, "T_cam_world": P.T_cam_world,
             "dist": dist.fixed_value() if dist is not None else P.dist}
    scale_free = "T_cam_world" in free and not jt  # a slide's metres fix the scale
    s0 = float(P.T_cam_world[0, :3, 3].norm())
    centre0 = -P.T_cam_world[0, :3, :3].T @ P.T_cam_world[0, :3, 3]
    kp = None if k_prior is None else torch.as_tensor(k_prior)
    K_nom = None if k_prior is None else torch.as_tensor(ds.intrinsics)

    def res(v):
        a = {**fixed, **v}
        uvp, front, depth = predict(q_t, a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"], jt,
                                    a["dist"])
        return pixel_residual(uvp, front, depth, uv, obs, a["K"]), prior(v)

    def jac(v, rows=slice(None)):
        a = {**fixed, **v}
        J = full_model_jacobians(q_t[rows], a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"],
                                 obs[rows], jt, a["dist"])
        return {k: J[k] for k in v}, {}

    def prior(v):
        a = {**fixed, **v}
        rg = D_PRIOR["c"] * a["dh"][1:-1, 1]
        if marker_prior and "p_ee" in v:
            rg = torch.cat([rg, square_marker_residual(a["p_ee"], marker_prior)])
        if kp is not None:
            rg = torch.cat([rg, ((a["K"] - K_nom) * kp).reshape(-1)])
        if "dist" in v:
            rg = torch.cat([rg, dist.prior(v["dist"])])  # type: ignore[union-attr]  # set with "dist"
        if scale_free:
            # scale gauge: camera 0's optical centre stays at distance s0 from the world origin
            rg = torch.cat([rg, (SCALE_WEIGHT * (a["T_cam_world"][0, :3, 3].norm() - s0)).reshape(1)])
        elif jt and "T_cam_world" in free:
            T0 = a["T_cam_world"][0]
            rg = torch.cat([rg, CENTRE_PRIOR * (-T0[:3, :3].T @ T0[:3, 3] - centre0)])
        return rg

    fast = {"jac_fn": jac, "prior_fn": prior} if JACOBIANS == "analytic" else {}
    out = solver(res, gl, None, robust=robust, max_iter=max_iter, ftol=1e-9, **fast)
    vals = {**fixed, **out.values}
    models = dist.models if dist is not None else P.dist_models
    return out, Params(vals["T_world_base"], vals["dh"], vals["p_ee"], vals["K"], vals["T_cam_world"], jt,
                       vals["dist"], models)


class DistSpec:
    """Lens distortion in a stage: ``value`` (c, 8) the start, ``models`` c names (``core.geometry.DIST_MODELS``;
    their masks are what is free), ``centre`` (c, 8) the prior's centre (zeros, or the dataset's nominal) and
    ``weight`` the prior's weight (pixels of residual per unit of coefficient; weak: the data decide)."""

    def __init__(self, value, models: list[str], centre=None, weight: float = DIST_PRIOR_WEIGHT):
        self.value = torch.as_tensor(np.asarray(value, dtype=np.float64)).clone()
        self.models = list(models)
        self.free = torch.as_tensor(np.stack([dist_mask(mo) for mo in self.models]))
        self.value = torch.where(self.free | (self.value != 0), self.value, torch.zeros_like(self.value))
        self.centre = torch.zeros_like(self.value) if centre is None else torch.as_tensor(np.asarray(centre, float))
        self.weight = weight
        self.any_free = bool(self.free.any())

    def fixed_value(self) -> Tensor | None:
        """The value the stage uses when nothing is free: None (the pinhole path) when it is all zero."""
        return self.value if bool(self.value.any()) else None

    def prior(self, d: Tensor) -> Tensor:
        """Residuals (c 8,) pulling the free coefficients to the centre."""
        return (self.weight * (d - self.centre) * self.free).reshape(-1)


def default_params(n: int, ds: Dataset, init) -> Params:
    """The ``onlyfull`` start: triangulated cameras and structure, all-zero DH, base at the ee centroid."""
    T_world_base = np.eye(4)
    ok = init.sample_ok
    T_world_base[:3, 3] = init.T_world_ee[ok, :3, 3].mean(0)
    return to_base_gauge(T_world_base, np.zeros((n, 4)), init.p_ee, init.K, init.T_cam_world)


def robust_pixel_cost(pred: np.ndarray, pixels: np.ndarray, robust) -> float:
    """Robust cost (sum of ``robust.rho`` of the 2-D errors) of predicted pixels ``pred`` against ``pixels``,
    both (T, c, m, 2) with NaN: observed and predicted behind a camera costs as a 100-pixel error. It ranks
    the fits of different starts on the same data (the stage costs carry priors and masks of their own)."""
    obs = np.isfinite(pixels).all(-1)
    e = np.linalg.norm(pred - pixels, axis=-1)[obs]
    e = np.where(np.isfinite(e), e, 100.0)
    return float(robust.rho(torch.as_tensor(e)).sum())
