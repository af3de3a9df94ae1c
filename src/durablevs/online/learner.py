"""Online recalibration: detect a change in the cell, say which module changed, re-learn only that module.

Index letters: T samples, n joints, m features, c cameras, G detection groups (markers; 4 features each).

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
1. **Test** (``_test``). The known part of the sample gives normalised squared residuals
   ``z_f = |uv_pred - uv_obs|^2 / sigma^2`` for each observed feature f, chi-square with 2 degrees of
   freedom under "nothing changed". The statistic drops the worst feature (one wrong corner detection
   cannot raise an alarm): ``S = sum z - max z``. By Renyi's representation of exponential order
   statistics, S is a weighted sum of independent exponentials (weights ``2 j / (j + 1)``, j = 1..N-1), whose
   tail is computed by the Lugannani-Rice saddle-point formula (:func:`trimmed_chi2_sf`). A sample alarms when
   its p-value is below alpha/2, or when Fisher's combination of the last ``window`` p-values (each clipped at
   alpha/2 so that one extreme sample does not alarm for ``window`` samples) is below alpha/2; by the union
   bound at most a fraction alpha of unchanged samples alarms. ``sigma`` is the learned noise level inflated
   by the model's own prediction error, ``sigma^2 (1 + p / N)`` (p parameters fitted to N residuals).
2. **Attribution** (``_attribute``), from the first alarm on ("suspect" state). On the samples since the
   alarm, every candidate module is re-fitted with everything else held as data, and scored by a BIC-like
   penalised cost ``J = robust cost / sigma^2 + ln(N) * (free parameters)``:

   =====================  ====================================  =================================
   hypothesis             free                                  reported as
   =====================  ====================================  =================================
   nothing changed        -                                     (alarm dismissed)
   camera k moved         T_cam_world[k] (6), or + K[k] (10)    ``camera-moved`` / ``camera-changed``
   marker g moved         its 4 corners in p_ee (12)            ``features-moved``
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
4. **Structure** (``_structural``). A new camera joins by PnP (OpenCV) of its pixels against the model's 3-D
   feature positions at the samples' joints (with nominal intrinsics, ``nominal_intrinsics``; without, by a
   DLT and ``decomposeProjectionMatrix``), then its pose and intrinsics are refined. New features are
   triangulated (``triangulatePoints``) from the two views of them, in the model's cameras at the model's
   end-effector poses, with the widest angle between the rays, then refined on every view.

The sample buffer is bounded (``capacity`` samples, oldest dropped first); ``buffer_dataset()`` returns its
valid content as a :class:`~durablevs.io.dataset.Dataset` (e.g. for a full ``dvs learn``). Models in the learned
gauge (``model.GAUGE``) are put back into that gauge after every update (world = base, last DH row zero,
|camera 0 centre| = 1); predictions are unchanged by that.

Servo loop hook: call ``observe(q, pixels)`` after each measurement and take ``learner.model`` (or compare
``learner.version``) before computing the next step. ``observe`` costs about a millisecond while nothing is
suspected and up to about a second while a change is being attributed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy import optimize, stats

from durablevs.io.dataset import Dataset
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T, transform_points
from durablevs.vision.pnp import pnp
from durablevs.vision.triangulation import in_front, normalise, triangulate_pair
from durablevs.learning.learn import dh_free_mask, pixel_residual, square_marker_residual, to_base_gauge
from durablevs.core.model import GAUGE, DVSModel, Params, cameras, fk, predict, structure
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt

Tensor = torch.Tensor
BIG_Z = 1e6  # normalised squared residual of an observed feature that the model puts behind its camera


# ---------------------------------------------------------------------------------------------------
# the test statistic


def trimmed_chi2_sf(x: float, N: int) -> float:
    """P(S > x) for S = the sum of the N-1 smallest of N iid chi-square(2) variables (the largest dropped).

    Renyi: the order statistics of iid exponentials are cumulative sums of independent exponentials, so
    S = sum_j w_j E_j with E_j ~ Exp(1), w_j = 2 j / (j + 1), j = 1..N-1. The tail uses the Lugannani-Rice
    saddle-point approximation (Butler, "Saddlepoint approximations with applications", 2007, eq. 1.21),
    accurate to a few per cent of the p-value far into the tail.
    """
    if N < 2 or not x > 0:
        return 1.0
    if not math.isfinite(x):
        return 0.0
    j = np.arange(1, N, dtype=np.float64)
    w = 2.0 * j / (j + 1.0)
    mean, var = float(w.sum()), float((w * w).sum())
    if abs(x - mean) < 1e-4 * math.sqrt(var):
        return float(stats.norm.sf((x - mean) / math.sqrt(var)))

    def K(s):
        return float(-np.log1p(-s * w).sum())

    def K1(s):
        return float((w / (1.0 - s * w)).sum())

    smax = 1.0 / float(w.max())
    if x > mean:
        lo, hi = 0.0, smax * (1.0 - 1e-13)
        if K1(hi) < x:  # beyond double precision: the tail is exp(-x / w_max) to leading order
            return 0.0
    else:
        lo, hi = -1.0, 0.0
        while K1(lo) > x:
            lo *= 2.0
    s = optimize.brentq(lambda s: K1(s) - x, lo, hi, xtol=1e-15, rtol=1e-14, maxiter=200)
    K2 = float((w * w / (1.0 - s * w) ** 2).sum())
    r2 = 2.0 * (s * x - K(s))
    r = math.copysign(math.sqrt(max(r2, 0.0)), s)
    u = s * math.sqrt(K2)
    if abs(r) < 1e-7 or abs(u) < 1e-7:
        return float(stats.norm.sf((x - mean) / math.sqrt(var)))
    p = stats.norm.sf(r) + stats.norm.pdf(r) * (1.0 / u - 1.0 / r)
    return float(min(max(p, 0.0), 1.0))


@dataclass
class TestResult:
    """One sample's test. ``p_value``: of the trimmed statistic; ``p_window``: Fisher over the window."""

    t: int
    statistic: float
    n_features: int
    p_value: float
    p_window: float
    alarm: bool


# ---------------------------------------------------------------------------------------------------
# events and the buffer


@dataclass
class ChangeEvent:
    """A change of the model. ``t``: index (0-based count of ``observe`` calls) of the sample that produced it.

    kind: camera-moved | camera-changed (pose + intrinsics) | features-moved | tool-changed |
    kinematics-changed | camera-added | features-added | unexplained (alarms that no module explains; the
    model is kept). module: camera | features | kinematics | None. ``detected_at``: the first alarm of this
    episode. ``residual_*_px``: RMS pixel residual over the ``samples_used`` samples, old and new model.
    ``scores``: penalised cost J of every hypothesis at the decision (lower is better).
    """

    t: int
    kind: str
    module: str | None
    cameras: list = field(default_factory=list)
    features: list = field(default_factory=list)
    detected_at: int = -1
    samples_used: int = 0
    residual_before_px: float = float("nan")
    residual_after_px: float = float("nan")
    confident: bool = True
    scores: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Entry:
    t: int
    q: np.ndarray  # (n,)
    px: np.ndarray  # (c_t, m_t, 2), NaN where unobserved or invalidated


class SampleBuffer:
    """The last ``capacity`` samples; each keeps its own (c_t, m_t) shape. Invalid observations are NaN."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise DVSError(f"buffer capacity must be >= 1, found {capacity}")
        self.capacity = int(capacity)
        self.entries: deque[_Entry] = deque(maxlen=self.capacity)

    def __len__(self) -> int:
        return len(self.entries)

    def append(self, t: int, q: np.ndarray, px: np.ndarray) -> None:
        self.entries.append(_Entry(t, q.copy(), px.copy()))

    def since(self, t0: int) -> list:
        return [e for e in self.entries if e.t >= t0]

    def invalidate_before(self, t0: int, cameras=None, features=None) -> None:
        """NaN out observations of samples older than t0: of the given cameras (all features), of the given
        features (all cameras), or everything (both None: the sample is dropped)."""
        keep = deque(maxlen=self.capacity)
        for e in self.entries:
            if e.t < t0:
                if cameras is None and features is None:
                    continue
                if cameras is not None:
                    e.px[[k for k in cameras if k < e.px.shape[0]]] = np.nan
                if features is not None:
                    e.px[:, [j for j in features if j < e.px.shape[1]]] = np.nan
            keep.append(e)
        self.entries = keep

    @staticmethod
    def stack(entries: list, c: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """-> q (T, n), px (T, c, m, 2) cut or NaN-padded to c cameras and m features."""
        T = len(entries)
        n = entries[0].q.shape[0] if T else 0
        q = np.zeros((T, n))
        px = np.full((T, c, m, 2), np.nan)
        for i, e in enumerate(entries):
            q[i] = e.q
            cc, mm = min(c, e.px.shape[0]), min(m, e.px.shape[1])
            px[i, :cc, :mm] = e.px[:cc, :mm]
        return q, px


@dataclass
class _Hyp:
    name: str
    module: tuple  # ("camera", k) | ("features", g) | ("tool",) | ("kinematics",)
    spec: tuple
    P: Params
    p: int
    cost: float
    decidable: bool
    evidence: int = 0
    J: float = 0.0
    ok: bool = True  # extra condition (a camera needs another camera's view)


@dataclass
class _Active:
    """A re-learned module still being refined. For kinematics the fit keeps its own frame (``P_fit``, the
    frame of the change) so that its prior stays anchored at the kinematics from before the change."""

    spec: tuple
    t0: int
    until: int
    P_fit: Params | None = None
    anchor: Params | None = None


# ---------------------------------------------------------------------------------------------------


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
    log : optional callable(str) for progress messages.
    """

    def __init__(self, model: DVSModel, *, alpha: float = 1e-3, sigma_px: float | None = None, window: int = 5,
                 capacity: int = 500, refine_samples: int = 30, max_wait: int = 15, kin_min_samples: int = 3,
                 margin: float = 2 * math.log(100.0), robust_scale: float = 3.0, nominal_intrinsics=None,
                 image_size=None, history: Dataset | None = None, kin_prior: tuple[float, float] = (0.02, 0.02),
                 marker_prior: float | None = 400.0, log: Callable[[str], None] | None = None):
        if not isinstance(model, DVSModel):
            raise DVSError("online recalibration needs a durablevs structured model (kind 'dvs')")
        if not 0 < alpha < 1:
            raise DVSError(f"alpha must be in (0, 1), found {alpha}")
        if window < 1 or max_wait < 1 or kin_min_samples < 1 or refine_samples < 0:
            raise DVSError("window, max_wait and kin_min_samples must be >= 1 and refine_samples >= 0")
        self.P = model.params()
        self.gauge = model.gauge
        self.meta = dict(model.meta)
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
        self.nominal_K = self._nominal(nominal_intrinsics)
        self.new_image_size = None if image_size is None else np.asarray(image_size, float)
        self.log = log or (lambda s: None)
        self.buffer = SampleBuffer(capacity)
        self.t = 0
        self.version = 0
        self.events: list[ChangeEvent] = []
        self.tests: deque[TestResult] = deque(maxlen=100_000)
        self.alarms: list[int] = []
        self._u = deque(maxlen=self.window)  # Fisher terms -2 ln p of the last samples
        self.suspect_t0: int | None = None  # first sample of the current suspicion
        self.suspect_alarm: int | None = None
        self.active: list[_Active] = []
        self._warm: dict = {}
        self._K_prior: dict = {}
        self._model_cache: tuple[int, DVSModel] | None = None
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
            self._model_cache = (self.version, DVSModel.from_params(self.P, gauge=self.gauge, image_size=self.image_size,
                                                                    meta=meta))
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
    def _z(self, P: Params, q: np.ndarray, px: np.ndarray) -> np.ndarray:
        """q (T, n), px (T, c, m, 2) -> z (T, c, m) normalised squared residuals, NaN where unobserved."""
        with torch.no_grad():
            uv, front, _ = predict(torch.as_tensor(q), *P.astuple())
        uv, front = uv.numpy(), front.numpy()
        z = ((uv - px) ** 2).sum(-1) / self.sigma ** 2
        z = np.where(front, z, BIG_Z)
        z[~np.isfinite(px).all(-1)] = np.nan
        return z

    def _robust_cost(self, z: np.ndarray) -> float:
        """Huber cost / sigma^2 of normalised squared residuals (NaN ignored)."""
        z = z[np.isfinite(z)]
        s = self.robust_scale
        return float(np.where(z <= s * s, z, 2 * s * np.sqrt(z) - s * s).sum())

    def _test(self, t, q, px, record=True) -> TestResult:
        z = self._z(self.P, q[None], px[None, :self.c, :self.m])[0]
        z = z[np.isfinite(z)]
        N = int(z.size)
        if N < 2:
            return TestResult(t, 0.0, N, 1.0, 1.0, False)
        S = float(z.sum() - z.max())
        p = trimmed_chi2_sf(S, N)
        a2 = self.alpha / 2
        u = -2.0 * math.log(max(p, a2))
        terms = list(self._u) + [u]
        terms = terms[-self.window:]
        pw = float(stats.chi2.sf(sum(terms), 2 * len(terms))) if len(terms) == self.window else 1.0
        if record:
            self._u.append(u)
        return TestResult(t, S, N, p, pw, bool(p < a2 or pw < a2))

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
        self.log(f"t={t}: alarm (p={self.tests[-1].p_value:.2g}, window p={self.tests[-1].p_window:.2g}); "
                 "attributing")

    def _groups(self, m: int) -> np.ndarray:
        gs = 4 if m % 4 == 0 else 1
        return np.arange(m) // gs

    def _group_z(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """z (T, c, m) -> per detection group: summed z (T, c, G) and observed count (T, c, G)."""
        g = self._groups(z.shape[2])
        G = int(g.max()) + 1
        zs = np.zeros(z.shape[:2] + (G,))
        cnt = np.zeros(z.shape[:2] + (G,), int)
        fin = np.isfinite(z)
        for k in range(G):
            sel = g == k
            zs[..., k] = np.where(fin[..., sel], z[..., sel], 0.0).sum(-1)
            cnt[..., k] = fin[..., sel].sum(-1)
        return zs, cnt

    def _anomalous(self, zs, cnt, level=1e-2) -> np.ndarray:
        thr = np.where(cnt > 0, stats.chi2.isf(level, 2 * np.maximum(cnt, 1)), np.inf)
        return zs > thr

    def _hypotheses(self, q, px, T, anom) -> list:
        """Candidate re-fits. anom (c, G): detection groups anomalous in some sample; a camera or a marker with
        no anomalous detection cannot explain anything and is not fitted."""
        c, m = self.c, self.m
        obs = np.isfinite(px).all(-1)
        hyps = []
        for k in range(c):
            if not obs[:, k].any() or not anom[k].any():
                continue
            for with_K in (False, True):
                P, p = self._fit_best(("camera", k, with_K), q, px)
                hyps.append(_Hyp(f"camera {k} {'pose+intrinsics' if with_K else 'pose'}", ("camera", k),
                                 ("camera", k, with_K), P, p, 0.0, True,
                                 ok=(c == 1 or int(obs[:, [i for i in range(c) if i != k]].sum()) >= 4)))
        grp = self._groups(m)
        for g in range(int(grp.max()) + 1):
            idx = np.flatnonzero(grp == g)
            if not obs[:, :, idx].any() or not anom[:, g].any():
                continue
            P, p = self._fit_best(("features", tuple(int(i) for i in idx)), q, px)
            hyps.append(_Hyp(f"marker {g}", ("features", g), ("features", tuple(int(i) for i in idx)), P, p, 0.0, True))
        enough = T >= self.kin_min_samples
        P, p = self._fit_best(("tool",), q, px)
        hyps.append(_Hyp("tool", ("tool",), ("tool",), P, p, 0.0, enough))
        if enough:
            P, p = self._fit_best(("kinematics",), q, px)
            hyps.append(_Hyp("kinematics", ("kinematics",), ("kinematics",), P, p, 0.0, True))
        else:
            P, p = self._fit_best(("pose",), q, px)
            hyps.append(_Hyp("end-effector elsewhere", ("kinematics",), ("pose",), P, p, 0.0, False))
        return hyps

    def _attribute(self, t: int, last_alarm: bool, force: bool = False) -> ChangeEvent | None:
        entries = self.buffer.since(self.suspect_t0)
        T = len(entries)
        q, px = SampleBuffer.stack(entries, self.c, self.m)
        obs = np.isfinite(px).all(-1)
        if not obs.any():
            if force or T >= self.max_wait:
                self._dismiss(entries)
            return None
        z0 = self._z(self.P, q, px)
        zs0, cnt = self._group_z(z0)
        anom0 = self._anomalous(zs0, cnt)
        if anom0.sum() < 2:
            # one anomalous detection is no evidence of a change (a wrong detection looks the same): no fits;
            # it is refuted once the same marker is seen again, normal, by the same camera
            ta, ia, ga = np.nonzero(anom0)
            normal = (cnt > 0) & ~anom0
            refuted = all(normal[t_ + 1:, i_, g_].any() for t_, i_, g_ in zip(ta, ia, ga))
            if force or T >= self.max_wait or (T >= 2 and not last_alarm and refuted):
                self._dismiss(entries, z0)
            return None
        cost0 = self._robust_cost(z0)
        lam = math.log(max(2.0 * obs.sum(), 2.0))
        hyps = self._hypotheses(q, px, T, anom0.any(0))
        for h in hyps:
            zh = self._z(h.P, q, px) if h.spec[0] != "pose" else self._z_pose(h, q, px)
            h.cost = self._robust_cost(zh)
            h.J = h.cost + lam * h.p
            zsh, _ = self._group_z(zh)
            h.evidence = int((anom0 & ~self._anomalous(zsh, cnt)).sum())
        scores = {"nothing changed": cost0, **{h.name: h.J for h in hyps}}
        best = min(hyps, key=lambda h: h.J)
        if cost0 <= best.J:  # nothing changed explains it best
            if (T >= 2 and not last_alarm) or force or T >= self.max_wait:
                self._dismiss(entries, z0)
            return None
        others = [h.J for h in hyps if h.module != best.module] + [cost0]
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
                self.log(f"t={t}: alarms that no single module explains; model kept")
                self.suspect_t0 = None
                self._u.clear()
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
        self.log(f"t={self.t - 1}: alarm dismissed (nothing changed)")
        self.suspect_t0 = None
        self._u.clear()

    def _rms(self, z) -> float:
        z = z[np.isfinite(z) & (z < BIG_Z)]
        return float(self.sigma * math.sqrt(z.mean())) if z.size else float("nan")

    def _adopt(self, h: _Hyp, entries, t, q, px, confident, scores) -> ChangeEvent:
        z0 = self._z(self.P, q, px)
        P_old = self.P
        P_new = self._regauge(h.P)
        z1 = self._z(P_new, q, px)
        t0 = self.suspect_t0
        kind = {"camera": "camera-changed" if h.spec[0] == "camera" and h.spec[2] else "camera-moved",
                "features": "features-moved", "tool": "tool-changed", "kinematics": "kinematics-changed"}[h.module[0]]
        module = {"camera": "camera", "features": "features", "tool": "features", "kinematics": "kinematics"}[h.module[0]]
        cams = [h.spec[1]] if h.spec[0] == "camera" else []
        feats = list(h.spec[1]) if h.spec[0] == "features" else (list(range(self.m)) if h.spec[0] == "tool" else [])
        # what the change invalidated in the older samples
        if module == "camera":
            self.buffer.invalidate_before(t0, cameras=cams)
        elif h.spec[0] == "features":
            self.buffer.invalidate_before(t0, features=feats)
        else:
            self.buffer.invalidate_before(t0)
        self.P = P_new
        self.version += 1
        ev = ChangeEvent(t, kind, module, cams, feats, self.suspect_alarm, len(entries), self._rms(z0), self._rms(z1),
                         confident, {k: float(v) for k, v in scores.items()})
        self.events.append(ev)
        self.log(f"t={t}: {kind} {cams or ''}{feats if h.spec[0] == 'features' else ''} re-learned from "
                 f"{len(entries)} samples: residual {ev.residual_before_px:.2f} -> {ev.residual_after_px:.2f} px")
        self.suspect_t0 = None
        self._u.clear()
        self._warm = {}
        act = _Active(h.spec, t0, t + self.refine_samples)
        if h.spec[0] == "kinematics":
            act.P_fit, act.anchor = h.P, P_old
        self.active = [a for a in self.active if a.spec != h.spec] + [act]
        return ev

    # -- 3. re-learning -----------------------------------------------------------------------------
    def _refine(self, t: int) -> None:
        keep = []
        for a in self.active:
            entries = self.buffer.since(a.t0)
            if entries:
                q, px = SampleBuffer.stack(entries, self.c, self.m)
                spec, K_prior = a.spec, None
                if spec[0] == "camera" and len(spec) > 3:  # an added camera: its nominal-intrinsics prior
                    spec, K_prior = spec[:3], self._K_prior.get(spec[1])
                if a.P_fit is not None and a.P_fit.K.shape == self.P.K.shape and a.P_fit.p_ee.shape == self.P.p_ee.shape:
                    a.P_fit, _ = self._fit(spec, a.P_fit, q, px, max_iter=10, anchor=a.anchor)
                    self.P = self._regauge(a.P_fit)
                else:
                    a.P_fit = None
                    P, _ = self._fit(spec, self.P, q, px, max_iter=10, K_prior=K_prior)
                    self.P = self._regauge(P)
                self.version += 1
            if t < a.until:
                keep.append(a)
        self.active = keep

    def _regauge(self, P: Params) -> Params:
        """Back into the learned gauge (world = base, last DH row zero, |camera 0 centre| = 1)."""
        if self.gauge != GAUGE:
            return P
        dh = P.dh.detach().numpy().copy()
        p_ee = P.p_ee.detach().numpy().copy()
        n = dh.shape[0]
        if abs(dh[n - 1, 1]) > 0 and not dh[n - 1, [0, 2, 3]].any():
            # Rz(q_n) Tz(d_n) p = Rz(q_n) (p + d_n e_z): a slide along the last axis belongs to the structure
            p_ee[:, 2] += dh[n - 1, 1]
            dh[n - 1, 1] = 0.0
        return to_base_gauge(P.T_world_base.numpy(), dh, p_ee, P.K.numpy(), P.T_cam_world.numpy())

    def _fit_best(self, spec, q, px):
        """Fit spec from the current model and from the warm start of the previous step; keep the better."""
        starts = [None]
        key = spec
        if key in self._warm:
            starts.append(self._warm[key])
        if spec[0] == "camera":
            T_pnp = self._pnp_camera(spec[1], q, px)
            if T_pnp is not None:
                starts.append(("T_cam", T_pnp))
        if len(starts) > 1:  # fit once, from the start that already explains the samples best
            def start_cost(s):
                P = self.P
                if s is not None and s[0] == "P":
                    P = s[1]
                elif s is not None and s[0] == "T_cam":
                    Tc = P.T_cam_world.clone()
                    Tc[spec[1]] = s[1]
                    P = Params(P.T_world_base, P.dh, P.p_ee, P.K, Tc)
                return self._robust_cost(self._z(P, q, px))

            starts = [min(starts, key=start_cost)]
        P, p = self._fit(spec, self.P, q, px, start=starts[0], max_iter=20, edof=spec[0] == "kinematics")
        if spec[0] != "pose":
            self._warm[key] = ("P", P)
        return P, p

    def _pnp_camera(self, k, q, px):
        obs = np.isfinite(px[:, k]).all(-1)
        if obs.sum() < 6:
            return None
        with torch.no_grad():
            Xw = structure(fk(torch.as_tensor(q), self.P.T_world_base, self.P.dh), self.P.p_ee).numpy()
        T = pnp(Xw[obs], px[:, k][obs], self.P.K[k].numpy())
        return None if T is None else torch.as_tensor(T)

    def _z_pose(self, h: _Hyp, q, px):
        return h.P._z  # computed by _fit for the pose stand-in

    def _kinematics_edof(self, v, mask, q_t, uv_t, obs_t, base, sl, sa) -> float:
        """Effective number of kinematic parameters the samples determine, tr(H (H + L)^-1), with H the data's
        Gauss-Newton information and L the prior's (Hastie, Tibshirani & Friedman, "The elements of statistical
        learning", eq. 3.50). With few samples the prior pins most of the 25 directions, and counting them all
        in the penalty would favour any simpler hypothesis that fits worse (e.g. a rigid tool change)."""
        from torch.func import jacfwd

        from durablevs.core.geometry import se3_exp

        n = mask.shape[0]
        idx = torch.nonzero(mask.reshape(-1)).reshape(-1)
        S = torch.zeros(n * 4, idx.numel(), dtype=torch.float64)
        S[idx, torch.arange(idx.numel())] = 1.0
        Tb, dh = v["T_world_base"].detach(), v["dh"].detach()

        def f(d):
            dhd = dh + (S @ d[6:]).reshape(n, 4)
            uvp, front, depth = predict(q_t, Tb @ se3_exp(d[:6]), dhd, base["p_ee"], base["K"], base["T_cam_world"])
            return pixel_residual(uvp, front, depth, uv_t, obs_t, base["K"]).reshape(-1)

        J = jacfwd(f)(torch.zeros(6 + idx.numel(), dtype=torch.float64))
        H = (J.T @ J).numpy() / self.sigma ** 2
        col = np.tile(np.array([1 / sa, 1 / sl, 1 / sl, 1 / sa]) ** 2, (n, 1)).reshape(-1)[idx.numpy()]
        Lam = np.diag(np.concatenate([np.full(3, 1 / sl ** 2), np.full(3, 1 / sa ** 2), col]))
        return float(np.trace(np.linalg.solve(H + Lam, H)))

    def _fit(self, spec, P: Params, q, px, max_iter: int = 30, start=None, K_prior=None, anchor: Params | None = None,
             edof: bool = False):
        """Re-fit one module on samples q (T, n), px (T, c, m, 2), the rest of P held as data.

        spec: ("camera", k, with_K) | ("features", idx) | ("tool",) | ("pose",) | ("kinematics",).
        start: None, ("P", Params) (warm start) or ("T_cam", (4, 4)) (a PnP start for camera k).
        K_prior: optional ((4,) nominal K, (4,) weights in pixels per unit) for camera k's intrinsics.
        anchor: for kinematics, the parameters (same frame as P) the prior is centred on (default P).
        edof: for kinematics, return the effective number of parameters (see ``_kinematics_edof``).
        Returns (Params, number of free parameters).
        """
        T, c, m = px.shape[0], px.shape[1], px.shape[2]
        n = P.dh.shape[0]
        obs = np.isfinite(px).all(-1)
        q_t = torch.as_tensor(q)
        uv_t = torch.as_tensor(np.nan_to_num(px))
        obs_t = torch.as_tensor(obs.astype(np.float64))
        P0 = P
        if start is not None and start[0] == "P":
            P0 = start[1]
        base = {"T_world_base": P.T_world_base, "dh": P.dh, "p_ee": P.p_ee, "K": P.K, "T_cam_world": P.T_cam_world}
        kind = spec[0]
        gl: dict = {}
        prior = None
        sig = self.sigma
        if kind == "camera":
            k, with_K = spec[1], spec[2]
            fr = torch.zeros(c, 6, dtype=torch.bool)
            fr[k] = True
            Tc = P0.T_cam_world.clone()
            if start is not None and start[0] == "T_cam":
                Tc[k] = start[1]
            gl["T_cam_world"] = Var(Tc, "se3_left", free=fr)
            p = 6
            if with_K:
                fK = torch.zeros(c, 4, dtype=torch.bool)
                fK[k] = True
                gl["K"] = Var(P0.K.clone(), free=fK)
                p += 4
                if K_prior is None:  # an existing camera: a weak prior at its current intrinsics (10 %)
                    K0 = P.K[k].clone()
                    wK = 1.0 / (0.1 * torch.cat([K0[:2], K0[:2]]))
                else:
                    K0, wK = (torch.as_tensor(np.asarray(x, float)) for x in K_prior)
                prior = lambda v: (v["K"][k] - K0) * wK  # noqa: E731  (pixels of residual, as learn.py)
        elif kind == "features":
            idx = list(spec[1])
            fr = torch.zeros(m, 3, dtype=torch.bool)
            fr[idx] = True
            gl["p_ee"] = Var(P0.p_ee.clone(), free=fr)
            p = 3 * len(idx)
            groups = sorted({j // 4 for j in idx})
            if self.marker_prior and m % 4 == 0 and sorted(idx) == [4 * g + i for g in groups for i in range(4)]:
                # the corners of a printed square marker, as learn.py assumes (5 of the 12 coordinates pinned)
                sel = torch.as_tensor(sorted(idx))
                w = float(self.marker_prior)
                prior = lambda v: square_marker_residual(v["p_ee"][sel], w)  # noqa: E731
        elif kind == "tool":
            gl["T_tool"] = Var(torch.eye(4, dtype=torch.float64), "se3_right")
            p = 6
        elif kind == "pose":
            seen = obs.reshape(T, -1).sum(1) >= 3
            fr = torch.zeros(T, 6, dtype=torch.bool)
            fr[torch.as_tensor(seen)] = True
            gl["dT"] = Var(torch.eye(4, dtype=torch.float64).repeat(T, 1, 1), "se3_right", free=fr)
            p = 6 * int(seen.sum())
        elif kind == "kinematics":
            mask = dh_free_mask(n)
            mask[n - 1, 1] = True  # d_n: in the learned gauge it is the structure's, but the structure is data now
            gl["T_world_base"] = Var(P0.T_world_base.clone(), "se3_right")
            gl["dh"] = Var(P0.dh.clone(), free=mask)
            p = 6 + int(mask.sum())
            A = anchor if anchor is not None else P
            Tc0 = A.T_cam_world[0].detach()
            L = float((Tc0[:3, :3].T @ Tc0[:3, 3]).norm()) or 1.0
            sl, sa = self.kin_prior[0] * L, self.kin_prior[1]
            dh0, Tb0 = A.dh.clone(), A.T_world_base.clone()
            scale = torch.tensor([1 / sa, 1 / sl, 1 / sl, 1 / sa], dtype=torch.float64) * mask.double()

            def prior(v):
                Tb = v["T_world_base"]
                dR = Tb0[:3, :3].T @ Tb[:3, :3]
                rot = 0.5 * torch.stack([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
                return sig * torch.cat([(Tb[:3, 3] - Tb0[:3, 3]) / sl, rot / sa, ((v["dh"] - dh0) * scale).reshape(-1)])
        else:
            raise ValueError(f"unknown module spec {spec!r}")
        if p == 0:
            return P, 0

        def res(v):
            a = {**base, **{kk: vv for kk, vv in v.items() if kk in base}}
            T_ee = fk(q_t, a["T_world_base"], a["dh"])
            if "dT" in v:
                T_ee = T_ee @ v["dT"]
            p_ee = a["p_ee"] if "T_tool" not in v else transform_points(v["T_tool"], a["p_ee"])
            uvp, front, depth = cameras(structure(T_ee, p_ee), a["K"], a["T_cam_world"])
            r = pixel_residual(uvp, front, depth, uv_t, obs_t, a["K"])
            return r, (prior(v) if prior is not None else None)

        out = levenberg_marquardt(res, gl, None, robust=self.rk, max_iter=max_iter, ftol=1e-8)
        v = out.values
        if kind == "pose":
            with torch.no_grad():
                T_ee = fk(q_t, P.T_world_base, P.dh) @ v["dT"]
                uvp, front, _ = cameras(structure(T_ee, P.p_ee), P.K, P.T_cam_world)
            z = ((uvp.numpy() - px) ** 2).sum(-1) / sig ** 2
            z = np.where(front.numpy(), z, BIG_Z)
            z[~obs] = np.nan
            Pn = P.clone()
            Pn._z = z  # type: ignore[attr-defined]
            return Pn, p
        if kind == "kinematics" and edof:
            p = self._kinematics_edof(v, mask, q_t, uv_t, obs_t, base, sl, sa)
        new = dict(base)
        for kk in ("T_world_base", "dh", "p_ee", "K", "T_cam_world"):
            if kk in v:
                new[kk] = v[kk].detach()
        if "T_tool" in v:
            with torch.no_grad():
                new["p_ee"] = transform_points(v["T_tool"], P.p_ee)
        return Params(new["T_world_base"], new["dh"], new["p_ee"], new["K"], new["T_cam_world"]), p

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

    def _world_points(self, q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return structure(fk(torch.as_tensor(q), self.P.T_world_base, self.P.dh), self.P.p_ee).numpy()

    def _register_camera(self, t: int, k: int) -> ChangeEvent | None:
        entries = [e for e in self.buffer.entries if e.px.shape[0] > k]
        q, px = SampleBuffer.stack(entries, k + 1, self.m)
        obs = np.isfinite(px[:, k]).all(-1)
        if obs.sum() < 8:
            return None
        X = self._world_points(q)[obs]
        uv = px[:, k][obs]
        K0 = self.nominal_K.get(k)
        if K0 is not None:
            T_ck = pnp(X, uv, K0)
            K_init = K0.copy()
            size = (self.new_image_size[k] if self.new_image_size is not None and k < len(self.new_image_size)
                    else 2 * K0[2:] + 1)
            K_prior = (K0, np.concatenate([1.0 / (0.03 * K0[:2]), 1.0 / (0.02 * size)]))
        else:
            if obs.sum() < 12 or obs.any(-1).sum() < 2:
                return None
            got = _dlt_camera(X, uv)
            if got is None:
                return None
            K_init, T_ck = got
            K_prior = None
        if T_ck is None:
            return None
        P = self.P
        P_ext = Params(P.T_world_base, P.dh, P.p_ee, torch.cat([P.K, torch.as_tensor(K_init)[None]]),
                       torch.cat([P.T_cam_world, torch.as_tensor(T_ck)[None]]))
        z_init = self._z(P_ext, q, px)
        P_ref, _ = self._fit(("camera", k, True), P_ext, q, px, max_iter=50, K_prior=K_prior)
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
        ev = ChangeEvent(t, "camera-added", "camera", [k], [], t, len(entries), self._rms(z_init[:, k]), self._rms(z),
                         True, {})
        self.events.append(ev)
        self.log(f"t={t}: camera {k} added ({'PnP' if K0 is not None else 'DLT'} against {int(obs.sum())} "
                 f"model points), residual {ev.residual_after_px:.2f} px")
        t0 = min(e.t for e in entries)
        self.active = self.active + [_Active(("camera", k, True, "prior"), t0, t + self.refine_samples)]
        self._K_prior[k] = K_prior
        return ev

    def _add_features(self, t: int, m_new: int) -> ChangeEvent | None:
        entries = [e for e in self.buffer.entries if e.px.shape[1] > self.m]
        q, px = SampleBuffer.stack(entries, self.c, m_new)
        with torch.no_grad():
            T_world_ee = fk(torch.as_tensor(q), self.P.T_world_base, self.P.dh).numpy()
        Tc = self.P.T_cam_world.numpy()
        K = self.P.K.numpy()
        new = []
        for j in range(self.m, m_new):
            X = _triangulate_feature(px[:, :, j], T_world_ee, Tc, K)
            if X is None:
                return None
            new.append(X)
        P = self.P
        P_ext = Params(P.T_world_base, P.dh, torch.cat([P.p_ee, torch.as_tensor(np.array(new))]), P.K, P.T_cam_world)
        idx = tuple(range(self.m, m_new))
        P_ref, _ = self._fit(("features", idx), P_ext, q, px, max_iter=50)
        z = self._z(P_ref, q, px)[:, :, self.m:]
        if not np.isfinite(z).any() or self._rms(z) > 3 * self.sigma:
            return None
        z_init = self._z(P_ext, q, px)[:, :, self.m:]
        self.P = self._regauge(P_ref)
        self.version += 1
        ev = ChangeEvent(t, "features-added", "features", [], list(idx), t, len(entries), self._rms(z_init), self._rms(z),
                         True, {})
        self.events.append(ev)
        self.log(f"t={t}: features {idx[0]}..{idx[-1]} added by triangulation, residual {ev.residual_after_px:.2f} px")
        t0 = min(e.t for e in entries)
        self.active = self.active + [_Active(("features", idx), t0, t + self.refine_samples)]
        return ev


# ---------------------------------------------------------------------------------------------------
# the servo-loop hook


class OnlineController:
    """Runs an OnlineLearner inside ``durablevs.control.servo.servo``: wraps any of its controllers.

    ::

        learner = OnlineLearner(model)
        ctrl = OnlineController(learner, lambda model: servo.DVSInference(model, limits=limits))
        result = servo.servo(cell, target_uv, ctrl)

    Every observation the loop makes goes to ``learner.observe`` with the joints it was taken at (the encoders,
    or on robots without encoders the last command). When the learner has changed the model, the inner
    controller is rebuilt on the new model and restarted before it computes the step. Target pixels given in
    a camera that has since moved (or of a marker that has since moved) no longer mean the same pose: they are
    re-mapped, the goal joints inferred from the original target with the model of the time it was given, then
    projected by the new model into the moved camera (``remap_target=False`` keeps them as given). A kinematic
    change leaves the target alone (it is where the features must appear). ``events`` lists the changes seen.
    Cameras added during a run are not used by it (the loop's target has the cameras it started with).
    """

    def __init__(self, learner: OnlineLearner, make_controller: Callable, remap_target: bool = True):
        self.learner = learner
        self.make_controller = make_controller
        self.remap_target = bool(remap_target)
        self.inner = make_controller(learner.model)
        self.version = learner.version
        self.events: list[ChangeEvent] = []
        self.target = None
        self._target0 = self._model0 = self._q_goal = None

    def _rebuild(self, q_meas, obs, q_base) -> None:
        model = self.learner.model
        if self.remap_target and self._target0 is not None:
            cams = sorted({k for e in self.events for k in e.cameras if e.kind in ("camera-moved", "camera-changed")})
            feats = sorted({j for e in self.events for j in e.features if e.kind in ("features-moved", "tool-changed")})
            cams = [k for k in cams if k < self._target0.shape[0]]
            feats = [j for j in feats if j < self._target0.shape[1]]
            if cams or feats:
                from durablevs.inference import infer

                if self._q_goal is None:
                    g = q_meas if q_meas is not None else q_base
                    q, _ = infer.joints_from_image(self._model0, self._target0[None],
                                                   None if g is None else np.asarray(g, float)[None], fallback_px=2.0)
                    self._q_goal = q[0]
                pred = model.predict_np(self._q_goal[None])[0]
                tgt = self._target0.copy()
                c0, m0 = tgt.shape[:2]
                sel = np.zeros((c0, m0), bool)
                sel[cams] = True
                sel[:, feats] = True
                sel &= np.isfinite(tgt).all(-1)
                tgt[sel] = pred[:c0, :m0][sel]
                self.target = tgt
        self.inner, self.version = self.make_controller(model), self.learner.version
        self.inner.start(self.target, q_meas, obs, q_base)

    @property
    def name(self) -> str:
        return "online-" + str(getattr(self.inner, "name", "controller"))

    @property
    def last(self) -> dict:
        return getattr(self.inner, "last", {})

    def _observe(self, obs, q_meas, q_base) -> None:
        q = q_meas if q_meas is not None else q_base
        if q is None:
            return
        c, m = self.learner.c, self.learner.m
        if obs.shape[0] >= c and obs.shape[1] >= m:
            ev = self.learner.observe(q, obs)
            if ev is not None:
                self.events.append(ev)

    def start(self, target, q_meas, obs, q_base=None):
        self.target = np.asarray(target, dtype=np.float64).copy()
        self._target0, self._model0, self._q_goal = self.target.copy(), self.learner.model, None
        self._observe(obs, q_meas, q_base)
        if self.learner.version != self.version:
            self._rebuild(q_meas, obs, q_base)
            return None
        return self.inner.start(self.target, q_meas, obs, q_base)

    def step(self, obs, q_meas, q_base):
        self._observe(obs, q_meas, q_base)
        if self.learner.version != self.version:
            self._rebuild(q_meas, obs, q_base)
        return self.inner.step(obs, q_meas, q_base)


# ---------------------------------------------------------------------------------------------------
# geometry helpers (numpy, OpenCV)


def _triangulate_feature(px_j: np.ndarray, T_world_ee: np.ndarray, T_cam_world: np.ndarray, K: np.ndarray,
                         min_angle_deg: float = 2.0):
    """One feature's position in the end-effector frame from its views.

    px_j (T, c, 2) with NaN, T_world_ee (T, 4, 4), T_cam_world (c, 4, 4), K (c, 4). Each view (t, i) is a
    virtual camera T_cam_ee = T_cam_world[i] T_world_ee[t] looking at a static point; the pair of views with
    the widest angle between their rays is triangulated. Returns (3,) or None (fewer than two usable views)."""
    views = [(t, i) for t in range(px_j.shape[0]) for i in range(px_j.shape[1]) if np.isfinite(px_j[t, i]).all()]
    if len(views) < 2:
        return None
    Tv, x, d = [], [], []
    for t, i in views:
        T = T_cam_world[i] @ T_world_ee[t]
        xn = normalise(px_j[t, i], K[i])
        ray = T[:3, :3].T @ np.array([xn[0], xn[1], 1.0])
        Tv.append(T)
        x.append(xn)
        d.append(ray / np.linalg.norm(ray))
    d = np.array(d)
    cosang = np.clip(d @ d.T, -1, 1)
    a, b = np.unravel_index(np.argmin(cosang), cosang.shape)
    if np.degrees(np.arccos(cosang[a, b])) < min_angle_deg:
        return None
    X = triangulate_pair(Tv[a], Tv[b], x[a][None], x[b][None])
    if not (in_front(Tv[a], X)[0] and in_front(Tv[b], X)[0]):
        return None
    return X[0]


def _dlt_camera(X: np.ndarray, uv: np.ndarray):
    """Camera from >= 6 non-coplanar 3-D points X (N, 3) and pixels uv (N, 2) by the DLT (Hartley & Zisserman,
    sec. 7.1, with Hartley normalisation), decomposed by OpenCV -> ([fx, fy, cx, cy], T_cam_world) or None."""
    import cv2

    if len(X) < 6:
        return None
    mX, sX = X.mean(0), np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean() / 3) + 1e-12
    mu, su = uv.mean(0), np.sqrt(((uv - uv.mean(0)) ** 2).sum(1).mean() / 2) + 1e-12
    Xn, un = (X - mX) / sX, (uv - mu) / su
    A = []
    for (x, y, z), (u, v) in zip(Xn, un):
        A.append([x, y, z, 1, 0, 0, 0, 0, -u * x, -u * y, -u * z, -u])
        A.append([0, 0, 0, 0, x, y, z, 1, -v * x, -v * y, -v * z, -v])
    _, s, Vt = np.linalg.svd(np.array(A))
    if s[-2] < 1e-9 * s[0]:
        return None
    Pn = Vt[-1].reshape(3, 4)
    Tu = np.array([[1 / su, 0, -mu[0] / su], [0, 1 / su, -mu[1] / su], [0, 0, 1]])
    TX = np.diag([1 / sX, 1 / sX, 1 / sX, 1.0])
    TX[:3, 3] = -mX / sX
    Pm = np.linalg.inv(Tu) @ Pn @ TX
    Kc, R, C = cv2.decomposeProjectionMatrix(Pm)[:3]
    Kc = Kc / Kc[2, 2]
    # decomposeProjectionMatrix may return a K with negative diagonal: fold the signs into R
    S = np.diag(np.sign(np.diag(Kc)))
    Kc, R = Kc @ S, S @ R
    if np.linalg.det(R) < 0:
        R = -R
    C = (C[:3] / C[3]).reshape(3)
    T = np_T(R, -R @ C)
    if not in_front(T, X).mean() > 0.9:
        return None
    return np.array([Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]]), T


__all__ = ["OnlineLearner", "OnlineController", "ChangeEvent", "SampleBuffer", "TestResult", "trimmed_chi2_sf"]
_ = np_inv  # re-exported helpers stay importable for callers that build cells
