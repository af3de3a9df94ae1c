"""Starts of stage a: the nominal intrinsics, then triangulation (two overlapping cameras) or incremental
structure from motion (one camera, or cameras that do not overlap).

Index letters: T samples, c cameras, m features. The stage-b start (POE axis fit -> DH) is ``learning.poe``.

A start can be wrong without failing: on an arm whose joint axes are all parallel the features move in
horizontal planes, the correspondences of a camera pair are nearly coplanar, and the essential matrix may come
out in a wrong basin that stage a cannot leave. :func:`start_degeneracy` names what makes a start suspect
(near-collinear or near-planar point sets, a small baseline, a low inlier share, a single marker, planar
motion), and :func:`stage_a_candidates` lists the alternatives in the order they are tried: the best-connected
pair by the essential matrix (the common case, tried alone when it looks sound), the same pair by the
homography (planar sets), every other usable pair, and per-camera structure from motion.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from functools import partial

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset
from durablevs.learning.sfm import initialise_by_sfm
from durablevs.learning.triangulation_start import StageAInit, camera_pairs, initialise_by_triangulation

log = logging.getLogger(__name__)
# Thresholds of :func:`start_degeneracy`; ratios of singular values of centred point sets.
COLLINEAR_RATIO = 0.1  # s2 / s1 of the structure placed at every sample: below, the points are nearly on a line
PLANAR_RATIO = 0.02  # s3 / s1: below, nearly on a plane
MOTION_PLANAR_RATIO = 0.05  # s3 / s1 of the flange positions: the robot moves in a plane
MIN_BASELINE_OVER_DEPTH = 0.1
MIN_INLIER_SHARE = 0.8  # of the pair's correspondences; with detection noise a sound pose keeps > 95 %
UNCONVERGED = "unconverged"  # not a property of the start: the learner's finding when stage a stops at max_iter
START_FLAGS = ("single_marker", "collinear", "planar", "inliers", "baseline", UNCONVERGED)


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


def _sv_ratios(X: np.ndarray) -> np.ndarray:
    """X (N, 3) -> singular values of the centred points over the largest, (3,)."""
    if len(X) < 3:
        return np.zeros(3)
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    return sv / sv[0] if sv[0] > 0 else np.zeros(3)


def start_degeneracy(init: StageAInit) -> dict[str, str]:
    """What makes a stage-a start suspect (empty: nothing): {finding: short phrase}. Findings: "single_marker",
    "collinear", "planar", "planar_motion", "inliers", "baseline". "planar_motion" is a property of the data
    (an arm whose axes are all parallel always has it), not of the start; it is reported, and
    :data:`START_FLAGS` are the findings that make learning try the alternatives before the first start (with
    :data:`UNCONVERGED`, which the learner adds when stage a from this start stops at its iteration limit)."""
    flags = {}
    ok = init.sample_ok
    if int(init.feature_ok.sum()) <= 4:
        flags["single_marker"] = f"{int(init.feature_ok.sum())} features (a single marker)"
    if ok.sum() >= 3:
        P = (np.einsum("tij,mj->tmi", init.T_world_ee[ok, :3, :3], init.p_ee[init.feature_ok])
             + init.T_world_ee[ok, None, :3, 3]).reshape(-1, 3)
        r = _sv_ratios(P)
        if r[1] < COLLINEAR_RATIO:
            flags["collinear"] = f"near-collinear point set (s2/s1 {r[1]:.3f})"
        elif r[2] < PLANAR_RATIO:
            flags["planar"] = f"near-planar point set (s3/s1 {r[2]:.3f})"
        rm = _sv_ratios(init.T_world_ee[ok, :3, 3])
        if rm[2] < MOTION_PLANAR_RATIO:
            flags["planar_motion"] = f"planar flange motion (s3/s1 {rm[2]:.3f})"
    d = init.diagnostics
    if d.get("inlier_share", 1.0) < MIN_INLIER_SHARE:
        flags["inliers"] = f"{100 * d['inlier_share']:.0f}% inliers of the camera pair's relative pose"
    if d.get("baseline_over_depth", 1.0) < MIN_BASELINE_OVER_DEPTH:
        flags["baseline"] = f"small baseline ({d['baseline_over_depth']:.3f} of the depth)"
    return flags


def stage_a_candidates(pixels: np.ndarray, K0: np.ndarray) -> list[tuple[str, Callable[[], StageAInit]]]:
    """pixels (T, c, m, 2) with NaN, K0 (c, 4) -> [(name, make)]: the stage-a starts in the order to try them;
    ``make()`` builds the start (it may raise DVSError). The first is what :func:`initialise_stage_a` gives."""
    pairs = camera_pairs(pixels)
    out: list[tuple[str, Callable[[], StageAInit]]] = []
    for k, (a, b) in enumerate(pairs):
        out.append((f"triangulation {a}-{b}", partial(initialise_by_triangulation, pixels, K0, pair=(a, b))))
        if k == 0:
            out.append((f"triangulation {a}-{b} (homography)",
                        partial(initialise_by_triangulation, pixels, K0, pair=(a, b), relative_pose="homography")))
    out.append(("structure from motion", partial(initialise_by_sfm, pixels, K0)))
    return out
