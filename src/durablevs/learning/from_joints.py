"""Learning a DVSModel when the joints are observed: stages a, b, c (``learning.stages``) per method, then the
optional kinematic-structure step (``learning.structure``).

Index letters: T samples, n joints, m features, c cameras.

Methods: ``dvs`` (a, b, c), ``nofull`` (a, b), ``onlyfull`` (c from a default start: the triangulated
cameras and structure, and the paper code's all-zero DH table), ``lbfgs`` (a, b, c, each with the
paper's L-BFGS instead of Levenberg-Marquardt, from the same initialisations).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.gauge import to_base_gauge
from durablevs.core.geometry import DIST_MODELS
from durablevs.core.metrics import DETECTION_NOISE_PX, FitVerdict, error_stats, fit_verdict, pixel_sigma
from durablevs.core.model import GAUGE, DVSModel, cameras, smallest_dist_model, structure
from durablevs.core.residuals import intrinsics_prior_weights
from durablevs.io.dataset import Dataset
from durablevs.learning.distortion import META_KEY as DIST_KEY
from durablevs.learning.distortion import MODES as DIST_MODES
from durablevs.learning.distortion import choose_distortion, undistorted_pixels
from durablevs.learning.stages import DistSpec, default_params, robust_pixel_cost, stage_a, stage_b, stage_c
from durablevs.learning.starts import (
    START_FLAGS,
    UNCONVERGED,
    stage_a_candidates,
    start_degeneracy,
    starting_intrinsics,
)
from durablevs.learning.structure import snap_kinematic_structure
from durablevs.solvers import RobustKernel, lbfgs_minimize, levenberg_marquardt

log = logging.getLogger(__name__)
METHODS = ("dvs", "nofull", "onlyfull", "lbfgs")
# Stage-a starts taken through stages b and c at most when the first looks degenerate; when it looked sound
# (and fitted the pixels) but the model does not explain the data, one more is tried.
MAX_STARTS = 3


@dataclass
class LearnResult:
    """``joints``: the joints used for the training samples (inferred ones when learning from actions).
    ``fit.explains`` False: the model does not explain the data (``fit.reason`` says why)."""

    model: DVSModel
    stages: list = field(default_factory=list)  # per stage: dict(name, cost, iterations, seconds)
    seconds: float = 0.0
    train_error: dict = field(default_factory=dict)
    joints: np.ndarray | None = None
    fit: FitVerdict | None = None  # the goodness-of-fit verdict (``core.metrics.fit_verdict``), also meta["fit"]
    outliers: np.ndarray | None = None  # (T, c, m) bool: observations excluded as wrong (``learning.outliers``)


def learn_from_joints(ds: Dataset, method: str = "dvs", seed: int = 0, robust: str = "huber",
                      robust_scale: float = 3.0, max_iter: int = 100,
                      intrinsics_prior: tuple[float, float] | None = (0.03, 0.02),
                      marker_prior: float | None = 400.0, lbfgs_max_iter: int = 5000,
                      snap_structure: bool | None = None, noise_px: float = DETECTION_NOISE_PX,
                      alternatives: bool = True, distortion: str = "auto") -> LearnResult:
    """Learn a DVSModel from a dataset with ``joints`` (T, n) and ``pixels`` (T, c, m, 2); see ``learn.learn``.

    ``distortion``: "auto" (default: each camera's lens model chosen by BIC, ``learning.distortion``), or one of
    none / radial / plumb_bob / rational for every camera. The dataset's nominal ``distortion`` is the prior
    centre and undistorts the pixels the stage-a starts see; the report goes to ``model.meta["distortion"]``.

    ``noise_px``: the detector's per-coordinate pixel noise the verdict judges the fit against.
    ``alternatives``: try the other stage-a starts when the first looks degenerate or the fitted model does
    not explain the data (methods dvs and nofull; at most ``MAX_STARTS`` are taken to the end).
    Progress lines go to this module's logger (INFO)."""
    if method not in METHODS:
        raise DVSError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    torch.manual_seed(seed)
    rk = RobustKernel(robust, robust_scale)
    solver = lbfgs_minimize if method == "lbfgs" else levenberg_marquardt
    it_a = it_c = max_iter if method != "lbfgs" else lbfgs_max_iter
    it_b = 40 if method != "lbfgs" else lbfgs_max_iter
    t0 = time.perf_counter()
    stages = []
    q = ds.joints
    assert q is not None and ds.pixels is not None, "learning from joints needs joints and pixels"
    pixels: np.ndarray = ds.pixels  # (T, c, m, 2), narrowed for the closures below

    def record(stages, name, out, t):
        stages.append({"stage": name, "cost": out.cost, "initial_cost": out.initial_cost, "iterations": out.iterations,
                       "seconds": time.perf_counter() - t, "stop": out.reason})
        log.info(f"stage {name}: cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations "
                 f"({time.perf_counter() - t:.2f} s, {out.reason})")

    if int(ds.observed.any(1).any(1).sum()) < 3:  # type: ignore[call-overload]  # numpy stubs: any(1) may be a scalar
        raise DVSError("fewer than 3 samples observe any feature; nothing to learn from")
    if marker_prior and ds.m % 4:
        log.info(f"  {ds.m} features are not groups of 4 marker corners: no square-marker prior")
        marker_prior = None
    kp = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None
    if distortion not in DIST_MODES:
        raise DVSError(f"unknown distortion mode {distortion!r}; expected one of {', '.join(DIST_MODES)}")
    c = ds.c
    dist_nom = ds.distortion8  # (c, 8) or None: the prior centre
    # stage a with the nominal distortion held (None: pinholes; refined with radial terms when they do not fit)
    dist_a_fixed = DistSpec(dist_nom, ["none"] * c) if dist_nom is not None and dist_nom.any() else None

    def run_a(name, make):
        """Stage a from one start: (name, out_a, init, stage-a verdict, degeneracy flags, seconds), or None."""
        t = time.perf_counter()
        try:
            init = make()
        except DVSError as e:
            log.info(f"  start {name}: {e}")
            return None
        out_a, init, obs_a = stage_a(ds, solver, rk, it_a, marker_prior=marker_prior, init=init, dist=dist_a_fixed)
        va = out_a.values
        dist_a = None if dist_a_fixed is None else dist_a_fixed.value
        with torch.no_grad():
            uv_a, _, _ = cameras(structure(va["T_world_ee"], va["p_ee"]), va["K"], va["T_cam_world"], dist_a)
        px_a = np.where((obs_a.numpy() > 0)[..., None], pixels, np.nan)
        verdict_a = fit_verdict(uv_a.numpy(), px_a, noise_px)
        models_a = ["none"] * c
        if not verdict_a.explains and distortion != "none" and dist_a_fixed is None:
            # a pinhole that does not explain the pixels: the same start with radial terms (k1, k2) free
            init_r = dataclasses.replace(init, K=va["K"].numpy(), T_cam_world=va["T_cam_world"].numpy(),
                                         p_ee=va["p_ee"].numpy(), T_world_ee=va["T_world_ee"].numpy(), log=[])
            spec = DistSpec(np.zeros((c, 8)), ["radial"] * c)
            out_r, _, obs_r = stage_a(ds, solver, rk, it_a, marker_prior=marker_prior, init=init_r, dist=spec)
            vr = out_r.values
            with torch.no_grad():
                uv_r, _, _ = cameras(structure(vr["T_world_ee"], vr["p_ee"]), vr["K"], vr["T_cam_world"], vr["dist"])
            verdict_r = fit_verdict(uv_r.numpy(), px_a, noise_px)
            log.info(f"  start {name}: stage a with radial distortion: residual scale {verdict_r.sigma_px:.3g} px")
            if verdict_r.sigma_px < verdict_a.sigma_px:
                out_a, verdict_a, va, dist_a, models_a = out_r, verdict_r, vr, vr["dist"], ["radial"] * c
        flags = start_degeneracy(init)
        if out_a.reason == "max_iter":  # a start far from the basin crawls: worth comparing with the others
            flags[UNCONVERGED] = f"stage a stopped at its {it_a} iterations without converging"
        log.info(f"  start {name}: stage-a residual scale {verdict_a.sigma_px:.3g} px"
                 + (f"; suspect: {', '.join(flags.values())}" if flags else ""))
        return {"name": name, "out_a": out_a, "init": init, "verdict_a": verdict_a, "flags": flags,
                "seconds": time.perf_counter() - t, "dist_a": dist_a, "models_a": models_a}

    def after_stage_a(va, init, dist_a, kin, stages_k):
        """Stage b from stage-a values ``va``, then the model in the base gauge (Params, with stage a's lens)."""
        t = time.perf_counter()
        out_b = stage_b(q, va["T_world_ee"].numpy(), va["p_ee"].numpy(), init.sample_ok, solver, it_b,
                        joint_types=ds.joint_types, info=kin)
        record(stages_k, "b (kinematics from poses)", out_b, t)
        vb = out_b.values
        G = vb["G"].numpy()
        s = kin["scale"]  # stage-a units per metre (1 without slides)
        p_ee_n = (va["p_ee"].numpy() / s) @ G[:3, :3].T + G[:3, 3]
        T_cam = va["T_cam_world"].numpy().copy()
        T_cam[:, :3, 3] /= s
        P = to_base_gauge(vb["T_world_base"].numpy(), vb["dh"].numpy(), p_ee_n, va["K"].numpy(), T_cam,
                          kin["joint_types"])
        P.dist = None if dist_a is None else dist_a.detach().clone()
        return P

    def lens_restart(a, P, report, stages_k):
        """The BIC chose a lens but stage a (and so stage b) saw pinholes: stage a again with the chosen lens
        models (from their fitted coefficients), stages b and c from there; the better robust fit is kept."""
        models = report["models"]
        va, init = a["out_a"].values, a["init"]
        init_r = dataclasses.replace(init, K=va["K"].numpy(), T_cam_world=va["T_cam_world"].numpy(),
                                     p_ee=va["p_ee"].numpy(), T_world_ee=va["T_world_ee"].numpy(), log=[])
        t = time.perf_counter()
        out_r, _, _ = stage_a(ds, solver, rk, it_a, marker_prior=marker_prior, init=init_r,
                              dist=DistSpec(np.asarray(report["coefficients"]), models, dist_nom))
        record(stages_k, "a (again, with the chosen lens)", out_r, t)
        kin_r: dict = {}
        P_r = after_stage_a(out_r.values, init, out_r.values["dist"], kin_r, stages_k)
        t = time.perf_counter()
        out_c, P_r = stage_c(q, ds, P_r, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior,
                             dist=DistSpec(P_r.dist.numpy(), models, dist_nom))
        record(stages_k, "c (full model, chosen lens)", out_c, t)
        cost = lambda P_: robust_pixel_cost(DVSModel.from_params(P_).predict_np(q), pixels, rk)  # noqa: E731
        c0, c1 = cost(P), cost(P_r)
        report["restart"] = {"cost_before": c0, "cost_after": c1, "kept": bool(c1 < c0)}
        log.info(f"  distortion: restart from stage a with the chosen lens: robust cost {c0:.4g} -> {c1:.4g}")
        if c1 < c0:
            report["coefficients"] = (P_r.dist.numpy() if P_r.dist is not None else np.zeros((c, 8))).tolist()
            return P_r, kin_r
        return P, None

    def finish(a):
        """Stages b and c (and the structure snap) from a stage-a result: its model and predictions at q, stages,
        structure, held, verdict and robust cost."""
        stages_k: list = []
        out_a, init = a["out_a"], a["init"]
        if method != "onlyfull":
            record(stages_k, "a (cameras + structure + poses)", out_a, time.perf_counter() - a["seconds"])
            stages_k[-1]["start"] = a["name"]
            va = out_a.values
            kin: dict = {}
            P = after_stage_a(va, init, a["dist_a"], kin, stages_k)
        else:
            kin = {}
            P = default_params(ds.n, ds, init)
            if "P" in ds.types:
                P.joint_types = ds.types
        out_c = None
        dist_report = None
        models0 = a["models_a"] if method != "onlyfull" else ["none"] * c
        if dist_nom is not None and dist_nom.any() and distortion == "auto":  # the nominal's models, freed
            models0 = [smallest_dist_model(row) for row in dist_nom]
        if method != "nofull":
            t = time.perf_counter()
            spec0 = None if set(models0) == {"none"} else DistSpec(
                P.dist.numpy() if P.dist is not None else np.zeros((c, 8)), models0, dist_nom)
            out_c, P = stage_c(q, ds, P, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior, dist=spec0)
            record(stages_k, "c (full model)", out_c, t)
            if distortion != "none" or P.dist is not None:
                def fit_c(P_s, spec, it):
                    t = time.perf_counter()
                    out, P2 = stage_c(q, ds, P_s, solver, rk, it, k_prior=kp, marker_prior=marker_prior, dist=spec)
                    record(stages_k, f"c (distortion {'/'.join(sorted(set(spec.models)))})", out, t)
                    return P2

                P, dist_report = choose_distortion(P, models0, q, pixels, fit_c, dist_nom, distortion,
                                                   max_iter=min(it_c, 40), score_test=method != "lbfgs")
                if method != "onlyfull" and a["dist_a"] is None and set(dist_report["models"]) != {"none"}:
                    P, kin_r = lens_restart(a, P, dist_report, stages_k)
                    kin = kin_r if kin_r is not None else kin
        structure_k, held_k = None, 0
        if snap_structure and out_c is not None:
            def refit(P_s, dh_free):
                t = time.perf_counter()
                out, P2 = stage_c(q, ds, P_s, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior,
                                  dh_free=dh_free)
                record(stages_k, "c (snapped kinematic structure)", out, t)
                return P2, None, out.cost

            sig = pixel_sigma(DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size), q, pixels)
            P, _, structure_k = snap_kinematic_structure(P, out_c.cost, sig, refit, stages_k)
            held_k = structure_k.get("held", 0)
        model_k = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
        pred = model_k.predict_np(q)
        return {"model": model_k, "pred": pred, "stages": stages_k, "structure": structure_k, "dist": dist_report,
                "held": held_k, "kin": kin, "verdict": fit_verdict(pred, pixels, noise_px),
                "cost": robust_pixel_cost(pred, pixels, rk)}

    def rank(queue):
        """Best stage-a fit first: one that explains the pixels it used, used >= 90 % of what the widest start
        used (a start that leaves a camera out fits the rest easily), then the lowest residual scale."""
        most = max(a["verdict_a"].observations for a in queue) if queue else 0
        queue.sort(key=lambda a: (not a["verdict_a"].explains, a["verdict_a"].observations < 0.9 * most,
                                  a["verdict_a"].sigma_px))

    # The common case runs one start; the alternatives run only when it looks degenerate (or fits stage a
    # badly), and again when the fitted model does not explain the data (see ``learning.starts``).
    K0 = starting_intrinsics(ds)
    candidates = stage_a_candidates(pixels if dist_nom is None or dist_a_fixed is None
                                    else undistorted_pixels(pixels, K0, dist_nom), K0)
    alternatives = alternatives and method in ("dvs", "nofull")
    queue: list = []
    pending = list(candidates)
    while not queue and pending:  # the first start that can be built (any method: as the old fallback did)
        first = run_a(*pending.pop(0))
        queue += [first] if first is not None else []
    pending = pending if alternatives else []
    suspect = not queue or bool(set(queue[0]["flags"]) & set(START_FLAGS)) or not queue[0]["verdict_a"].explains
    # a sound first start that fits stage a but not the joints: one more start, then the verdict stands
    max_starts = MAX_STARTS if suspect else 2
    if suspect:
        queue += [a for a in (run_a(*cand) for cand in pending) if a is not None]
        pending = []
        rank(queue)
    if not queue:
        raise DVSError("no stage-a start could be built from the pixels (see the log lines 'start ...')")
    tried: list = []
    best = None
    while queue and len(tried) < max_starts:
        a = queue.pop(0)
        f = finish(a)
        tried.append({"start": a["name"], "suspect": list(a["flags"].values()), "flags": sorted(a["flags"]),
                      "stage_a_explains": a["verdict_a"].explains,
                      "stage_a_sigma_px": a["verdict_a"].sigma_px, "sigma_px": f["verdict"].sigma_px,
                      "explains": f["verdict"].explains, "cost": f["cost"]})
        log.info(f"  start {a['name']}: {f['verdict'].reason}")
        if best is None or (not f["verdict"].explains, f["cost"]) < (not best["verdict"].explains, best["cost"]):
            best = {**f, "name": a["name"]}
        if best["verdict"].explains:
            break
        if pending:  # the first start did not explain the data: bring in the others
            queue += [a for a in (run_a(*cand) for cand in pending) if a is not None]
            pending = []
            rank(queue)
    assert best is not None
    model, kin_structure, held, fit = best["model"], best["structure"], best["held"], best["verdict"]
    stages.extend(best["stages"])
    start_info = {"used": best["name"], "candidates_tried": len(tried), "tried": tried}
    err = error_stats(best["pred"], ds.pixels)
    n_dist = 0 if best["dist"] is None else sum(len(DIST_MODELS[mo]) for mo in best["dist"]["models"])
    sigma = pixel_sigma(model, q, ds.pixels, extra_dof=n_dist - held)
    secs = time.perf_counter() - t0
    model.meta = {"method": method, "seed": seed, "train_samples": int(ds.T), "train_error": err,
                  "noise_sigma_px": sigma, "seconds": secs, "stages": stages, "start": start_info,
                  "fit": fit.to_dict(), "joint_types": model.kinematics.types,
                  "joint_types_source": "dataset" if ds.joint_types is not None
                  else ("detected" if method != "onlyfull" else "default")}
    if best["kin"].get("poe_rms_by_types") and ds.joint_types is None:  # the detection's residual comparison
        model.meta["joint_types_poe_rms"] = best["kin"]["poe_rms_by_types"]
    if kin_structure is not None:
        model.meta["kinematic_structure"] = kin_structure
    if best["dist"] is not None:
        model.meta[DIST_KEY] = best["dist"]
    log.info(f"learned in {secs:.2f} s: train error mean {err['mean']:.3f} px, median {err['median']:.3f}, "
             f"p95 {err['p95']:.3f}; noise sigma {sigma:.3f} px; start {best['name']} of {len(tried)} tried")
    log.info(f"fit: {fit.reason}")
    return LearnResult(model, stages, secs, err, fit=fit)
