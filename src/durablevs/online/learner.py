"""Online recalibration: detect a change in the cell, say which module changed, re-learn only that module.

Index letters: T samples, n joints, m features, c cameras, G detection groups (markers; 4 features each).
Why this module is long: one class orchestrates screening, test, attribution, re-learning and structure, which
share its state; the statistics, hypotheses and structural steps live in their own modules.

An :class:`OnlineLearner` wraps a learned :class:`~durablevs.core.model.DVSModel` and is fed one sample at a time::

    learner = OnlineLearner(model)                  # noise level from model.meta["noise_sigma_px"]
    for q, pixels in stream:                         # q (n,), pixels (c', m', 2), NaN = not seen
        event = learner.observe(q, pixels)           # ChangeEvent when the model was changed, else None
        if event is not None:
            print(event.kind, event.cameras, event.features)
        model = learner.model                        # always the current model (``learner.version`` counts updates)

``pixels`` may have more cameras (c' > c) or more features (m' > m) than the model: the first c cameras and
m features are the model's, the extra ones are new (new markers must have higher ids than the model's).

What happens to each sample
---------------------------
0. **Screen** (:mod:`durablevs.online.screen`): sparse, non-persistent wrong detections are set to NaN first.
1. **Test** (:mod:`durablevs.online.detector`). The known part of the sample gives normalised squared residuals
   ``z_f = |uv_pred - uv_obs|^2 / sigma^2`` for each observed feature f, chi-square with 2 degrees of
   freedom under "nothing changed". The statistic drops the worst feature (one wrong corner detection
   cannot raise an alarm): ``S = sum z - max z``. By Renyi's representation of exponential order
   statistics, S is a weighted sum of independent exponentials (weights ``2 j / (j + 1)``, j = 1..N-1), whose
   tail is computed by the Lugannani-Rice saddle-point formula (``detector.trimmed_chi2_sf``). A sample alarms
   when its p-value is below alpha/2, or when Fisher's combination of the last ``window`` p-values (each clipped at
   alpha/2 so that one extreme sample does not alarm for ``window`` samples) is below alpha/2; by the union
   bound at most a fraction alpha of unchanged samples alarms. ``sigma`` is the learned noise level inflated
   by the model's own prediction error, ``sigma^2 (1 + p / N)`` (p parameters fitted to N residuals).
2. **Attribution** (:mod:`durablevs.online.hypotheses`), from the first alarm on ("suspect" state). On the
   samples since the alarm, every candidate module is re-fitted with everything else held as data, and scored
   by a BIC-like penalised cost ``J = robust cost / sigma^2 + ln(N) * (free parameters)``:

   =====================  ====================================  =================================
   hypothesis             free                                  reported as
   =====================  ====================================  =================================
   nothing changed        -                                     (alarm dismissed)
   camera k moved         T_cam_world[k] (6), or + K[k] (10)    ``camera-moved`` / ``camera-changed``
   hand camera k moved    T_cam_ee[k] (6), or + K[k] (10)       ``hand-camera-moved`` / ``hand-camera-changed``
   marker g moved         its 4 corners in p_ee (12)            ``features-moved``
   world marker g moved   its 4 corners in the world (12)       ``world-marker-moved``
   tool changed           one rigid transform of all p_ee (6)   ``tool-changed``
   kinematics changed     base pose (6) + DH table + d_n        ``kinematics-changed``
   =====================  ====================================  =================================

   The kinematic fit has a Gaussian prior tying it to the kinematics before the change (``kin_prior``), and
   counts the effective number of parameters the samples determine, ``tr(H (H + L)^-1)``, rather than all
   25. With fewer than ``kin_min_samples`` samples it is stood in for by "the end-effector is elsewhere" (one
   free pose per sample, 6 T parameters, which any kinematic change is a special case of), which can block a
   decision but not be chosen; a tool change needs as many samples (it differs from a kinematic change only
   in how the offset depends on the joints). A detection group (one marker in one camera) is anomalous when
   its chi-square(8) statistic has p < 0.01. While fewer than two are anomalous nothing is fitted (one wrong
   marker detection looks like anything), and the suspicion ends once that marker has been seen again,
   normal, by the same camera. Otherwise the best hypothesis is adopted when it beats every hypothesis of
   another module by ``margin`` (a Bayes factor of ``exp(margin / 2)``), explains at least two anomalous
   detections, and, for a camera, when another camera saw the end-effector in the same samples (otherwise
   "camera k moved" and "the end-effector is elsewhere" look alike). "Nothing changed" wins when the alarm
   was noise or outliers: the suspicion is dismissed and the outlying detections are marked invalid. After
   ``max_wait`` samples the best hypothesis that explains two anomalous detections is taken
   (``confident=False``), or an ``unexplained`` event reports that none does.
3. **Re-learning**. The adopted fit *is* the re-learned module; for the next ``refine_samples`` samples the
   module is refined again on all samples since the change (the others still held as data), so accuracy
   keeps improving. Samples from before the change lose what the change invalidated (the moved camera's
   observations, the moved marker's features, everything after a kinematic change) and keep the rest.
4. **Structure** (:mod:`durablevs.online.structural`). A new camera joins by PnP (OpenCV) of its pixels
   against the model's 3-D feature positions at the samples' joints (with nominal intrinsics,
   ``nominal_intrinsics``; without, by a DLT and ``decomposeProjectionMatrix``), then its pose and intrinsics
   are refined. New features are triangulated (``triangulatePoints``) from the two views of them, in the
   model's cameras at the model's end-effector poses, with the widest angle between the rays, then refined on
   every view.

Mounted rigs (``core.mounts``: wrist cameras ``H``, world-fixed markers ``W``): every fit, test and confidence
check follows the mounts; a wrist camera's change is "hand camera k moved" (its T_cam_ee re-learned), a world
marker's "world marker g moved" (its corners re-learned in the world frame), the tool moves only the features on
the end effector. A wrist camera alone needs two samples to tell a bumped mount from "the end-effector is
elsewhere" (one sample of either moves every pixel alike); a second camera that sees the end effector or the
table (a fixed camera seeing a world marker has constant pixels) decides in one.

The sample buffer is bounded (``capacity`` samples, oldest dropped first); ``buffer_dataset()`` returns its
valid content as a :class:`~durablevs.io.dataset.Dataset` (e.g. for a full ``dvs learn``). Models in the learned
gauge (``model.GAUGE``) are put back into that gauge after every update (world = base, last DH row zero,
|camera 0 centre| = 1); predictions are unchanged by that.

Servo loop hook: call ``observe(q, pixels)`` after each measurement and take ``learner.model`` (or compare
``learner.version``) before computing the next step. ``observe`` costs about a millisecond while nothing is
suspected and up to about a second while a change is being attributed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from scipy import stats

from durablevs.core.errors import DVSError
from durablevs.core.gauge import to_base_gauge
from durablevs.core.kernels import ModelArrays
from durablevs.core.model import GAUGE, GAUGE_HAND, DVSModel, Params
from durablevs.core.support import META_KEY as SUPPORT_KEY
from durablevs.core.support import model_support
from durablevs.io.dataset import Dataset
from durablevs.online.confidence import CONFIDENT_STD, hypothesis_std, module_pixel_std, prediction_joints, recheck
from durablevs.online.detector import (
    ResidualTest,
    SampleBuffer,
    TestResult,
    anomalous,
    group_statistics,
    normalised_residuals,
    rms_px,
    robust_cost,
)
from durablevs.online.events import ChangeEvent
from durablevs.online.hypotheses import (
    CameraMoved,
    Candidate,
    EndEffectorElsewhere,
    FeaturesMoved,
    FitSettings,
    Hypothesis,
    KinematicsChanged,
    candidates,
    gauge_length,
    mounts,
)
from durablevs.online.screen import DetectionScreen
from durablevs.online.structural import propose_camera, propose_features
from durablevs.solvers import RobustKernel

log = logging.getLogger(__name__)


def mounted_base_gauge(P: Params) -> Params:
    """A mounted model (``core.mounts``) back into the learned gauge: world = base (fixed cameras' T_cam_world and
    world features re-expressed in the base frame; hand cameras' T_cam_ee and end-effector features unchanged),
    and, unless a prismatic joint makes it metric, the unit length of ``hypotheses.gauge_length`` (camera 0's
    distance, or for a hand camera 0 the world features' centroid distance) scaled to 1."""
    hand, world = mounts(P)
    Tb = P.T_world_base.detach().numpy()
    Tc = P.T_cam_world.detach().numpy().copy()
    p = P.p_ee.detach().numpy().copy()
    Tc[~hand] = np.einsum("cij,jk->cik", Tc[~hand], Tb)
    Tb_inv = np.linalg.inv(Tb)
    p[world] = p[world] @ Tb_inv[:3, :3].T + Tb_inv[:3, 3]
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    out = dataclasses.replace(P, T_world_base=t(np.eye(4)), p_ee=t(p.copy()), T_cam_world=t(Tc.copy()))
    metric = bool(P.joint_types) and "P" in str(P.joint_types)
    if metric:
        return out
    s = 1.0 / gauge_length(out)
    dh = P.dh.detach().numpy().copy()
    dh[:, 1:3] *= s
    Tc[:, :3, 3] *= s
    return dataclasses.replace(out, dh=t(dh), p_ee=t(p * s), T_cam_world=t(Tc), joint_types=None)


@dataclass
class ActiveModule:
    """A re-learned module still being refined on every sample since ``t0``, until sample ``until``. For the
    kinematics the fit keeps its own frame (``P_fit``, the frame of the change) so that its prior stays
    anchored at the kinematics from before the change (``anchor``)."""

    hyp: Hypothesis
    t0: int
    until: int
    P_fit: Params | None = None
    anchor: Params | None = None
    event: ChangeEvent | None = None  # an update not confident yet: re-checked after each refinement


class OnlineLearner:
    """Change detection, attribution and module re-learning for a DVSModel, one sample at a time.

    Parameters
    ----------
    model : the learned model (not modified).
    alpha : at most this fraction of samples of an unchanged cell raise an alarm (default 1e-3: at most one
        in 1000); an alarm becomes a change only if a module explains it, so changes are rarer still.
    sigma_px : pixel noise sigma; default ``model.meta["noise_sigma_px"]``, inflated by the model's own
        prediction error (``sigma^2 (1 + p / N)`` from the training residual count in ``meta``).
    window : samples combined (Fisher) for small persistent changes.
    capacity : the sample buffer's size.
    refine_samples : after a change, the module keeps being refined for this many new samples.
    max_wait : an unresolved suspicion is decided (best hypothesis, ``confident=False``) after this many samples.
    kin_min_samples : samples needed before the kinematics (and tool) hypotheses can be chosen.
    margin : penalised-cost margin by which the best module must beat the others (2 ln Bayes factor).
    robust_scale : Huber scale of the fits, in units of sigma.
    nominal_intrinsics : (c', 4) nominal [fx, fy, cx, cy] of cameras that may be added (rows < c ignored),
        or a dict {camera index: (4,)}; without them a new camera is calibrated by a DLT.
    image_size : (c', 2) image sizes, used for the intrinsics prior of new cameras.
    history : an optional Dataset of samples from before (e.g. the training set), put in the buffer.
    kin_prior : (length, angle) sigmas of the Gaussian prior tying re-learned kinematics (base pose, DH table)
        to their values before the change; the length relative to camera 0's distance from the world origin
        (0.02: about 2.5 cm in a cell whose cameras are 1.2 m away), the angle in radians.
    marker_prior : weight of the square-marker prior on moved and new markers (as ``learn``; None: off).

    Progress messages go to the ``durablevs.online.learner`` logger (INFO).
    """

    def __init__(self, model: DVSModel, *, alpha: float = 1e-3, sigma_px: float | None = None, window: int = 5,
                 capacity: int = 500, refine_samples: int = 30, max_wait: int = 15, kin_min_samples: int = 3,
                 margin: float = 2 * math.log(100.0), robust_scale: float = 3.0, nominal_intrinsics=None,
                 image_size=None, history: Dataset | None = None, kin_prior: tuple[float, float] = (0.02, 0.02),
                 marker_prior: float | None = 400.0, screen: bool = True):
        if not isinstance(model, DVSModel):
            raise DVSError("online recalibration needs a durablevs structured model (kind 'dvs')")
        if not 0 < alpha < 1:
            raise DVSError(f"alpha must be in (0, 1), found {alpha}")
        if window < 1 or max_wait < 1 or kin_min_samples < 1 or refine_samples < 0:
            raise DVSError("window, max_wait and kin_min_samples must be >= 1 and refine_samples >= 0")
        self.P = model.params()
        self.gauge = model.gauge
        self.meta = dict(model.meta)
        self.support = model_support(model)  # the training joints' support, pooled with the samples seen
        self.image_size = None if model.image_size is None else np.asarray(model.image_size, float).copy()
        self.alpha = float(alpha)
        self.sigma = self._sigma(model, sigma_px)
        self.window = int(window)
        self.refine_samples = int(refine_samples)
        self.max_wait = int(max_wait)
        self.kin_min_samples = int(kin_min_samples)
        self.margin = float(margin)
        self.robust_scale = float(robust_scale)
        self.kin_prior = kin_prior
        self.marker_prior = marker_prior
        self.rk = RobustKernel("huber", self.robust_scale * self.sigma)
        self.fit_settings = FitSettings(self.sigma, self.rk, marker_prior, kin_prior)
        self.nominal_K = self._nominal(nominal_intrinsics)
        self.new_image_size = None if image_size is None else np.asarray(image_size, float)
        self.buffer = SampleBuffer(capacity)
        self.screen = DetectionScreen() if screen else None  # wrong detections out before the test
        self.t = 0
        self.version = 0
        self.events: list[ChangeEvent] = []
        self.tests: deque[TestResult] = deque(maxlen=100_000)
        self.alarms: list[int] = []
        self.residual_test = ResidualTest(self.alpha, self.window)
        self.suspect_t0: int | None = None  # first sample of the current suspicion
        self.suspect_alarm: int | None = None
        self.active: list[ActiveModule] = []
        self._warm: dict = {}  # hypothesis -> its fit at the previous attribution step
        self._model_cache: tuple[int, DVSModel] | None = None
        self._arrays: deque[tuple[Params, ModelArrays]] = deque(maxlen=8)  # the kernel's arrays of recent models
        if history is not None:
            if history.joints is None or history.pixels is None:
                raise DVSError("history needs 'joints' and 'pixels'")
            if history.joints.shape[1] != self.n:
                raise DVSError(f"history has {history.joints.shape[1]} joints, the model {self.n}")
            for i in range(history.T):
                self.buffer.append(i - history.T, history.joints[i], history.pixels[i])

    # -- sizes and the current model -------------------------------------------------------------
    n = property(lambda self: self.P.dh.shape[0])
    m = property(lambda self: self.P.p_ee.shape[0])
    c = property(lambda self: self.P.K.shape[0])

    @property
    def state(self) -> str:
        """"suspect" while an alarm is being attributed, "active" while a re-learned module is refined."""
        return "suspect" if self.suspect_t0 is not None else ("active" if self.active else "normal")

    @property
    def model(self) -> DVSModel:
        if self._model_cache is None or self._model_cache[0] != self.version:
            meta = dict(self.meta)
            meta["online_events"] = [e.to_dict() for e in self.events]
            if self.support is not None:
                seen = [e.q for e in self.buffer.entries if e.t >= 0]
                meta[SUPPORT_KEY] = (self.support.merged(np.array(seen)) if seen else self.support).to_dict()
            model = DVSModel.from_params(self.P, gauge=self.gauge, image_size=self.image_size, meta=meta)
            self._model_cache = (self.version, model)
        return self._model_cache[1]

    @staticmethod
    def _sigma(model: DVSModel, sigma_px) -> float:
        if sigma_px is not None:
            if not sigma_px > 0:
                raise DVSError(f"sigma_px must be > 0, found {sigma_px}")
            return float(sigma_px)
        s = model.meta.get("noise_sigma_px")
        if s is None or not float(s) > 0:
            raise DVSError("the model has no learned noise level (meta 'noise_sigma_px'); pass the pixel noise "
                           "sigma explicitly (sigma_px=..., or --sigma on the command line)")
        count = (model.meta.get("train_error") or {}).get("count")
        infl = 1.0
        if count:  # held-out residuals also carry the model's prediction error: leverage p / N on average
            p_eff = model.num_parameters() - 13
            infl = 1.0 + max(p_eff, 0) / max(2.0 * float(count), 1.0)
        return float(s) * math.sqrt(infl)

    def _nominal(self, K) -> dict:
        if K is None:
            return {}
        if isinstance(K, dict):
            return {int(k): np.asarray(v, float).reshape(4) for k, v in K.items()}
        K = np.asarray(K, float)
        if K.ndim != 2 or K.shape[1] != 4:
            raise DVSError(f"nominal_intrinsics must have shape (c, 4), found {K.shape}")
        return {k: K[k] for k in range(K.shape[0])}

    # -- the public step --------------------------------------------------------------------------
    def observe(self, q, pixels) -> ChangeEvent | None:
        """Feed one sample: q (n,) joints, pixels (c', m', 2) with NaN where a feature is not seen,
        c' >= c, m' >= m. Returns a ChangeEvent when the model was changed by this sample, else None."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        px = np.asarray(pixels, dtype=np.float64)
        if q.shape[0] != self.n:
            raise DVSError(f"joints must have shape ({self.n},) for this model, found {q.shape}")
        if not np.isfinite(q).all():
            raise DVSError("joints must be finite")
        if px.ndim != 3 or px.shape[2] != 2 or px.shape[0] < self.c or px.shape[1] < self.m:
            raise DVSError(f"pixels must have shape (c', m', 2) with c' >= {self.c} cameras and m' >= {self.m} "
                           f"features (the model's come first), found {px.shape}")
        if np.isinf(px).any():
            raise DVSError("pixels must be finite or NaN (not observed)")
        px = px.copy()
        px[np.isnan(px).any(-1)] = np.nan
        if self.screen is not None:  # online.screen: sparse, non-persistent outliers of consistent cameras
            px[:self.c, :self.m][self.screen(self._z(self.P, q[None], px[None, :self.c, :self.m])[0])] = np.nan
        t = self.t
        self.t += 1
        self.buffer.append(t, q, px)
        event = None
        if px.shape[0] > self.c or px.shape[1] > self.m:
            event = self._structural(t) or event
        if self.suspect_t0 is None and self.active:
            # a module re-learned from few samples is still imprecise where it has not seen samples: refine it
            # on this sample too before calling the sample an alarm; no window test while it converges
            saved = (self.P, self.version)
            test = self._test(t, q, px, record=False)
            self._refine(t)
            if test.alarm:
                test = self._test(t, q, px, record=False)
                if test.alarm:  # not the module's imprecision: a new change; undo this refinement, attribute it
                    self.P, self.version = saved
                    self.active = []
        else:
            test = self._test(t, q, px)
        if test.alarm:
            self.alarms.append(t)
        self.tests.append(test)
        if self.suspect_t0 is None and test.alarm:
            self._start_suspect(t)
        if self.suspect_t0 is not None:
            event = self._attribute(t, last_alarm=test.alarm) or event
        return event

    def finalize(self) -> ChangeEvent | None:
        """Decide a pending suspicion now (end of a batch); returns the event, if any."""
        if self.suspect_t0 is None:
            return None
        return self._attribute(self.t - 1, last_alarm=False, force=True)

    def buffer_dataset(self) -> Dataset:
        """The buffer's valid samples as a Dataset (pixels (T, c, m, 2) of the current model's size)."""
        if not len(self.buffer):
            raise DVSError("the buffer is empty")
        q, px = SampleBuffer.stack(list(self.buffer.entries), self.c, self.m)
        return Dataset(q, px, None if self.image_size is None else self.image_size.copy(),
                       None, None, {})

    # -- 1. test ------------------------------------------------------------------------------------
    def _prepared(self, P: Params) -> ModelArrays:
        """The numpy kernel's arrays of the model P (the current ``self.P`` or a hypothesis's fit), prepared once
        per Params object: the learner never modifies a Params in place, it swaps in a new one."""
        for P_, A in self._arrays:
            if P_ is P:
                return A
        A = ModelArrays.from_params(P)
        self._arrays.append((P, A))
        return A

    def _z(self, P: Params, q: np.ndarray, px: np.ndarray) -> np.ndarray:
        return normalised_residuals(self._prepared(P), q, px, self.sigma)

    def _cost(self, z: np.ndarray) -> float:
        return robust_cost(z, self.robust_scale)

    def _rms(self, z: np.ndarray) -> float:
        return rms_px(z, self.sigma)

    def _test(self, t, q, px, record=True) -> TestResult:
        z = self._z(self.P, q[None], px[None, :self.c, :self.m])[0]
        return self.residual_test(t, z, record)

    # -- 2. attribution -----------------------------------------------------------------------------
    def _start_suspect(self, t: int) -> None:
        t0 = t
        recent = [r for r in list(self.tests)[-self.window:] if r.t < t]
        if self.tests and self.tests[-1].p_window < self.alpha / 2 and self.tests[-1].p_value >= self.alpha / 2:
            early = [r.t for r in recent if r.p_value < 0.1]  # a window alarm: the change began earlier
            if early:
                t0 = min(early)
        self.suspect_t0, self.suspect_alarm = t0, t
        self._warm = {}
        log.info(f"t={t}: alarm (p={self.tests[-1].p_value:.2g}, window p={self.tests[-1].p_window:.2g}); "
                 "attributing")

    def _attribute(self, t: int, last_alarm: bool, force: bool = False) -> ChangeEvent | None:
        assert self.suspect_t0 is not None and self.suspect_alarm is not None, "called only while suspecting"
        entries = self.buffer.since(self.suspect_t0)
        T = len(entries)
        q, px = SampleBuffer.stack(entries, self.c, self.m)
        obs = np.isfinite(px).all(-1)
        if not obs.any():
            if force or T >= self.max_wait:
                self._dismiss(entries)
            return None
        z0 = self._z(self.P, q, px)
        zs0, cnt = group_statistics(z0)
        anom0 = anomalous(zs0, cnt)
        if anom0.sum() < 2:
            # one anomalous detection is no evidence of a change (a wrong detection looks the same): no fits;
            # it is refuted once the same marker is seen again, normal, by the same camera
            ta, ia, ga = np.nonzero(anom0)
            normal = (cnt > 0) & ~anom0
            refuted = all(normal[t_ + 1:, i_, g_].any() for t_, i_, g_ in zip(ta, ia, ga))
            if force or T >= self.max_wait or (T >= 2 and not last_alarm and refuted):
                self._dismiss(entries, z0)
            return None
        cost0 = self._cost(z0)
        lam = math.log(max(2.0 * obs.sum(), 2.0))
        hyps = candidates(obs, anom0.any(0), T, self.kin_min_samples, self.P.dist_models,  # type: ignore[arg-type]
                          self.P.camera_mount, self.P.feature_mount)
        for h in hyps:
            h.fit = self._fit_best(h.hyp, q, px)
            zh = h.fit.z if h.fit.z is not None else self._z(h.fit.P, q, px)
            h.cost = self._cost(zh)
            h.J = h.cost + lam * h.fit.p
            zsh, _ = group_statistics(zh)
            h.evidence = int((anom0 & ~anomalous(zsh, cnt)).sum())
        scores = {"nothing changed": cost0, **{h.hyp.name: h.J for h in hyps}}
        best = min(hyps, key=lambda h: h.J)
        if cost0 <= best.J:  # nothing changed explains it best
            if (T >= 2 and not last_alarm) or force or T >= self.max_wait:
                self._dismiss(entries, z0)
            return None
        others = [h.J for h in hyps if h.hyp.group != best.hyp.group] + [cost0]
        gap = min(others) - best.J
        decisive = gap >= self.margin and best.decidable and best.ok and best.evidence >= 2
        if decisive:
            return self._adopt(best, entries, t, q, px, True, scores)
        if force or T >= self.max_wait:
            cands = [h for h in hyps if h.decidable and h.evidence >= 2 and h.J < cost0 - self.margin]
            if cands:
                return self._adopt(min(cands, key=lambda h: h.J), entries, t, q, px, False, scores)
            if anom0.sum() >= 2:
                ev = ChangeEvent(t, "unexplained", None, detected_at=self.suspect_alarm, samples_used=T,
                                 residual_before_px=self._rms(z0), residual_after_px=self._rms(z0),
                                 confident=False, scores=scores)
                self.events.append(ev)
                log.info(f"t={t}: alarms that no single module explains; model kept")
                self.suspect_t0 = None
                self.residual_test.reset()
                return ev
            self._dismiss(entries, z0)
        return None

    def _dismiss(self, entries, z0=None) -> None:
        """Nothing changed: mark the outlying detections of the suspect samples invalid, back to normal."""
        if z0 is not None:
            bad = z0 > stats.chi2.isf(1e-3, 2)
            for e, b in zip(entries, bad):
                cc, mm = b.shape
                e.px[:cc, :mm][b[:e.px.shape[0], :e.px.shape[1]]] = np.nan
        log.info(f"t={self.t - 1}: alarm dismissed (nothing changed)")
        self.suspect_t0 = None
        self.residual_test.reset()

    def _adopt(self, h: Candidate, entries, t, q, px, confident, scores) -> ChangeEvent:
        hyp = h.hyp
        assert h.fit is not None, "_attribute fits every candidate"
        assert self.suspect_t0 is not None and self.suspect_alarm is not None, "called only while suspecting"
        z0 = self._z(self.P, q, px)
        P_old = self.P
        P_new = self._regauge(h.fit.P)
        z1 = self._z(P_new, q, px)
        std = self._hyp_std(hyp, P_new, q, px)
        weak = std > CONFIDENT_STD * self.sigma  # not determined by its samples (NaN, kinematics: the margin decides)
        t0 = self.suspect_t0
        cams, feats = hyp.cameras(), hyp.features(self.m)
        hyp.invalidate(self.buffer, t0)  # what the change invalidated in the older samples
        self.P = P_new
        self.version += 1
        ev = ChangeEvent(t, hyp.kind, hyp.module, cams, feats, self.suspect_alarm, len(entries), self._rms(z0),
                         self._rms(z1), confident and not weak, {k: float(v) for k, v in scores.items()}, std,
                         t if confident and not weak else -1)
        self.events.append(ev)
        log.info(f"t={t}: {hyp.kind} {cams or ''}{feats if isinstance(hyp, FeaturesMoved) else ''} re-learned from "
                 f"{len(entries)} samples: residual {ev.residual_before_px:.2f} -> {ev.residual_after_px:.2f} px")
        self.suspect_t0 = None
        self.residual_test.reset()
        self._warm = {}
        act = ActiveModule(hyp, t0, t + self.refine_samples, event=ev if confident and weak else None)
        if isinstance(hyp, KinematicsChanged):
            act.P_fit, act.anchor = h.fit.P, P_old
        self.active = [a for a in self.active if a.hyp != hyp] + [act]
        return ev

    # -- 3. re-learning -----------------------------------------------------------------------------
    def _refine(self, t: int) -> None:
        keep = []
        for a in self.active:
            entries = self.buffer.since(a.t0)
            if entries:
                q, px = SampleBuffer.stack(entries, self.c, self.m)
                same_shape = a.P_fit is not None and a.P_fit.K.shape == self.P.K.shape \
                    and a.P_fit.p_ee.shape == self.P.p_ee.shape
                if same_shape:
                    assert a.P_fit is not None  # same_shape checked it
                    a.P_fit = a.hyp.fit(self.fit_settings, a.P_fit, q, px, max_iter=10, anchor=a.anchor).P
                    self.P = self._regauge(a.P_fit)
                else:
                    a.P_fit = None
                    self.P = self._regauge(a.hyp.fit(self.fit_settings, self.P, q, px, max_iter=10).P)
                self.version += 1
                if a.event is not None:  # an update not confident yet: determined now?
                    a.hyp, done = recheck(a.event, a.hyp, t, self._hyp_std(a.hyp, self.P, q, px), self.sigma)
                    a.event = None if done else a.event
            if t < a.until:
                keep.append(a)
        self.active = keep

    def _regauge(self, P: Params) -> Params:
        """Back into the learned gauge (world = base, last DH row zero, |camera 0 centre| = 1; with a hand camera
        0, ``GAUGE_HAND``: the world features' centroid at distance 1)."""
        if self.gauge not in (GAUGE, GAUGE_HAND):
            return P
        dh = P.dh.detach().numpy().copy()
        p_ee = P.p_ee.detach().numpy().copy()
        Tc = P.T_cam_world.detach().numpy().copy()
        hand, world = mounts(P)
        n = dh.shape[0]
        if abs(dh[n - 1, 1]) > 0 and not dh[n - 1, [0, 2, 3]].any():
            # Rz(q_n) Tz(d_n) p = Rz(q_n) (p + d_n e_z): a slide along the last axis belongs to the structure
            # (the end-effector features; a hand camera's T_cam_ee takes Tz(-d_n))
            p_ee[~world, 2] += dh[n - 1, 1]
            Tc[hand, :3, 3] -= dh[n - 1, 1] * Tc[hand, :3, 2]
            dh[n - 1, 1] = 0.0
        if not hand.any() and not world.any():
            return to_base_gauge(P.T_world_base.numpy(), dh, p_ee, P.K.numpy(), Tc, P.joint_types, P.dist,
                                 P.dist_models)
        return mounted_base_gauge(dataclasses.replace(P, dh=torch.as_tensor(dh), p_ee=torch.as_tensor(p_ee),
                                                      T_cam_world=torch.as_tensor(Tc)))

    def _fit_best(self, hyp: Hypothesis, q, px):
        """Fit hyp once, from the start that explains the samples best: the current model, the warm start of the
        previous step, or the hypothesis's own starts (a PnP for a camera)."""
        starts = [self.P]
        if hyp in self._warm:
            starts.append(self._warm[hyp])
        starts += hyp.starts(self.P, q, px)
        if len(starts) > 1:
            starts = [min(starts, key=lambda P: self._cost(self._z(P, q, px)))]
        fit = hyp.fit(self.fit_settings, self.P, q, px, start=starts[0], max_iter=20,
                      effective_dof=isinstance(hyp, KinematicsChanged))
        if not isinstance(hyp, EndEffectorElsewhere):  # a model, worth starting from next time
            self._warm[hyp] = fit.P
        return fit

    # -- 4. structure: new cameras and new features --------------------------------------------------
    def _structural(self, t: int) -> ChangeEvent | None:
        ev = None
        c0, m0 = self.c, self.m
        c_seen = max(e.px.shape[0] for e in self.buffer.entries)
        while self.c < c_seen:
            e = self._register_camera(t, self.c)
            if e is None:
                break
            ev = e
        m_seen = max(e.px.shape[1] for e in self.buffer.entries)
        if self.m < m_seen:
            ev = self._add_features(t, m_seen) or ev
        if (self.c, self.m) != (c0, m0):
            self._warm = {}  # warm starts of a pending attribution have the old shapes
        return ev

    def _register_camera(self, t: int, k: int) -> ChangeEvent | None:
        K0 = self.nominal_K.get(k)
        prop = propose_camera(self.P, list(self.buffer.entries), k, K0, self.new_image_size)
        if prop is None:
            return None
        q, px = prop.q, prop.px
        hyp = CameraMoved(k, True, added=True, K_prior=prop.K_prior)
        z_init = self._z(prop.P, q, px)
        P_ref = hyp.fit(self.fit_settings, prop.P, q, px, max_iter=50).P
        std = self._hyp_std(hyp, P_ref, q, px)
        if std > CONFIDENT_STD * self.sigma and prop.K_prior is not None:
            # the views do not determine the intrinsics: hold them at the prior (nominal) until they do
            hyp = CameraMoved(k, False, added=True, K_prior=prop.K_prior)
            P_ref = hyp.fit(self.fit_settings, prop.P, q, px, max_iter=50).P
            std = self._hyp_std(hyp, P_ref, q, px)
        confident = std <= CONFIDENT_STD * self.sigma
        z = self._z(P_ref, q, px)[:, k]
        if not np.isfinite(z).any() or self._rms(z) > 3 * self.sigma:
            return None  # PnP found no consistent pose yet: wait for more samples
        self.P = self._regauge(P_ref)
        self.version += 1
        if self.image_size is not None:
            size = (self.new_image_size[k] if self.new_image_size is not None and k < len(self.new_image_size)
                    else 2 * self.P.K[k, 2:].numpy() + 1)
            self.image_size = np.concatenate([self.image_size, np.asarray(size, float)[None]])
        if K0 is not None:
            self.nominal_K[k] = K0
        ev = ChangeEvent(t, "camera-added", "camera", [k], [], t, len(prop.entries), self._rms(z_init[:, k]),
                         self._rms(z), confident, {}, pixel_std_px=std, confident_at=t if confident else -1)
        self.events.append(ev)
        held = "" if hyp.with_K else ", intrinsics held at nominal"
        log.info(f"t={t}: camera {k} added ({prop.method} against {prop.points} model points), "
                 f"residual {ev.residual_after_px:.2f} px, predicted pixel std {std:.2g} px"
                 f"{'' if confident else f' (not determined yet{held})'}")
        t0 = min(e.t for e in prop.entries)
        self.active.append(ActiveModule(hyp, t0, t + self.refine_samples, None, None, None if confident else ev))
        return ev

    def _add_features(self, t: int, m_new: int) -> ChangeEvent | None:
        prop = propose_features(self.P, list(self.buffer.entries), m_new)
        if prop is None:
            return None
        q, px = prop.q, prop.px
        idx = tuple(range(self.m, m_new))
        hyp = FeaturesMoved(idx)
        P_ref = hyp.fit(self.fit_settings, prop.P, q, px, max_iter=50).P
        z = self._z(P_ref, q, px)[:, :, self.m:]
        if not np.isfinite(z).any() or self._rms(z) > 3 * self.sigma:
            return None
        z_init = self._z(prop.P, q, px)[:, :, self.m:]
        std = self._hyp_std(hyp, P_ref, q, px)
        confident = std <= CONFIDENT_STD * self.sigma
        self.P = self._regauge(P_ref)
        self.version += 1
        ev = ChangeEvent(t, "features-added", "features", [], list(idx), t, len(prop.entries), self._rms(z_init),
                         self._rms(z), confident, {}, pixel_std_px=std, confident_at=t if confident else -1)
        self.events.append(ev)
        log.info(f"t={t}: features {idx[0]}..{idx[-1]} added by triangulation, residual {ev.residual_after_px:.2f} px, "
                 f"predicted pixel std {std:.2g} px{'' if confident else ' (not determined yet)'}")
        t0 = min(e.t for e in prop.entries)
        self.active = self.active + [ActiveModule(hyp, t0, t + self.refine_samples, event=None if confident else ev)]
        return ev

    def _hyp_std(self, hyp: Hypothesis, P: Params, q, px) -> float:
        """hyp's module's predicted pixel std in P fitted on q, px (``online.confidence``; NaN: no such module)."""
        q_pred, K_k = prediction_joints(self.buffer.entries, self.support), P.K[getattr(hyp, "k", 0)].numpy()
        return hypothesis_std(hyp, K_k, partial(module_pixel_std, P, q, px, q_pred, self.sigma))
