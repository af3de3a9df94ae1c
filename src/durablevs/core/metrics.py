"""Goodness of fit of a model on pixels: error statistics and the pixel-noise estimate.

Index letters: T samples, n joints, c cameras, m features. Arrays float64.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.model import DVSModel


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
