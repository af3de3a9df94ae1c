"""The change test: normalised residuals of a sample, the trimmed chi-square statistic, the window test, and the
sample buffer it works on.

Index letters: T samples, n joints, m features, c cameras, G detection groups (markers; 4 features each).
Normalised squared residuals ``z`` (T, c, m) are ``|uv_pred - uv_obs|^2 / sigma^2``, chi-square with 2 degrees
of freedom per observed feature when nothing changed; NaN where a feature is not observed, ``BIG_Z`` where the
model puts an observed feature behind its camera.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import optimize, stats

from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.kernels import ModelArrays
from durablevs.core.model import Params

BIG_Z = 1e6  # normalised squared residual of an observed feature that the model puts behind its camera


# ---------------------------------------------------------------------------------------------------
# residuals (the one place the model's pixels are computed for detection and scoring)


def normalised_residuals(A: ModelArrays | Params, q: np.ndarray, px: np.ndarray, sigma: float) -> np.ndarray:
    """q (T, n), px (T, c, m, 2) -> z (T, c, m) normalised squared residuals of the model A, NaN where unobserved,
    BIG_Z where it puts an observed feature at or behind its camera.

    A: the model's numpy arrays (``durablevs.core.kernels.ModelArrays``; pass them to repeated calls) or its
    plain tensors (``Params``, prepared on each call). The pixels come from the numpy kernel
    (``durablevs.core.kernels.predict``); they equal the torch model's to ~1e-12 px.
    """
    if not isinstance(A, ModelArrays):
        A = ModelArrays.from_params(A)
    uv, front, _ = kernels.predict(A, q)
    return pixel_z(uv, front, px, sigma)


def pixel_z(uv: np.ndarray, front: np.ndarray, px: np.ndarray, sigma: float) -> np.ndarray:
    """Predicted pixels uv (T, c, m, 2) with in_front (T, c, m), observed px (T, c, m, 2) (NaN: unobserved) ->
    z (T, c, m) normalised squared residuals: NaN where unobserved, BIG_Z where observed but not in front."""
    z = ((uv - px) ** 2).sum(-1) / sigma ** 2
    z = np.where(front, z, BIG_Z)
    z[~np.isfinite(px).all(-1)] = np.nan
    return z


def robust_cost(z: np.ndarray, scale: float) -> float:
    """Huber cost / sigma^2 of normalised squared residuals z (any shape, NaN ignored); ``scale`` in sigmas."""
    z = z[np.isfinite(z)]
    s = scale
    return float(np.where(z <= s * s, z, 2 * s * np.sqrt(z) - s * s).sum())


def rms_px(z: np.ndarray, sigma: float) -> float:
    """RMS pixel residual of normalised squared residuals z (NaN and behind-the-camera ignored); NaN if none."""
    z = z[np.isfinite(z) & (z < BIG_Z)]
    return float(sigma * math.sqrt(z.mean())) if z.size else float("nan")


def detection_groups(m: int) -> np.ndarray:
    """(m,) group index of each feature: the 4 corners of a marker when m is a multiple of 4, else one each."""
    gs = 4 if m % 4 == 0 else 1
    return np.arange(m) // gs


def group_statistics(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z (T, c, m) -> per detection group: summed z (T, c, G) and observed count (T, c, G)."""
    g = detection_groups(z.shape[2])
    G = int(g.max()) + 1
    zs = np.zeros(z.shape[:2] + (G,))
    cnt = np.zeros(z.shape[:2] + (G,), int)
    fin = np.isfinite(z)
    for k in range(G):
        sel = g == k
        zs[..., k] = np.where(fin[..., sel], z[..., sel], 0.0).sum(-1)
        cnt[..., k] = fin[..., sel].sum(-1)
    return zs, cnt


def anomalous(zs: np.ndarray, cnt: np.ndarray, level: float = 1e-2) -> np.ndarray:
    """(T, c, G) bool: detection groups whose chi-square(2 * count) statistic has p < level."""
    thr = np.where(cnt > 0, stats.chi2.isf(level, 2 * np.maximum(cnt, 1)), np.inf)
    return zs > thr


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

    __test__ = False  # not a pytest test class

    t: int
    statistic: float
    n_features: int
    p_value: float
    p_window: float
    alarm: bool


class ResidualTest:
    """The per-sample alarm: the trimmed statistic's p-value below alpha/2, or Fisher's combination of the last
    ``window`` p-values (each clipped at alpha/2, so that one extreme sample does not alarm for ``window``
    samples) below alpha/2. By the union bound at most a fraction alpha of unchanged samples alarms."""

    def __init__(self, alpha: float, window: int):
        self.alpha = float(alpha)
        self.window = int(window)
        self.terms: deque = deque(maxlen=self.window)  # Fisher terms -2 ln p of the last recorded samples

    def reset(self) -> None:
        """Forget the window (after a decision: the next window starts afresh)."""
        self.terms.clear()

    def __call__(self, t: int, z: np.ndarray, record: bool = True) -> TestResult:
        """Test sample t from its normalised squared residuals z (any shape, NaN = unobserved); ``record``:
        add its p-value to the window."""
        z = z[np.isfinite(z)]
        N = int(z.size)
        if N < 2:
            return TestResult(t, 0.0, N, 1.0, 1.0, False)
        S = float(z.sum() - z.max())
        p = trimmed_chi2_sf(S, N)
        a2 = self.alpha / 2
        u = -2.0 * math.log(max(p, a2))
        terms = list(self.terms) + [u]
        terms = terms[-self.window:]
        pw = float(stats.chi2.sf(sum(terms), 2 * len(terms))) if len(terms) == self.window else 1.0
        if record:
            self.terms.append(u)
        return TestResult(t, S, N, p, pw, bool(p < a2 or pw < a2))


# ---------------------------------------------------------------------------------------------------
# the sample buffer


@dataclass
class BufferEntry:
    """One buffered sample: its index t, joints q (n,), pixels px (c_t, m_t, 2) (NaN: unobserved or invalid)."""

    t: int
    q: np.ndarray
    px: np.ndarray


class SampleBuffer:
    """The last ``capacity`` samples; each keeps its own (c_t, m_t) shape. Invalid observations are NaN."""

    def __init__(self, capacity: int):
        if capacity < 1:
            raise DVSError(f"buffer capacity must be >= 1, found {capacity}")
        self.capacity = int(capacity)
        self.entries: deque[BufferEntry] = deque(maxlen=self.capacity)

    def __len__(self) -> int:
        return len(self.entries)

    def append(self, t: int, q: np.ndarray, px: np.ndarray) -> None:
        self.entries.append(BufferEntry(t, q.copy(), px.copy()))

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
