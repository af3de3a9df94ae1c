"""Active collection in a PyBullet cell (``dvs collect --active``): ``learning.suggest.collect_active_on_cell``
with the same dataset arrays as ``sim.pybullet.collection.collect_dataset`` (and its truth keys).

Index letters: T samples, n joints, c cameras, m features.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.learning.suggest import collect_active_on_cell
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.collection import cell_arrays


def collect_active_arrays(cell: PyBulletCell, samples: int, *, seed: int = 0, spread=None, initial: int = 6,
                          tol: float = 0.10, images_dir: str | None = None, progress=None) -> dict:
    """At most ``samples`` samples: ``initial`` ones spread over home +- spread (``learning.suggest.spread_design``),
    then suggested ones over the same box until the predicted held-out error is within ``tol`` of the floor. Keys
    of ``collect_dataset`` plus ``active_rounds`` (R, 2): samples and predicted ratio of each learning round,
    ``active_stopped`` (1 when the rule was met).
    images_dir is not supported here (None)."""
    if images_dir is not None:
        raise DVSError("--images is not supported with --active (collect the images with a plain dvs collect)")
    true_pixels, true_p = [], []

    def on_sample(t, q, pix):
        true_pixels.append(cell.true_pixels())
        true_p.append(cell.marker_corners_world())
        if progress:
            progress(t + 1, samples, 0)

    res = collect_active_on_cell(cell, samples, initial=initial, tol=tol, seed=seed, home=cell.home,
                                 spread=cell.spread if spread is None else spread, on_sample=on_sample)
    ds = res.dataset
    assert ds.joints is not None and ds.pixels is not None
    return {
        **cell_arrays(cell, ds.joints, ds.pixels, None, true_pixels, true_p, 0),
        "active_rounds": np.array([[r["samples"], r["predicted_ratio"]] for r in res.rounds], float),
        "active_stopped": np.asarray(float(res.stopped)),
    }
