"""Goodness of fit of a model on pixels: error statistics, the pixel-noise estimate and the verdict
(:func:`fit_verdict`: does the model explain the data as well as marker detection allows?).

Index letters: T samples, n joints, c cameras, m features. Arrays float64.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from durablevs.core.model import DVSModel

# Expected per-coordinate noise of a marker-corner detector, pixels. ArUco corners with sub-pixel refinement
# are good to ~0.1-1 px; 1 px is the pessimistic end, so a fit is judged against what detection can give at
# worst, not at best (override with ``noise_px`` / ``dvs learn --noise-px``).
DETECTION_NOISE_PX = 1.0
# A good fit's residual scale is close to the noise: the model has ~86 parameters against ~2000 residuals, so
# the residuals keep sqrt(1 - 86/2000) = 98 % of the noise. The factor 2 leaves room for what the model does
# not capture (a slightly wrong distortion, a detector worse than nominal) without letting a wrong model
# through: a fit in the wrong basin is off by tens of pixels.
SCALE_FACTOR = 2.0
OUTLIER_SIGMAS = 5.0  # an observation is outlying when a coordinate is off by more than 5 noise sigmas
# Share of outlying observations a good fit may have: the Huber kernel tolerates wrong detections, and a
# detector seldom returns more than a few % of wrong corners; beyond 10 % the model is what is wrong.
MAX_OUTLIER_SHARE = 0.10

MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): the MAD of a Gaussian times this is its sigma


def pixel_sigma(model: DVSModel, q: np.ndarray, pixels: np.ndarray, extra_dof: int = 0) -> float:
    """Learned pixel noise: RMS per coordinate of the training residuals, with the model's degrees of freedom
    (all parameters but the 13 of the gauge) and ``extra_dof`` more removed (negative: parameters held).

    q (T, n); pixels (T, c, m, 2) with NaN."""
    pred = model.predict_np(q)
    obs = np.isfinite(pixels).all(-1)
    r = (pred - pixels)[obs]
    dof = max(1, 2 * int(obs.sum()) - (model.num_parameters() - 13) - extra_dof)
    return float(np.sqrt(np.nansum(r ** 2) / dof))


def error_stats(pred: np.ndarray, pixels: np.ndarray) -> dict:
    """Pixel error over observed features: pred, pixels (T, c, m, 2). Predicted-behind counts as missing."""
    obs = np.isfinite(pixels).all(-1)
    e = np.linalg.norm(pred - pixels, axis=-1)[obs]
    behind = int((~np.isfinite(e)).sum())
    e = np.where(np.isfinite(e), e, np.nan)
    if e.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "count": 0, "behind_camera": 0}
    return {"mean": float(np.nanmean(e)), "median": float(np.nanmedian(e)), "p95": float(np.nanpercentile(e, 95)),
            "count": int(e.size), "behind_camera": behind}


def held_out_errors(pred: np.ndarray, pixels: np.ndarray, true_all: np.ndarray, true_visible: np.ndarray) -> dict:
    """Held-out pixel errors of the learned model and of the true geometry, scored on the same detections.

    pred: (T, c, m, 2) the learned model's prediction; pixels: (T, c, m, 2) detections (NaN = not found);
    true_all: (T, c, m, 2) the true cameras' projection of every corner (e.g. ``PyBulletCell.true_pixels(q,
    mask=False)``); true_visible: the same, NaN where the cell's ``visibility()`` calls the marker hidden (grazing,
    too small, partly covered), as ``collect_dataset`` stores it. ``ratio`` = learned / true over every detection;
    ``visible_ratio`` the same over the detections whose marker is ``visibility()``-visible; ``unpaired_ratio``
    the learned error over every detection / the true geometry's over the visible ones only, which is not a
    like-for-like figure (the demos reported it before; kept to show the difference).
    """
    ours, floor = error_stats(pred, pixels), error_stats(true_all, pixels)
    vis = np.isfinite(true_visible).all(-1)
    pixels_vis = np.where(vis[..., None], pixels, np.nan)
    ours_v, floor_v = error_stats(pred, pixels_vis), error_stats(true_visible, pixels_vis)
    return {
        "learned_mean": ours["mean"], "learned_median": ours["median"], "learned_p95": ours["p95"],
        "true_geometry_mean": floor["mean"], "ratio": ours["mean"] / floor["mean"], "features": ours["count"],
        "learned_visible_mean": ours_v["mean"], "true_geometry_visible_mean": floor_v["mean"],
        "visible_ratio": ours_v["mean"] / floor_v["mean"], "visible_features": ours_v["count"],
        "unpaired_ratio": ours["mean"] / floor_v["mean"],
    }


@dataclass
class FitVerdict:
    """Does the model explain the data? ``explains``: every camera with observations, and all of them
    together, has a robust residual scale ``sigma_px`` <= ``max_sigma_px`` and a share of outlying observations
    ``outlier_share`` <= ``max_outlier_share``. ``reason``: one line, what is wrong (or that nothing is).
    ``per_camera``: one dict per camera (camera, observations, sigma_px, outlier_share, explains)."""

    explains: bool
    reason: str
    sigma_px: float
    outlier_share: float
    observations: int
    noise_px: float
    max_sigma_px: float
    max_outlier_share: float
    per_camera: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def robust_scale(r: np.ndarray) -> float:
    """Robust per-coordinate scale of residuals r (any shape, finite): 1.4826 x MAD, the standard deviation
    for Gaussian residuals and unmoved by a minority of outliers."""
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r)))) if r.size else float("nan")


def _judge(r: np.ndarray, noise_px: float) -> tuple[float, float, bool]:
    """r (N, 2) residuals (NaN rows: predicted behind a camera, outlying) -> sigma, outlier share, ok."""
    finite = np.isfinite(r).all(-1)
    sigma = robust_scale(r[finite])
    outlying = ~finite | (np.abs(np.where(np.isfinite(r), r, 0.0)) > OUTLIER_SIGMAS * noise_px).any(-1)
    share = float(outlying.mean()) if len(r) else 0.0
    ok = bool(np.isfinite(sigma) and sigma <= SCALE_FACTOR * noise_px and share <= MAX_OUTLIER_SHARE)
    return sigma, share, ok


def fit_verdict(pred: np.ndarray, pixels: np.ndarray, noise_px: float = DETECTION_NOISE_PX) -> FitVerdict:
    """The goodness-of-fit verdict of predicted pixels ``pred`` (T, c, m, 2) (NaN: behind a camera) against
    the observed ``pixels`` (T, c, m, 2) (NaN: not observed), for a detector of per-coordinate noise
    ``noise_px``."""
    obs = np.isfinite(pixels).all(-1)  # (T, c, m)
    r_all = pred - pixels
    max_sigma = SCALE_FACTOR * noise_px
    per_camera: list[dict] = []
    bad = []
    for k in range(pixels.shape[1]):
        rk = r_all[:, k][obs[:, k]]
        if not len(rk):
            per_camera.append({"camera": k, "observations": 0, "sigma_px": None, "outlier_share": None,
                               "explains": True})
            continue
        sig, share, ok = _judge(rk, noise_px)
        per_camera.append({"camera": k, "observations": int(len(rk)), "sigma_px": sig, "outlier_share": share,
                           "explains": ok})
        if not ok:
            bad.append((share, sig, k))
    sigma, share, ok = _judge(r_all[obs], noise_px)

    def line(where: str, sig: float, sh: float) -> str:
        return (f"{where}robust residual scale {sig:.3g} px vs <= {max_sigma:.3g} px expected; "
                f"{100 * sh:.0f}% of observations outlying (> {OUTLIER_SIGMAS:g} x {noise_px:g} px)")

    explains = ok and not bad
    if explains:
        reason = "explains the data: " + line("", sigma, share)
    elif bad:
        share_k, sig_k, k = max(bad)
        more = f" (and {len(bad) - 1} more camera{'s' if len(bad) > 2 else ''})" if len(bad) > 1 else ""
        reason = line(f"camera {k}: ", sig_k, share_k) + more
    else:
        reason = line("all cameras: ", sigma, share)
    return FitVerdict(explains, reason, sigma, share, int(obs.sum()), float(noise_px), max_sigma,
                      MAX_OUTLIER_SHARE, per_camera)
