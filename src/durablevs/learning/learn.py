"""``learn``: a DVSModel from a dataset, from joints (``learning.from_joints``: stages a, b, c) or, when the
dataset has actions and no joints, from the commanded joint deltas (``learning.deltas``).

Index letters: T samples, n joints, m features, c cameras. Progress lines go to the ``durablevs.learning``
loggers (INFO).

Import direction inside ``learning``: ``learn`` -> ``deltas`` -> ``from_joints`` -> ``stages`` / ``structure``
-> ``starts`` -> ``sfm`` / ``triangulation_start``, ``poe``; shared residuals, metrics and the gauge are in
``core``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from durablevs.core.covariance import model_pixel_std
from durablevs.core.errors import DVSError
from durablevs.core.metrics import DETECTION_NOISE_PX, SCALE_FACTOR, fit_verdict
from durablevs.core.model import DVSModel
from durablevs.core.support import META_KEY, JointSupport
from durablevs.io.dataset import Dataset
from durablevs.learning.accuracy import record_prediction
from durablevs.learning.deltas import learn_from_actions
from durablevs.learning.from_joints import METHODS, LearnResult, learn_from_joints
from durablevs.learning.mounted import is_mounted, learn_mounted
from durablevs.learning.outliers import HOPELESS_FACTOR, MAX_EXCLUDED_SHARE, exclude_outliers, masked
from durablevs.learning.refine import refine, warm_refusal
from durablevs.learning.starts import START_FLAGS

__all__ = ["METHODS", "LearnResult", "learn"]
PREDICT_ACCURACY = True  # record learning.accuracy's prediction in meta["predicted"] (off: the old meta only)
WARM_REFITS = True  # outlier refits start from the previous round's model (``learning.refine``; off: the whole
# learner every round, as before issue 19 item 3)


def learn(ds: Dataset, method: str = "dvs", seed: int = 0,
          robust: str = "huber", robust_scale: float = 3.0, max_iter: int = 100,
          intrinsics_prior: tuple[float, float] = (0.03, 0.02), marker_prior: float | None = 400.0,
          lbfgs_max_iter: int = 5000, snap_structure: bool | None = None,
          noise_px: float = DETECTION_NOISE_PX, distortion: str = "auto", outliers: bool = True,
          rounds: list | None = None, **from_actions) -> LearnResult:
    """Learn a DVSModel from a dataset with ``joints`` (T, n) and ``pixels`` (T, c, m, 2).

    ``snap_structure``: after stage c, hold the DH twists at multiples of 90 deg and small link lengths at 0
    where a likelihood-ratio test accepts it (``learning.structure.snap_kinematic_structure``; report in
    ``model.meta["kinematic_structure"]``). Default: off with joints, on when learning from actions.
    A dataset with ``actions`` (T-1, n) and no joints goes to ``learning.deltas.learn_from_actions``;
    ``from_actions`` are its own options (``action_noise``, ``pixel_noise``, ``prefix``).

    ``distortion``: each camera's lens model, "auto" (a BIC choice between none, radial, plumb_bob, rational;
    ``learning.distortion``; report in ``model.meta["distortion"]``) or one model for every camera (learning
    from joints; learning from actions keeps the pinhole).

    ``noise_px``: the per-coordinate pixel noise of the marker detector. The result's ``fit`` (also
    ``model.meta["fit"]``) says whether the model explains the data against it (``core.metrics.fit_verdict``).
    Every method records the training joints' support in ``model.meta["joint_support"]`` (``with_support``)
    and the predicted pixel uncertainty of every module in ``model.meta["prediction_std_px"]``
    (``with_uncertainty``), and the predicted held-out error with what ``dvs suggest`` needs in
    ``model.meta["predicted"]`` (``learning.accuracy.record_prediction``).

    ``outliers`` (learning from joints): test every observation against the fit, exclude wrong detections and
    refit (``learning.outliers``); the result's ``outliers`` (T, c, m) is the mask excluded (all False when
    none), ``model.meta["outliers"]`` the counts per camera, and ``fit`` judges the observations kept.
    ``rounds``: a list that receives each round's LearnResult. Round 0 is a screening fit from the first
    stage-a start only (the alternative starts, slow on data with wrong detections, wait for the refits on the
    data kept); when it excludes nothing and its start would have called for the alternatives, the plain
    learner runs as it would without ``outliers``. A refit after an exclusion is warm (``learning.refine``:
    stage c from the previous round's model with its lens models and priors, on the pixels kept) when the
    previous fit is sound (``learning.refine.warm_refusal``) and the refit explains the data; otherwise the
    whole learner runs with its alternative starts. ``model.meta["outliers"]["refits"]`` says which ran.
    """
    if method not in METHODS:
        raise DVSError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if ds.joints is None:
        if ds.actions is None:
            raise DVSError("learning needs 'joints' (T, n) or 'actions' (T-1, n)")
        if snap_structure is not None:
            from_actions["snap_structure"] = snap_structure
        res = learn_from_actions(ds, method=method, seed=seed, robust=robust, robust_scale=robust_scale,
                                 intrinsics_prior=intrinsics_prior, marker_prior=marker_prior, **from_actions)
        assert res.joints is not None and ds.pixels is not None
        res.fit = fit_verdict(res.model.predict_np(res.joints), ds.pixels, noise_px)
        res.model.meta["fit"] = res.fit.to_dict()
        return with_uncertainty(with_support(res), ds)
    if from_actions:
        raise DVSError(f"options {', '.join(sorted(from_actions))} apply only when learning from 'actions' "
                       "(the dataset has 'joints')")
    q = ds.joints
    assert ds.pixels is not None

    def fit(px: np.ndarray, rnd: int, alternatives: bool = True):
        d = ds if px is ds.pixels else replace(ds, pixels=px)
        learner = learn_mounted if is_mounted(d) else learn_from_joints
        r = learner(d, method=method, seed=seed, robust=robust, robust_scale=robust_scale,
                    max_iter=max_iter, intrinsics_prior=intrinsics_prior, marker_prior=marker_prior,
                    lbfgs_max_iter=lbfgs_max_iter, snap_structure=snap_structure, noise_px=noise_px,
                    distortion=distortion, alternatives=alternatives)
        if rounds is not None:
            rounds.append(r)
        return r.model.predict_np(q), r

    refits: list = []  # per outlier refit: {"round", "path": "warm" / "full", "reason"}
    last: list = []  # the previous round's accepted fit

    def round_fit(px: np.ndarray, rnd: int):
        """Round 0: the screening fit. A refit: warm (``learning.refine``: stage c from the previous round's
        model, its lens and priors) when the previous fit is sound and the refit explains the pixels kept,
        else the whole learner with its alternative starts."""
        why = None if rnd == 0 or not WARM_REFITS else (warm_refusal(last[-1], method, snap_structure) or "")
        if why == "":
            r = refine(replace(ds, pixels=px), last[-1], robust=robust, robust_scale=robust_scale,
                       max_iter=max_iter, intrinsics_prior=intrinsics_prior, marker_prior=marker_prior,
                       noise_px=noise_px)
            assert r.fit is not None
            if r.fit.explains:
                refits.append({"round": rnd, "path": "warm", "reason": ""})
                last.append(r)
                if rounds is not None:
                    rounds.append(r)
                return r.model.predict_np(q), r
            why = f"the warm refit does not explain the data ({r.fit.reason})"
        if rnd:
            refits.append({"round": rnd, "path": "full", "reason": why or "warm refits off"})
        pred, r = fit(px, rnd, alternatives=rnd > 0)
        last.append(r)
        return pred, r

    if not outliers:
        res = fit(ds.pixels, 0)[1]
        res.outliers = np.zeros(ds.observed.shape, bool)
    else:
        res_x, report = exclude_outliers(ds.pixels, round_fit, hopeless_px=HOPELESS_FACTOR * SCALE_FACTOR * noise_px)
        assert isinstance(res_x, LearnResult)
        res = res_x
        report.refits = refits
        if not report.mask.any() and report.rounds == 0 and wanted_alternatives(res):
            res = fit(ds.pixels, 0)[1]  # nothing excluded: exactly the plain learner
        res.outliers = report.mask
        info = report.to_dict()
        res.model.meta["outliers"] = info
        if report.stopped == "too_many" and res.fit is not None:
            res.fit.explains = False
            res.fit.reason = (f"{res.fit.reason}; the outlier tests would exclude more than "
                              f"{100 * MAX_EXCLUDED_SHARE:.0f}% of the observations")
        elif info["excluded"] and res.fit is not None:
            res.fit.reason += (f"; {info['excluded']} of {int(ds.observed.sum())} observations excluded as wrong "
                               "detections")
        if res.fit is not None:
            res.model.meta["fit"] = res.fit.to_dict()
        if info["excluded"]:
            ds = replace(ds, pixels=masked(ds.pixels, report.mask))
    return with_uncertainty(with_support(res, ds.joints), ds, ds.joints)


def wanted_alternatives(res: LearnResult) -> bool:
    """Would ``learn_from_joints`` have tried other stage-a starts after the first one of ``res``? (its start
    was suspect, its stage a did not explain the pixels, or the model does not explain the data)."""
    tried = res.model.meta.get("start", {}).get("tried", [])
    if not tried:
        return False
    t0 = tried[0]
    return bool(set(t0.get("flags", [])) & set(START_FLAGS)) or not t0.get("stage_a_explains", True) or (
        res.fit is not None and not res.fit.explains)


def with_support(res: LearnResult, joints=None) -> LearnResult:
    """Record the training joints' distribution (``core.support.JointSupport``) of ``joints`` (T, n) (default
    ``res.joints``, the inferred ones when learning from actions) in ``res.model.meta["joint_support"]``;
    structured models only (the neural baselines have no inverse to guide)."""
    q = res.joints if joints is None else joints
    if isinstance(res.model, DVSModel) and q is not None and len(q) >= 2:
        res.model.meta[META_KEY] = JointSupport.from_joints(q).to_dict()
    return res


def with_uncertainty(res: LearnResult, ds: Dataset, joints=None) -> LearnResult:
    """Record the predicted pixel std of the model's predictions at the training joints, from the Gauss-Newton
    covariance of all its parameters (``core.covariance.model_pixel_std``: overall, per camera, per marker),
    in ``res.model.meta["prediction_std_px"]``; structured models with a learned noise level only."""
    q = res.joints if joints is None else joints
    sigma = getattr(res.model, "meta", {}).get("noise_sigma_px") if isinstance(res.model, DVSModel) else None
    if q is None or sigma is None or not float(sigma) > 0 or ds.pixels is None:
        return res
    obs = np.isfinite(ds.pixels).all(-1)
    res.model.meta["prediction_std_px"] = model_pixel_std(res.model.params(), q, obs, float(sigma))
    if PREDICT_ACCURACY and q.shape[0] == obs.shape[0]:
        record_prediction(res.model, q, obs)  # meta["predicted"]: held-out error, weak parameters (issue 19)
    return res
