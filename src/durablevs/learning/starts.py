"""Starts of stage a: the nominal intrinsics, then triangulation (two overlapping cameras) or incremental
structure from motion (one camera, or cameras that do not overlap).

Index letters: T samples, c cameras, m features. The stage-b start (POE axis fit -> DH) is ``learning.poe``.
"""

from __future__ import annotations

import logging

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset
from durablevs.learning.sfm import initialise_by_sfm
from durablevs.learning.triangulation_start import StageAInit, initialise_by_triangulation

log = logging.getLogger(__name__)


def starting_intrinsics(ds: Dataset) -> np.ndarray:
    """(c, 4) [fx, fy, cx, cy] to start learning from: the dataset's nominal intrinsics; without them a guess
    from the image size (60 deg horizontal FOV)."""
    if ds.intrinsics is not None:
        return ds.intrinsics.copy()
    if ds.image_size is not None:
        W, H = ds.image_size[:, 0], ds.image_size[:, 1]
        f = W / (2 * np.tan(np.radians(30)))
        return np.stack([f, f, (W - 1) / 2, (H - 1) / 2], 1)
    raise DVSError("the dataset has neither 'intrinsics' (c, 4) nor 'image_size' (c, 2); "
                   "one is needed to start learning")


def initialise_stage_a(pixels: np.ndarray, K0: np.ndarray) -> StageAInit:
    """pixels (T, c, m, 2) with NaN, K0 (c, 4): triangulation when two cameras overlap; otherwise incremental
    structure from motion (one camera)."""
    try:
        return initialise_by_triangulation(pixels, K0)
    except DVSError as e:
        log.info(f"  init: {e}; using single-camera structure from motion")
        return initialise_by_sfm(pixels, K0)
