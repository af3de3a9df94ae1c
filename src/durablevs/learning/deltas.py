"""Learning when the joints are not observed: only the commanded joint deltas (actions) and the pixels.

Index letters: T samples, n joints, m features, c cameras.

Problem (the paper's appendix "Learning from Joint Deltas"): the joints ``j(t)`` become free variables,
tied to the actions ``a(t)`` (commanded ``j(t+1) - j(t)``) by a penalty,

    min_{j, R, F, V}  sum_t sum_i D_pixel(C_Vi(S_F(K_R(j(t)))), I_t^i)  +  lambda sum_t |j(t+1) - j(t) - a(t)|^2 .

``lambda`` is the ratio of the two noise variances, ``lambda = (sigma_pixel / sigma_action)^2`` (pixels^2 per
rad^2): the maximum-likelihood weight when the controller executes each action with a N(0, sigma_action^2)
error per joint and the detector has N(0, sigma_pixel^2) pixel noise. ``sigma_action`` is the expected
controller noise (``action_noise``, default 0.002 rad); ``sigma_pixel`` is measured from the residuals of the
learned model unless given. lambda -> infinity recovers end-to-end learning with integrated actions.

**Joint convention: j(0) = 0.** The first configuration is unknown, and any constant offset c of all the
joints is explained equally well by the model (``fk(j + c)`` with DH offsets ``theta_i - c_i``; for joints 1
and n the offset is absorbed by the base / the feature structure, as in the model's gauge). We fix that
gauge by holding ``j(0) = 0``: the inferred joints are ``j(t) = q(t) - q(0)`` (q the robot's real joints), and
the learned model expects joints in the same convention; to use it with encoder readings q, pass
``q - q(0)``. Nothing else about the model's gauge changes (``model.GAUGE``); the model's ``meta`` records the
convention under ``"joint_convention"``.

Procedure:

1. integrate the actions (``j(0) = 0``, a perfect controller); the integration error is a random walk with
   standard deviation ``sigma_action sqrt(t)``;
2. learn the model (stages a, b, c of ``learning.stages``; one camera goes through structure from motion) on the
   *prefix* of samples over which that drift stays below ``DRIFT_TOL`` (at least ``MIN_PREFIX`` samples);
3. refine joints and model jointly on the prefix (stage d, below);
4. while samples remain: integrate the actions from the last refined joints over the next chunk (of the
   prefix's length, so the drift is again bounded), and refine everything so far jointly;
5. re-estimate ``sigma_pixel`` from the residuals (:func:`chain_pixel_sigma`) and refine again with the new
   lambda, until lambda settles (``sqrt(lambda)`` within ``REWEIGHT_TOL``, at most ``MAX_REWEIGHTS`` rounds).
   The first estimate comes from the prefix fit on *integrated* joints, whose drift inflates it (several px
   for 0.4 px of noise), so one round is not enough: on 100-sample iiwa7 walks a single round left
   ``sqrt(lambda)`` up to 1.5x too large;
6. **kinematic structure** (``snap_structure``): industrial arms are built with consecutive joint axes
   parallel or perpendicular and many link offsets / lengths zero. Twists within ``learning.structure.SNAP_ALPHA`` of a
   multiple of 90 deg and d, a within ``learning.structure.SNAP_LENGTH`` of 0 are held there and everything is
   re-solved;
   the result is kept if the cost rose by no more than a chi-square test allows
   (:func:`learning.structure.snap_kinematic_structure`), else the twists alone are tried, else nothing is held
   (``model.meta["kinematic_structure"]``). With the
   joints unknown the model otherwise spends its freedom on the action noise: on the iiwa7 (15 entries held)
   the test error drops from 1.11x to 1.07x the floor (median, 0.4 px) and from 1.20x to 1.12x (0.26 px).

Stage d is a Levenberg-Marquardt problem (:func:`chain_lm`) whose free variables are the model's (as in
stage c: DH table, features, intrinsics, camera poses; same gauge terms and priors) and the joints
``j(1..T-1)``. The penalty couples consecutive samples, so the joints are not independent Schur blocks as
``solvers.levenberg_marquardt`` needs (each residual row depending on one sample's block); but each *pixel*
row still depends on one sample's joints, so the Jacobian is obtained in one forward-mode pass of P + n
directions (the compressed-Jacobian trick of ``solvers.lm``), and the normal equations are the pixel blocks
(block-diagonal in the joints, dense in the model) plus the penalty, ``lambda (D^T D) (x) I_n`` with D the
(T-1, T) difference matrix (block-tridiagonal). They are assembled densely, P + (T-1) n unknowns (~ 400 for
T = 50, n = 6; a banded Cholesky would make it linear in T, not needed below T of several hundred).

The ``method`` argument chooses how the prefix model is learned (``learning.from_joints.METHODS``); stage d is
always LM.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch.func import jacfwd

from durablevs.core.errors import DVSError
from durablevs.core.gauge import dh_free_mask
from durablevs.core.metrics import error_stats, pixel_sigma
from durablevs.core.model import GAUGE, DVSModel, Params, predict
from durablevs.core.residuals import (
    DEFAULT_ACTION_NOISE,
    intrinsics_prior_weights,
    observation_tensors,
    pixel_residual,
    square_marker_residual,
)
from durablevs.io.dataset import Dataset
from durablevs.learning.from_joints import LearnResult, learn_from_joints
from durablevs.learning.stages import D_PRIOR, SCALE_WEIGHT
from durablevs.learning.structure import snap_kinematic_structure
from durablevs.solvers import RobustKernel, Var

log = logging.getLogger(__name__)

REWEIGHT_TOL = 0.05  # relative change of sqrt(lambda) at which the re-weighting stops
MAX_REWEIGHTS = 4
DRIFT_TOL = 0.02  # rad: integration drift (one sigma) accepted at the end of the prefix / of each chunk
MIN_PREFIX = 20
JOINT_CONVENTION = "j(0) = 0: joints are relative to the first training sample's configuration"


def integrate_actions(actions: np.ndarray, j0: np.ndarray | None = None) -> np.ndarray:
    """actions (T-1, n) -> joints (T, n), j(0) = j0 (default 0), j(t+1) = j(t) + a(t)."""
    actions = np.asarray(actions, dtype=np.float64)
    n = actions.shape[1]
    j0 = np.zeros(n) if j0 is None else np.asarray(j0, dtype=np.float64)
    return np.concatenate([j0[None], j0[None] + np.cumsum(actions, 0)])


def prefix_length(T: int, n: int, action_noise: float, drift_tol: float = DRIFT_TOL,
                  min_prefix: int = MIN_PREFIX) -> int:
    """Samples over which integrated actions drift by less than drift_tol (one sigma): (drift_tol / sigma)^2,
    at least ``max(min_prefix, 3 n)`` (enough for the kinematic fit), at most T."""
    k = int((drift_tol / max(action_noise, 1e-12)) ** 2)
    return int(min(T, max(k, min_prefix, 3 * n)))


def action_weight(pixel_noise: float, action_noise: float) -> float:
    """sqrt(lambda), pixels per radian: the penalty residual is ``action_weight * (j(t+1) - j(t) - a(t))``."""
    return float(pixel_noise / max(action_noise, 1e-12))


def chain_pixel_sigma(model: DVSModel, q: np.ndarray, pixels: np.ndarray, actions: np.ndarray,
                      action_noise: float, held: int = 0) -> float:
    """sigma_pixel of a stage-d solution: q (T, n) the solved joints, actions (T-1, n).

    With lambda = (sigma_pixel / sigma_action)^2 the whole stage-d cost divided by sigma_pixel^2 is a chi-square
    with (pixel rows + penalty rows - unknowns) degrees of freedom. The (T-1) n free joints and the (T-1) n
    penalty rows cancel, so ``sum r_pixel^2 / sigma^2 + sum r_action^2 / sigma_action^2 = 2 n_obs - p_model``,
    i.e. the pixel residuals carry ``2 n_obs - p_model - sum r_action^2 / sigma_action^2`` of them. Counting
    only the model's parameters (``pixel_sigma`` alone) under-estimates sigma_pixel by ~5 % at T = 100.
    ``held``: model parameters held fixed beyond the gauge (a snapped kinematic structure).
    """
    r_a = np.diff(q, axis=0) - actions[: q.shape[0] - 1]
    return pixel_sigma(model, q, pixels, extra_dof=int(round(float((r_a ** 2).sum()) / action_noise ** 2)) - held)


@dataclass
class ChainResult:
    values: dict  # the globals' optimised values
    q: torch.Tensor  # (T, n) optimised joints
    cost: float
    initial_cost: float
    iterations: int
    reason: str


def chain_lm(residual_fn, globals_: dict[str, Var], q: torch.Tensor, actions: torch.Tensor, weight: float,
             q_free: torch.Tensor | None = None, *, robust: RobustKernel | None = None, group: int = 2,
             max_iter: int = 100, ftol: float = 1e-9, lam0: float = 1e-3, min_diag: float = 1e-9) -> ChainResult:
    """Minimise sum_t rho(|r_t|) + |r_g|^2 + weight^2 sum_t |q(t+1) - q(t) - a(t)|^2 over globals and joints.

    residual_fn(values: dict, q (T, n)) -> (r (T, R), r_g (G,) or None): row t of r may depend on the globals
    and on q[t] only; r_g on the globals only. q (T, n) start, actions (T-1, n), q_free (T,) bool rows of q
    that are free (default: all but row 0). Robust kernel on each ``group`` of r (one image point), IRLS;
    damping and its update as in ``solvers.levenberg_marquardt`` (Marquardt diagonal, Nielsen's rule).
    """
    robust = robust or RobustKernel("l2")
    Tn, n = q.shape
    dtype = q.dtype
    if q_free is None:
        q_free = torch.ones(Tn, dtype=torch.bool)
        q_free[0] = False
    fr = torch.nonzero(q_free).reshape(-1)
    nf = fr.numel()
    gsel = {k: v.selector(False) for k, v in globals_.items()}
    P = sum(S.shape[1] for S in gsel.values())
    N = P + nf * n
    # penalty: p = weight * (D q - a), D (T-1, T); only the free columns of D act on the unknowns
    D = torch.zeros(Tn - 1, Tn, dtype=dtype)
    idx = torch.arange(Tn - 1)
    D[idx, idx], D[idx, idx + 1] = -1.0, 1.0
    Df = D[:, fr]
    L = weight ** 2 * (Df.T @ Df)  # (nf, nf)
    H_pen = torch.kron(L, torch.eye(n, dtype=dtype))

    def values_at(dg):
        vals, off = {}, 0
        for k, var in globals_.items():
            S = gsel[k]
            vals[k] = var.retract((S @ dg[off: off + S.shape[1]]).reshape(var.tangent_shape()))
            off += S.shape[1]
        return vals

    def evaluate(vals, qq):
        r, rg = residual_fn(vals, qq)
        return r, (torch.zeros(0, dtype=dtype) if rg is None else rg), weight * (qq[1:] - qq[:-1] - actions)

    def cost_of(r, rg, p):
        e = r.reshape(r.shape[0], -1, group).norm(dim=-1)
        return float(robust.rho(e).sum() + (rg * rg).sum() + (p * p).sum()), e

    zg = torch.zeros(P, dtype=dtype)
    zq = torch.zeros(n, dtype=dtype)
    cur = {k: v.value for k, v in globals_.items()}
    r, rg, p = evaluate(cur, q)
    cost, e = cost_of(r, rg, p)
    initial_cost, lam, nu = cost, lam0, 2.0
    reason, it = "max_iter", 0

    def fun(dg, dq):  # one joint direction shared by every sample: row t only sees q[t]
        r_, rg_ = residual_fn(values_at(dg), q + dq[None])
        return r_, (torch.zeros(0, dtype=dtype) if rg_ is None else rg_)

    for it in range(1, max_iter + 1):  # noqa: B007 (it: the iterations done, reported after the loop)
        (Jr_g, Jr_q), (Jg_g, _) = jacfwd(fun, argnums=(0, 1))(zg, zq)
        w = robust.weight(e).repeat_interleave(group, dim=1).sqrt()
        rw = r * w
        Jg = Jr_g * w[..., None]  # (T, R, P)
        Jq = (Jr_q * w[..., None])[fr]  # (nf, R, n)
        H = torch.zeros(N, N, dtype=dtype)
        H[:P, :P] = torch.einsum("tri,trj->ij", Jg, Jg) + Jg_g.T @ Jg_g
        W = torch.einsum("tri,trj->tij", Jq, Jg[fr]).reshape(nf * n, P)
        H[P:, :P] = W
        H[:P, P:] = W.T
        H[P:, P:] = torch.block_diag(*torch.einsum("tri,trj->tij", Jq, Jq)) + H_pen
        b = torch.cat([torch.einsum("tri,tr->i", Jg, rw) + Jg_g.T @ rg,
                       (torch.einsum("tri,tr->ti", Jq, rw[fr]) + weight * (Df.T @ p)).reshape(-1)])
        if float(b.abs().max()) < 1e-12:
            reason = "gradient"
            break
        dH = torch.diagonal(H).clamp_min(min_diag * float(torch.diagonal(H).max()) + 1e-30)
        accepted = False
        for _ in range(30):
            try:
                Lc = torch.linalg.cholesky(H + torch.diag(lam * dH))
                d = -torch.cholesky_solve(b[:, None], Lc)[:, 0]
            except RuntimeError:
                lam *= nu
                nu *= 2.0
                continue
            pred = -float(2 * (b * d).sum() + d @ (H @ d))
            dq = torch.zeros_like(q)
            dq[fr] = d[P:].reshape(nf, n)
            new_vals = values_at(d[:P])
            q_new = q + dq
            r_n, rg_n, p_n = evaluate(new_vals, q_new)
            c_n, e_n = cost_of(r_n, rg_n, p_n)
            rho = (cost - c_n) / pred if pred > 0 else -1.0
            if math.isfinite(c_n) and c_n < cost and rho > 0:
                for k, v in new_vals.items():
                    globals_[k].value = v.detach()
                q = q_new.detach()
                rel = (cost - c_n) / max(cost, 1e-300)
                r, rg, p, cost, e = r_n, rg_n, p_n, c_n, e_n
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                accepted = True
                break
            lam *= nu
            nu *= 2.0
        if not accepted:
            reason = "no_decrease"
            break
        if rel < ftol:
            reason = "ftol"
            break
    return ChainResult({k: v.value for k, v in globals_.items()}, q, cost, initial_cost, it, reason)


def stage_d(q: np.ndarray, actions: np.ndarray, ds: Dataset, P: Params, weight: float, robust: RobustKernel,
            max_iter: int = 100, k_prior=None, free_model: bool = True, marker_prior: float | None = None,
            dh_free: torch.Tensor | None = None):
    """Joints j(1..T-1) and (if free_model) the model jointly; j(0) is held (the offset gauge).

    q (T, n) starting joints, actions (T-1, n), weight = sqrt(lambda) (px / rad); k_prior, marker_prior as in
    ``learning.stages.stage_c``; dh_free (n, 4) bool: the DH entries to free (default
    ``core.gauge.dh_free_mask``: all but the
    gauge). Returns (ChainResult, Params, q (T, n)).
    """
    uv, obs = observation_tensors(ds.pixels)
    Tn, n = q.shape
    a_t = torch.as_tensor(actions[: Tn - 1])
    gl = {}
    if free_model:
        gl = {
            "dh": Var(P.dh.clone(), free=dh_free_mask(n, P.joint_types, P.dh) if dh_free is None else dh_free),
            "p_ee": Var(P.p_ee.clone()),
            "K": Var(P.K.clone()),
            "T_cam_world": Var(P.T_cam_world.clone(), "se3_left"),
        }
    fixed = {"T_world_base": P.T_world_base, "dh": P.dh, "p_ee": P.p_ee, "K": P.K, "T_cam_world": P.T_cam_world}
    s0 = float(P.T_cam_world[0, :3, 3].norm())
    kp = None if k_prior is None else torch.as_tensor(k_prior)
    K_nom = None if k_prior is None else torch.as_tensor(ds.intrinsics)

    def res(v, qq):
        a = {**fixed, **v}
        uvp, front, depth = predict(qq, a["T_world_base"], a["dh"], a["p_ee"], a["K"], a["T_cam_world"], P.joint_types)
        r = pixel_residual(uvp, front, depth, uv, obs, a["K"])
        if not free_model:
            return r, None
        rg = torch.cat([D_PRIOR["c"] * a["dh"][1:-1, 1],
                        (SCALE_WEIGHT * (a["T_cam_world"][0, :3, 3].norm() - s0)).reshape(1)])
        if kp is not None:
            rg = torch.cat([rg, ((a["K"] - K_nom) * kp).reshape(-1)])
        if marker_prior:
            rg = torch.cat([rg, square_marker_residual(a["p_ee"], marker_prior)])
        return r, rg

    q_free = torch.ones(Tn, dtype=torch.bool)
    q_free[0] = False
    out = chain_lm(res, gl, torch.as_tensor(q).clone(), a_t, weight, q_free, robust=robust, max_iter=max_iter)
    vals = {**fixed, **out.values}
    P2 = Params(vals["T_world_base"], vals["dh"], vals["p_ee"], vals["K"], vals["T_cam_world"], P.joint_types)
    return out, P2, out.q.numpy().copy()


def learn_from_actions(ds: Dataset, method: str = "dvs", seed: int = 0, robust: str = "huber",
                       robust_scale: float = 3.0, action_noise: float = DEFAULT_ACTION_NOISE,
                       pixel_noise: float | None = None, prefix: int | None = None, max_iter: int = 100,
                       intrinsics_prior: tuple[float, float] | None = (0.03, 0.02),
                       marker_prior: float | None = 400.0, snap_structure: bool = True) -> LearnResult:
    """Learn a DVSModel and the joints from ``actions`` (T-1, n) and ``pixels`` (T, c, m, 2).

    Returns a LearnResult whose ``joints`` (T, n) are the inferred joints in the j(0) = 0 convention (see
    the module docstring); the model expects joints in that convention. ``snap_structure``: step 6 of the
    procedure (twists of 0 / 90 / 180 deg and zero link lengths, kept only when the data accept them).
    """
    if ds.actions is None or ds.pixels is None:
        raise DVSError("learning from actions needs 'actions' (T-1, n) and 'pixels' (T, c, m, 2)")
    Tn = ds.pixels.shape[0]
    if ds.actions.shape[0] != Tn - 1:
        raise DVSError(f"'actions' must have shape (T-1, n) = ({Tn - 1}, n) for {Tn} samples, found {ds.actions.shape}")
    if action_noise <= 0:
        raise DVSError(f"action_noise must be > 0 rad (the expected controller error per action), found {action_noise}")
    n = ds.actions.shape[1]
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    rk = RobustKernel(robust, robust_scale)
    actions = ds.actions
    q = integrate_actions(actions)
    k = prefix if prefix is not None else prefix_length(Tn, n, action_noise)
    k = int(min(max(k, 2), Tn))
    log.info(f"joints from actions: integrated (j(0) = 0), prefix of {k}/{Tn} samples "
             f"(expected drift {action_noise * np.sqrt(k):.3g} rad at its end)")
    sub = Dataset(q[:k], ds.pixels[:k], ds.image_size, ds.intrinsics, None, {}, ds.joint_types)
    if marker_prior and ds.m % 4:
        marker_prior = None
    res0 = learn_from_joints(sub, method=method, seed=seed, robust=robust, robust_scale=robust_scale,
                             max_iter=max_iter, intrinsics_prior=intrinsics_prior, marker_prior=marker_prior,
                             alternatives=False, distortion="none")  # stage d has no lens model (yet)
    stages = list(res0.stages)
    P = res0.model.params()
    sig = pixel_noise if pixel_noise is not None else pixel_sigma(res0.model, q[:k], ds.pixels[:k])
    w = action_weight(sig, action_noise)
    kp_full = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None

    def run_d(upto, q_start, P, w, label, dh_free=None):
        t = time.perf_counter()
        part = Dataset(q_start[:upto], ds.pixels[:upto], ds.image_size, ds.intrinsics, None, {}, ds.joint_types)
        out, P, q_new = stage_d(q_start[:upto], actions, part, P, w, rk, max_iter, kp_full, marker_prior=marker_prior,
                                dh_free=dh_free)
        stages.append({"stage": label, "cost": out.cost, "initial_cost": out.initial_cost, "iterations": out.iterations,
                       "seconds": time.perf_counter() - t, "stop": out.reason})
        log.info(f"stage {label}: cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations "
                 f"({time.perf_counter() - t:.2f} s, {out.reason}); lambda^(1/2) = {w:.3g} px/rad")
        return P, q_new, out.cost

    P, qk, _ = run_d(k, q, P, w, f"d (joints + model, samples 0-{k - 1})")
    q = q.copy()
    q[:k] = qk
    done = k
    while done < Tn:
        nxt = min(Tn, done + k)
        q[done:nxt] = integrate_actions(actions[done - 1: nxt - 1], q[done - 1])[1:]
        P, qn, _ = run_d(nxt, q, P, w, f"d (joints + model, samples 0-{nxt - 1})")
        q[:nxt] = qn
        done = nxt
    if pixel_noise is None:
        for _ in range(MAX_REWEIGHTS):
            model = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
            sig2 = chain_pixel_sigma(model, q, ds.pixels, actions, action_noise)
            w2 = action_weight(sig2, action_noise)
            log.info(f"  pixel noise re-estimated: {sig:.3f} -> {sig2:.3f} px")
            sig = sig2
            if abs(w2 / w - 1) <= REWEIGHT_TOL:
                break
            w = w2
            P, q, _ = run_d(Tn, q, P, w, "d (joints + model, re-weighted)")
    structure, held = {"snapped": False}, 0
    if snap_structure:
        def refit(P_s, dh_free):
            return run_d(Tn, q, P_s, w, "d (snapped kinematic structure)", dh_free=dh_free)

        P, q_s, structure = snap_kinematic_structure(P, stages[-1]["cost"], sig, refit, stages)
        q = q if q_s is None else q_s
        held = structure.get("held", 0)
    model = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
    pred = model.predict_np(q)
    err = error_stats(pred, ds.pixels)
    sigma = chain_pixel_sigma(model, q, ds.pixels, actions, action_noise, held)
    secs = time.perf_counter() - t0
    model.meta = {"method": method, "seed": seed, "train_samples": int(Tn), "train_error": err, "noise_sigma_px": sigma,
                  "seconds": secs, "stages": stages, "joints_from": "actions", "joint_convention": JOINT_CONVENTION,
                  "action_noise_rad": float(action_noise), "action_weight_px_per_rad": float(w), "prefix": int(k),
                  "kinematic_structure": structure}
    log.info(f"learned from actions in {secs:.2f} s: train error mean {err['mean']:.3f} px, "
             f"median {err['median']:.3f}; "
        f"noise sigma {sigma:.3f} px")
    return LearnResult(model, stages, secs, err, joints=q)

