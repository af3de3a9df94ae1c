"""A warm refit: the final full refinement (stage c) of a fitted model on changed pixels, for the outlier rounds
of ``learning.learn`` (issue 19, item 3: an exclusion of a few observations of 10^5 should not rerun every
stage and every start).

Index letters: T samples, n joints, m features, c cameras.

A refit is warm only from a previous fit that explains its data (``warm_refusal``). It keeps what the previous
fit chose: its kernel, its priors (intrinsics around the nominal, the
square-marker prior, the DH-offset prior, the scale gauge) and its lens models (``model.meta["distortion"]``,
coefficients free as they were, the prior centred on the dataset's nominal distortion); only the parameters
move, from the previous model's values. Plain rigs refine with ``learning.stages.stage_c``, rigs with mounts
with ``learning.mounted.stage_c_mounted``. The result's ``model.meta`` is the previous model's with the numbers
of the new fit (train error, noise sigma, verdict, stages, seconds, lens coefficients) and ``refit``
{"warm": True}; its ``fit`` is the verdict on the pixels given, which is what the caller judges before it takes
the refit (``learning.learn`` falls back to the whole learner when it does not explain them).
"""

from __future__ import annotations

import copy
import logging
import time

import numpy as np

from durablevs.core.geometry import DIST_MODELS
from durablevs.core.metrics import DETECTION_NOISE_PX, error_stats, fit_verdict, pixel_sigma
from durablevs.core.model import GAUGE, GAUGE_HAND, DVSModel
from durablevs.core.residuals import intrinsics_prior_weights
from durablevs.io.dataset import Dataset
from durablevs.learning.distortion import META_KEY as DIST_KEY
from durablevs.learning.from_joints import LearnResult
from durablevs.learning.mounted import Mounts, k_prior_of, stage_c_mounted
from durablevs.learning.stages import DistSpec, stage_c
from durablevs.solvers import RobustKernel, levenberg_marquardt

log = logging.getLogger(__name__)


def warm_refusal(prev: LearnResult, method: str, snap_structure: bool | None) -> str | None:
    """Why a warm refit from ``prev`` would not stand for the whole learner (None: it may): a method other
    than dvs (its stages differ), a held kinematic structure (its refit is a structure test of its own), or a
    previous fit that is itself poor: its verdict does not explain the data it was fitted to (shuffled joints;
    a screening fit through many wrong detections, whose lens choice and basin the wrong detections may have
    made: the whole learner and its alternative starts decide again on the pixels kept)."""
    if method != "dvs":
        return f"method {method}"
    meta = getattr(prev.model, "meta", None) or {}
    if snap_structure or (meta.get("kinematic_structure") or {}).get("held"):
        return "kinematic structure snapped"
    fit = prev.fit
    if fit is None:
        return "no verdict of the previous fit"
    if not fit.explains:
        return f"previous fit poor ({fit.reason})"
    return None


def refine(ds: Dataset, prev: LearnResult, robust: str = "huber", robust_scale: float = 3.0, max_iter: int = 100,
           intrinsics_prior: tuple[float, float] | None = (0.03, 0.02), marker_prior: float | None = 400.0,
           noise_px: float = DETECTION_NOISE_PX) -> LearnResult:
    """Stage c from ``prev.model`` (a DVSModel learned from ``ds``'s joints by ``learn_from_joints`` or
    ``learn_mounted`` with the same options) on ``ds.pixels`` (T, c, m, 2) (NaN: not observed or excluded),
    with the previous fit's lens models; the module docstring says what is kept. Returns a LearnResult with
    the verdict on ``ds.pixels``."""
    q, pixels = ds.joints, ds.pixels
    assert q is not None and pixels is not None and isinstance(prev.model, DVSModel)
    t0 = time.perf_counter()
    rk = RobustKernel(robust, robust_scale)
    P = prev.model.params()
    meta = copy.deepcopy(prev.model.meta)
    dist_report = meta.get(DIST_KEY)
    models = list(dist_report["models"]) if dist_report else (list(P.dist_models) if P.dist_models else None)
    dist_nom = ds.distortion8
    spec = None
    if models is not None and (set(models) != {"none"} or P.dist is not None):
        spec = DistSpec(P.dist.numpy() if P.dist is not None else np.zeros((ds.c, 8)), models, dist_nom)
    mounts = Mounts.of(ds)
    t = time.perf_counter()
    if mounts.mounted:
        out, P = stage_c_mounted(q, ds, P, mounts, levenberg_marquardt, rk, max_iter,
                                 k_prior=k_prior_of(ds, intrinsics_prior), marker_prior=marker_prior, dist=spec)
        gauge = GAUGE_HAND if mounts.hand[0] else GAUGE
    else:
        kp = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None
        out, P = stage_c(q, ds, P, levenberg_marquardt, rk, max_iter, k_prior=kp,
                         marker_prior=marker_prior if ds.m % 4 == 0 else None, dist=spec)
        gauge = GAUGE
    stage = {"stage": "c (warm refit)", "cost": out.cost, "initial_cost": out.initial_cost,
             "iterations": out.iterations, "seconds": time.perf_counter() - t, "stop": out.reason}
    log.info(f"stage c (warm refit): cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations "
             f"({stage['seconds']:.2f} s, {out.reason})")
    model = DVSModel.from_params(P, gauge=gauge, image_size=ds.image_size)
    pred = model.predict_np(q)
    fit = fit_verdict(pred, pixels, noise_px)
    err = error_stats(pred, pixels)
    n_dist = sum(len(DIST_MODELS[mo]) for mo in models) if dist_report and models else 0
    secs = time.perf_counter() - t0
    meta.update(train_error=err, noise_sigma_px=pixel_sigma(model, q, pixels, extra_dof=n_dist), seconds=secs,
                stages=[stage], fit=fit.to_dict(), refit={"warm": True, "from_seconds": prev.seconds})
    if dist_report:
        d = np.zeros((ds.c, 8)) if P.dist is None else P.dist.detach().numpy()
        meta[DIST_KEY] = {**dist_report, "coefficients": d.tolist()}
    model.meta = meta
    log.info(f"warm refit in {secs:.2f} s: train error mean {err['mean']:.3f} px; {fit.reason}")
    return LearnResult(model, [stage], secs, err, fit=fit)
