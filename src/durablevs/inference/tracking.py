"""Kinematic redundancy without encoders: choose, among the joint solutions that explain an image, the one
consistent with the commanded actions (the paper's appendix "Disambiguating Kinematic Redundancy").

Index letters: T samples, S candidates (hypotheses) per sample, n joints, m features, c cameras.

The map joints -> end-effector pose is not injective: a 6-R arm has up to 8 inverse-kinematics branches for
one pose (shoulder, elbow, wrist), every joint has the 2 pi copies, and a 7-DoF arm has a one-parameter
self-motion. All of them predict exactly the same pixels, so inference from one image cannot tell them
apart. Over consecutive samples it can: if the robot was at ``j(t)`` and was commanded ``a(t)``, it is now
near ``j(t) + a(t)``; a hypothesis on the wrong branch moves differently in joint space for the same motion
in space, so its prediction stops matching the image.

:func:`track_joints` keeps a small beam of hypotheses (a multiple-hypothesis filter with Viterbi
backtracking):

* t = 0: the hypotheses are ``q0`` (one or more guesses), or, when it is unknown, the distinct solutions of
  inverse kinematics from ``n_starts`` random starts in [-pi, pi]^n (the branches);
* t -> t+1: every hypothesis h is propagated to ``h + a(t)`` and corrected on image t+1 by a MAP inverse
  kinematics: min over q of |pixel residual|^2 + (sigma_pixel / sigma_action)^2 |q - h - a(t)|^2
  (:func:`solve_ik`: the batched numpy Levenberg-Marquardt (``durablevs.solvers.numpy_lm``) over all
  hypotheses at once, or the generic torch solver); its cost, in units of sigma_pixel^2, is added to the
  hypothesis' path cost;
* hypotheses closer than ``merge_tol`` rad are merged (the cheaper survives), those more than ``prune``
  above the best are dropped, at most ``beam`` are kept (all of the first image's branches start: they
  explain it equally well, and which one is true is what the following samples decide);
* at the end the cheapest path is read back through the stored parents, so the choice at early samples
  uses the later images too.

The returned joints are in whatever convention the model uses (``q0`` and the model must agree; a model
learned from actions uses j(0) = 0, see ``learn_deltas``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.kernels import ModelArrays, PixelResidual, fk
from durablevs.core.model import DVSModel, predict, prismatic_mask
from durablevs.core.residuals import DEFAULT_ACTION_NOISE, pixel_residual
from durablevs.inference.joints import PRISMATIC_START_RANGE, solve_joints_image
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt


@dataclass
class TrackResult:
    joints: np.ndarray  # (T, n) the chosen path
    pixel_rms: np.ndarray  # (T,) RMS pixel residual (per coordinate) of the chosen joints
    hypotheses: np.ndarray  # (T,) number of hypotheses alive after sample t
    branches_at_start: int  # distinct solutions explaining the first image (q0 unknown), or len(q0)
    path_cost: float  # of the chosen path, in units of sigma_pixel^2


def _arrays(model: DVSModel):
    P = model.params()
    return P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world, {"camera_mount": P.camera_mount,
                                                              "feature_mount": P.feature_mount}


def solve_ik(model, uv: np.ndarray, starts: np.ndarray, prior: np.ndarray | None = None,
             prior_weight: float = 0.0, robust: RobustKernel | None = None, max_iter: int = 30, ftol: float = 1e-7,
             method: str = "numpy"):
    """Joints explaining one image from S starts, independently. uv (c, m, 2) with NaN, starts (S, n).

    prior (S, n) and prior_weight (px / rad): adds prior_weight * (q - prior) to each candidate's residual
    (MAP with a Gaussian prior). Returns (q (S, n), pixel SSE (S,), prior SSE (S,), observed coordinates).
    model: DVSModel, or ``durablevs.core.kernels.prepare(model)`` for method "numpy". method: "numpy" (the batched
    Levenberg-Marquardt, Huber by reweighting; the default, ~100x faster) or "torch" (the generic
    ``solvers.levenberg_marquardt`` with the hypotheses as blocks).
    """
    starts = np.asarray(starts, dtype=np.float64)
    S, n = starts.shape
    obs1 = np.isfinite(uv).all(-1)
    rk = robust or RobustKernel("huber", 3.0)
    if method == "numpy":
        return _solve_ik_np(model, uv, obs1, starts, prior, prior_weight, rk, max_iter)
    if method != "torch":
        raise DVSError(f"unknown inverse-kinematics method {method!r}; expected numpy or torch")
    Tb, dh, p_ee, K, Tc, mounts = _arrays(model)
    jt = model.joint_types
    tgt = torch.as_tensor(np.nan_to_num(uv))[None].expand(S, *uv.shape)
    ob = torch.as_tensor(obs1.astype(np.float64))[None].expand(S, *obs1.shape)
    pr = None if prior is None or prior_weight <= 0 else torch.as_tensor(np.asarray(prior, dtype=np.float64))
    pad = n % 2  # the kernel acts on pairs of residuals

    def res(v):
        uvp, front, depth = predict(v["q"], Tb, dh, p_ee, K, Tc, jt, **mounts)
        r = pixel_residual(uvp, front, depth, tgt, ob, K)
        if pr is not None:
            rp = prior_weight * (v["q"] - pr)
            if pad:
                rp = torch.cat([rp, torch.zeros(S, 1, dtype=rp.dtype)], 1)
            r = torch.cat([r, rp], 1)
        return r, None

    blocks = {"q": Var(torch.as_tensor(starts).clone())}
    levenberg_marquardt(res, {}, blocks, robust=rk, max_iter=max_iter, ftol=ftol)
    q = blocks["q"].value
    with torch.no_grad():
        uvp, front, depth = predict(q, Tb, dh, p_ee, K, Tc, jt, **mounts)
        r = pixel_residual(uvp, front, depth, tgt, ob, K)
        sse = (r * r).sum(1).numpy()
        psse = np.zeros(S) if pr is None else ((prior_weight * (q - pr)) ** 2).sum(1).numpy()
    return q.numpy().copy(), sse, psse, 2 * int(obs1.sum())


def _solve_ik_np(model, uv, obs1, starts, prior, prior_weight, rk: RobustKernel, max_iter: int):
    """``solve_ik`` on the numpy kernels (``durablevs.inference.joints.solve_joints_image``; same cost, same
    return)."""
    A = _for_solver(model, "numpy")
    S = starts.shape[0]
    if rk.kind not in ("huber", "l2"):
        raise DVSError(f"solve_ik (numpy) supports the huber and l2 kernels, not {rk.kind!r}; use method='torch'")
    tgt0 = np.broadcast_to(np.where(obs1[..., None], uv, 0.0), (S,) + uv.shape)
    w = np.broadcast_to(obs1.astype(np.float64), (S,) + obs1.shape)
    use_prior = prior is not None and prior_weight > 0
    reg = float(prior_weight) ** 2 if use_prior else 0.0
    q, _, _ = solve_joints_image(A, tgt0, w, starts, None, None, max_iter, reg,
                                 rk.scale if rk.kind == "huber" else None, tgt0,
                                 x_ref=np.asarray(prior, dtype=np.float64) if use_prior else None)
    r, _ = PixelResidual(A, tgt0, w).residual(fk(A, q))
    sse = (r * r).sum(-1)
    psse = (reg * ((q - prior) ** 2).sum(-1)) if use_prior else np.zeros(S)
    return q, sse, psse, 2 * int(obs1.sum())


def _for_solver(model, method: str):
    """What :func:`solve_ik` takes for ``method``: the model's numpy arrays (``durablevs.core.kernels.prepare``,
    once per sequence) for "numpy", the model itself for "torch"."""
    if method != "numpy":
        return model
    return ModelArrays.from_model(model)


def _merge(q: np.ndarray, cost: np.ndarray, tol: float):
    """Indices of hypotheses to keep: cheapest first, dropping any within tol (max-abs) of a kept one."""
    keep: list[int] = []
    for i in np.argsort(cost):
        if all(np.abs(q[i] - q[j]).max() > tol for j in keep):
            keep.append(i)
    return np.array(keep, dtype=int)


def image_branches(model, uv: np.ndarray, n_starts: int = 64, seed: int = 0, merge_tol: float = 0.05,
                   pixel_noise: float = 0.5, tol_sigma: float = 3.0, robust: RobustKernel | None = None,
                   method: str = "numpy", max_starts: int = 1024):
    """Distinct joint solutions that explain one image (c, m, 2) about as well as the best one, from random
    starts in [-pi, pi]^n, wrapped into [-pi, pi) (the 2 pi copies of a solution are one branch here).
    Returns (q (B, n), pixel SSE (B,)), best first. 'About as well': SSE within ``tol_sigma`` sigma of the
    chi-square spread, ``tol_sigma * sigma^2 * sqrt(2 k)`` for k observed coordinates.

    Starts come in batches of ``n_starts`` until a batch finds no new branch (at most ``max_starts``): an
    image of one marker in one camera has the planar-pose ambiguity on top of the arm's branches (16 for a
    UR5), and 64 starts found only 9 of them for a learned model. model: DVSModel (or, for "numpy", its
    ``durablevs.core.kernels.prepare`` arrays).
    """
    rng = np.random.default_rng(seed)
    n = model.n
    mm = _for_solver(model, method)
    slide = prismatic_mask(model.joint_types, n)
    box = np.where(slide, PRISMATIC_START_RANGE, np.pi)  # starts: +-pi rad, +-0.5 m for a slide
    Q, E = [], []
    count, used, k = 0, 0, 0
    while used < max_starts:
        size = min(n_starts, max_starts - used)
        starts = rng.uniform(-1.0, 1.0, (size, n)) * box
        if used == 0:
            starts[0] = 0.0
        q, sse, _, k = solve_ik(mm, uv, starts, robust=robust, max_iter=60, ftol=1e-10, method=method)
        used += size
        Q.append(np.where(slide, q, (q + np.pi) % (2 * np.pi) - np.pi))  # slides (metres) are not wrapped
        E.append(sse)
        q, sse = np.concatenate(Q), np.concatenate(E)
        ok = np.isfinite(sse) & (sse <= sse.min() + tol_sigma * pixel_noise ** 2 * np.sqrt(2 * max(k, 1)) + 1e-9)
        keep = _merge(q[ok], sse[ok], merge_tol)
        if len(keep) <= count:
            break
        count = len(keep)
    return q[ok][keep], sse[ok][keep]


def track_joints(model: DVSModel, pixels_seq: np.ndarray, actions: np.ndarray, q0: np.ndarray | None = None, *,
                 action_noise: float = DEFAULT_ACTION_NOISE, pixel_noise: float | None = None, beam: int = 16,
                 n_starts: int = 64, merge_tol: float = 0.05, prune: float = 200.0, seed: int = 0,
                 max_iter: int = 20, robust: RobustKernel | None = None, method: str = "numpy") -> TrackResult:
    """Joints (T, n) for an image sequence pixels_seq (T, c, m, 2) and the actions (T-1, n) commanded between
    them, choosing among the inverse-kinematics branches the one consistent with the actions.

    q0: (n,) or (S, n) guesses for the first sample (each is a hypothesis, held with the action prior), or
    None: the branches of the first image from ``n_starts`` random starts. pixel_noise (px): default the
    model's learned ``meta['noise_sigma_px']`` (0.5 if absent). prune: hypotheses whose path cost exceeds the
    best by more than this (in sigma_pixel^2) are dropped. method: the inverse-kinematics solver of
    :func:`solve_ik` ("numpy", the default, or "torch").
    """
    pixels_seq = np.asarray(pixels_seq, dtype=np.float64)
    if pixels_seq.ndim != 4 or pixels_seq.shape[1:] != (model.c, model.m, 2):
        raise DVSError(f"pixels_seq must have shape (T, {model.c}, {model.m}, 2), found {pixels_seq.shape}")
    Tn, n = pixels_seq.shape[0], model.n
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != (Tn - 1, n):
        raise DVSError(f"actions must have shape (T-1, n) = ({Tn - 1}, {n}), found {actions.shape}")
    if not action_noise > 0:
        raise DVSError(f"action_noise must be > 0 rad (the expected controller error per action), found {action_noise}")
    sig = pixel_noise if pixel_noise is not None else float(model.meta.get("noise_sigma_px", 0.5) or 0.5)
    w = sig / action_noise
    rk = robust or RobustKernel("huber", 3.0)
    mm = _for_solver(model, method)  # once for the whole sequence
    # t = 0
    if q0 is None:
        H, sse = image_branches(mm, pixels_seq[0], n_starts, seed, merge_tol, sig, robust=rk, method=method)
        cost = sse / sig ** 2
        branches = len(H)
    else:
        q0 = np.atleast_2d(np.asarray(q0, dtype=np.float64))
        H, sse, psse, _ = solve_ik(mm, pixels_seq[0], q0, q0, w, rk, max_iter, method=method)
        cost = (sse + psse) / sig ** 2
        branches = len(q0)
    order = np.argsort(cost)  # every branch of the first image survives: they are equally good explanations
    H, cost = H[order], cost[order]
    history = [(H, np.full(len(H), -1), cost)]
    pix = [sse[order]]
    for t in range(1, Tn):
        pred = H + actions[t - 1]
        if not np.isfinite(pixels_seq[t]).any():  # nothing seen: dead reckoning
            Hn, sse, psse = pred, np.zeros(len(H)), np.zeros(len(H))
        else:
            Hn, sse, psse, _ = solve_ik(mm, pixels_seq[t], pred, pred, w, rk, max_iter, method=method)
        cn = cost + (sse + psse) / sig ** 2
        keep = _merge(Hn, cn, merge_tol)
        keep = keep[cn[keep] <= cn[keep].min() + prune][:beam]
        H, cost = Hn[keep], cn[keep]
        history.append((H, keep, cost))
        pix.append(sse[keep])
    # backtrack the cheapest path
    joints = np.empty((Tn, n))
    rms = np.empty(Tn)
    alive = np.array([len(h[0]) for h in history])
    i = int(np.argmin(history[-1][2]))
    best_cost = float(history[-1][2][i])
    for t in range(Tn - 1, -1, -1):
        Ht, parent, _ = history[t]
        joints[t] = Ht[i]
        k = max(1, 2 * int(np.isfinite(pixels_seq[t]).all(-1).sum()))
        rms[t] = np.sqrt(pix[t][i] / k)
        i = int(parent[i]) if t > 0 else i
    return TrackResult(joints, rms, alive, branches, best_cost)
