"""Typed results of the inference queries: the answer, its residual, and whether it explains the target.

Index letters: T targets, n joints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from durablevs.core.kernels import ModelArrays

DEFAULT_TOL_PX = 1.0  # explained-pixel tolerance (RMS px) when the model records no pixel-noise estimate
NOISE_MULTIPLE = 3.0  # default tolerance: this many times the model's learned pixel-noise sigma
_TRUE1 = np.ones(1, dtype=bool)


def default_tolerance_px(A: ModelArrays, tol_px: float | None = None) -> float:
    """The RMS pixel residual up to which a target counts as explained: ``tol_px`` if given, else 3 x the
    model's learned pixel-noise sigma (``model.meta["noise_sigma_px"]``, per coordinate) when it records one,
    else 1.0 px."""
    if tol_px is not None:
        return float(tol_px)
    s = A.noise_sigma_px
    return NOISE_MULTIPLE * float(s) if s is not None and s > 0 and s < math.inf else DEFAULT_TOL_PX


def explain(residual: np.ndarray, tol: float, units: str = "px") -> tuple[np.ndarray, str]:
    """residual (T,) -> explained (T,) bool (finite and <= tol) and a short reason ('' when all are explained)."""
    if len(residual) == 1 and residual[0] <= tol:  # the control-loop call, on Python floats (NaN: False)
        return _TRUE1.copy(), ""
    residual = np.asarray(residual, dtype=np.float64)
    ok = np.isfinite(residual) & (residual <= tol)
    if ok.all():
        return ok, ""
    bad = np.flatnonzero(~ok)
    nofit = bad[~np.isfinite(residual[bad])]
    far = bad[np.isfinite(residual[bad])]
    parts = []
    if len(far):
        worst = far[np.argmax(residual[far])]
        parts.append(f"{len(far)} with residual above {tol:.3g} {units} (worst {residual[worst]:.3g} {units}, "
                     f"target {worst})")
    if len(nofit):
        parts.append(f"{len(nofit)} with no usable observation or no solution (first: target {nofit[0]})")
    return ok, f"{len(bad)} of {len(residual)} targets not explained: " + "; ".join(parts)


@dataclass
class PoseResult:
    """``infer_pose``: T_world_ee (T, 4, 4) end-effector poses; rms_px (T,) RMS pixel distance over the observed
    features (NaN: no usable features); iterations (T,) solver steps (0: the closed-form pose was exact);
    explained (T,) bool = rms_px finite and <= tolerance_px; reason: '' or why some are not explained."""

    T_world_ee: np.ndarray
    rms_px: np.ndarray
    iterations: np.ndarray
    explained: np.ndarray
    tolerance_px: float
    reason: str = ""


@dataclass
class JointsResult:
    """``infer_joints`` / ``infer_joints_from_pose``: q (T, n) joints; the per-target residual, ``rms_px`` (T,)
    (RMS pixel distance over the observed features, image queries) or ``rms_points`` (T,) (RMS 3-D feature
    distance in model units, joints from pose), the other None; iterations (T,) (-1: multi-start, not counted);
    explained (T,) bool = residual finite and <= tolerance (in the residual's units); reason: '' or why some are
    not explained; seconds: wall time of the call. ``extrapolated`` (T,) bool: the joints lie outside the
    training joints' support (``durablevs.core.support``), where the model was never checked against data;
    ``support_distance`` (T,): their squared Mahalanobis distance from the training joints (NaN, and
    extrapolated all False, when the model records no support; ``note`` then says so)."""

    q: np.ndarray
    rms_px: np.ndarray | None
    rms_points: np.ndarray | None
    iterations: np.ndarray
    explained: np.ndarray
    tolerance: float
    reason: str = ""
    seconds: float = 0.0
    extrapolated: np.ndarray | None = None
    support_distance: np.ndarray | None = None
    note: str = ""

    @property
    def residual(self) -> np.ndarray:
        """rms_px or rms_points, whichever the query has (T,)."""
        r = self.rms_px if self.rms_px is not None else self.rms_points
        assert r is not None, "a JointsResult has rms_px or rms_points"
        return r
