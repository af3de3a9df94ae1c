"""The training joints' support: where a learned model has been validated, and how far a configuration is from it.

Index letters: T configurations, n joints.

A model is only checked against data on the configurations it was trained on; far from them (another IK branch
of the same end-effector pose, a joint range never visited) its predictions are extrapolations. When a model
is learned, ``learning.learn`` records the training joints' distribution in ``model.meta["joint_support"]``
(a JSON-able dict, see :meth:`JointSupport.to_dict`; the model file keeps it as the optional top-level key
``"joint_support"``), and inference uses it to prefer, among the joints that explain a target, the ones
nearest the training data, and to flag those outside it.

Distance: the squared Mahalanobis distance d2 = (q - mean)^T cov^-1 (q - mean) under the training joints'
mean (n,) and covariance (n, n), regularised by ``REG_VAR`` on the diagonal so that a joint that never moved
gives a finite, steep distance. A configuration is *extrapolated* when d2 exceeds the chi-square quantile
``CHI2_QUANTILE`` with n degrees of freedom (what a Gaussian with the training moments would exceed once in
1000 draws), or when a joint lies outside [min - margin, max + margin] with margin ``RANGE_MARGIN`` x the
joint's training range (plus ``MIN_MARGIN``, so a joint that never moved still has some room).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # the chi-square quantile

from durablevs.core.errors import DVSError

META_KEY = "joint_support"  # model.meta key (and model file top-level key)
REG_VAR = 1e-4  # rad^2 (or m^2) added to the covariance diagonal
CHI2_QUANTILE = 0.999
RANGE_MARGIN = 0.25  # fraction of each joint's training range allowed beyond its min / max (50 uniform draws: a new
#   draw from the same distribution overshoots by up to ~0.15)
MIN_MARGIN = 0.02  # rad (or m) of margin beyond min / max in any case


@dataclass
class JointSupport:
    """The training joints' distribution: mean (n,), cov (n, n) (regularised), lo / hi (n,) per-joint min / max,
    count (number of training configurations)."""

    mean: np.ndarray
    cov: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    count: int

    def __post_init__(self):
        self.precision = np.linalg.inv(self.cov)
        self.chi2_limit = float(chdtri(self.n, 1.0 - CHI2_QUANTILE))
        margin = RANGE_MARGIN * (self.hi - self.lo) + MIN_MARGIN
        self.box_lo, self.box_hi = self.lo - margin, self.hi + margin

    n = property(lambda self: self.mean.shape[0])

    @classmethod
    def from_joints(cls, q: np.ndarray) -> JointSupport:
        """q (T, n) training joints (rows with NaN ignored) -> the support; DVSError with fewer than 2 rows."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2:
            raise DVSError(f"training joints must have shape (T, n), found {q.shape}")
        q = q[np.isfinite(q).all(-1)]
        if q.shape[0] < 2:
            raise DVSError(f"the joint support needs at least 2 finite training configurations, found {q.shape[0]}")
        cov = np.atleast_2d(np.cov(q, rowvar=False)) + REG_VAR * np.eye(q.shape[1])
        return cls(q.mean(0), cov, q.min(0), q.max(0), int(q.shape[0]))

    def to_dict(self) -> dict:
        """Plain lists, for ``model.meta`` and the model file."""
        return {"mean": self.mean.tolist(), "cov": self.cov.tolist(), "min": self.lo.tolist(),
                "max": self.hi.tolist(), "count": self.count}

    @classmethod
    def from_dict(cls, d, n: int, where: str = "joint_support") -> JointSupport:
        """The dict of ``to_dict`` for a model with n joints -> JointSupport; DVSError naming the bad field."""
        if not isinstance(d, dict):
            raise DVSError(f"{where} must be an object with mean, cov, min, max, count")
        arrs = {}
        for key, shape in (("mean", (n,)), ("cov", (n, n)), ("min", (n,)), ("max", (n,))):
            try:
                a = np.asarray(d[key], dtype=np.float64)
            except (KeyError, TypeError, ValueError):
                raise DVSError(f"{where}: '{key}' is missing or not numeric (expected shape {shape})") from None
            if a.shape != shape or not np.isfinite(a).all():
                raise DVSError(f"{where}: '{key}' must be a finite array of shape {shape}, found {a.shape}")
            arrs[key] = a
        if np.linalg.eigvalsh(0.5 * (arrs["cov"] + arrs["cov"].T)).min() <= 0:
            raise DVSError(f"{where}: 'cov' must be positive definite")
        return cls(arrs["mean"], arrs["cov"], arrs["min"], arrs["max"], int(d.get("count", 0)))

    def distance2(self, q: np.ndarray) -> np.ndarray:
        """q (..., n) -> squared Mahalanobis distance (...,) from the training mean."""
        e = np.asarray(q, dtype=np.float64) - self.mean
        return np.einsum("...i,ij,...j->...", e, self.precision, e)

    def extrapolated(self, q: np.ndarray, d2: np.ndarray | None = None) -> np.ndarray:
        """q (..., n) -> (...,) bool: outside the support (d2 beyond the chi-square limit or a joint outside its
        widened training range)."""
        q = np.asarray(q, dtype=np.float64)
        d2 = self.distance2(q) if d2 is None else d2
        return (d2 > self.chi2_limit) | ((q < self.box_lo) | (q > self.box_hi)).any(-1)

    def merged(self, q_new: np.ndarray) -> JointSupport:
        """This support with the configurations q_new (T, n) added (pooled moments: count-weighted means and
        second moments, the regularisation kept), e.g. the samples an online learner has seen since."""
        q_new = np.asarray(q_new, dtype=np.float64).reshape(-1, self.n)
        q_new = q_new[np.isfinite(q_new).all(-1)]
        if not len(q_new):
            return self
        n0, n1 = max(self.count, 1), q_new.shape[0]
        mean = (n0 * self.mean + q_new.sum(0)) / (n0 + n1)
        S0 = (n0 - 1) * (self.cov - REG_VAR * np.eye(self.n)) + n0 * np.outer(self.mean - mean, self.mean - mean)
        e = q_new - mean
        cov = (S0 + e.T @ e) / max(n0 + n1 - 1, 1) + REG_VAR * np.eye(self.n)
        return JointSupport(mean, cov, np.minimum(self.lo, q_new.min(0)), np.maximum(self.hi, q_new.max(0)),
                            n0 + n1)

    def draw(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, n) training-like configurations: Gaussian draws with the training moments, clipped to the
        training range."""
        z = rng.multivariate_normal(self.mean, self.cov, size=count, method="cholesky")
        return np.clip(z, self.lo, self.hi)


def model_support(model) -> JointSupport | None:
    """The support recorded on a DVSModel (or the ModelArrays of one: its ``model``), None when there is none
    (models learned before it was recorded)."""
    meta = getattr(model, "meta", None)
    if meta is None:
        meta = getattr(getattr(model, "model", None), "meta", None)
    d = (meta or {}).get(META_KEY)
    if d is None:
        return None
    if isinstance(d, JointSupport):
        return d
    hit = PARSED.get(id(d))
    if hit is not None and hit[0] is d:  # the same dict as last time: parsed once per model (queries in a loop)
        return hit[1]
    sup = JointSupport.from_dict(d, int(model.n))
    if len(PARSED) > 64:
        PARSED.clear()
    PARSED[id(d)] = (d, sup)
    return sup


PARSED: dict[int, tuple[dict, JointSupport]] = {}  # id(meta dict) -> (the dict, its parsed support)
