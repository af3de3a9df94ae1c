"""Datasets from a PyBullet cell: random joint actions around home, detections, and the truth behind them.

Index letters: T samples, n joints, c cameras, m features, H x W images.
"""

from __future__ import annotations

import os

import numpy as np

from durablevs.hardware.collection import any_feature_seen, collect
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.vision.markers import CORNERS_PER_MARKER

# ---------------------------------------------------------------------------------------------------
# data collection


def collect_dataset(cell: PyBulletCell, samples: int, *, seed: int = 0, spread=None, home=None,
                    images_dir: str | None = None, progress=None, floor_clearance: float = 0.02) -> dict:
    """Random joint actions around home -> the arrays of a dataset file (``durablevs.io.dataset`` format) plus truth.

    Keys: ``joints`` (T, n), ``pixels`` (T, c, m, 2) detections (NaN = not found), ``actions`` (T-1, n),
    ``image_size`` (c, 2), ``intrinsics`` (c, 4) *nominal*; for evaluation ``true_pixels`` (T, c, m, 2)
    (analytic projection, NaN where the marker is not ``visibility()``-visible), ``true_p_world`` (T, m, 3),
    ``true_intrinsics`` (c, 4), ``true_T_cam_world`` (c, 4, 4), ``marker_ids`` (K,), and with distorted
    cameras ``true_distortion`` (c, 8) (not the dataset key ``distortion``: learning starts from no nominal
    lens unless the caller adds one).

    Draws whose markers are lost in every camera, or that put a marker corner below ``floor_clearance``
    (z, metres), are redrawn. With ``images_dir`` every image is saved as ``sample{t:04d}_cam{i}.png`` and
    the detections of sample 0 are drawn over its images in ``overlay.png`` (green: detected, red: true).
    """
    true_pixels, true_p = [], []

    def accept(q, pix):
        return any_feature_seen(q, pix) and cell.marker_corners_world()[:, 2].min() > floor_clearance

    def on_sample(t, q, pix):
        true_pixels.append(cell.true_pixels())
        true_p.append(cell.marker_corners_world())
        if images_dir is not None:
            save_sample_images(images_dir, t, cell.last_images, pix, true_pixels[-1])

    if images_dir is not None and not os.path.isdir(images_dir):
        os.makedirs(images_dir)
    got = collect(cell, samples, home=cell.home if home is None else home,
                  spread=cell.spread if spread is None else spread, seed=seed, accept=accept,
                  on_sample=on_sample, progress=progress)
    return cell_arrays(cell, got.joints, got.pixels, got.actions, true_pixels, true_p, got.rejected)


def save_sample_images(images_dir: str, t: int, images: list, pix: np.ndarray, true_pixels: np.ndarray) -> None:
    """Sample t's images (RGB (H, W, 3) per camera) as ``sample{t:04d}_cam{i}.png`` in ``images_dir``; for sample
    0 also ``overlay.png``, its detections ``pix`` (c, m, 2) over the images (green: detected, red: true)."""
    import cv2

    for i, im in enumerate(images):
        cv2.imwrite(os.path.join(images_dir, f"sample{t:04d}_cam{i}.png"), im[..., ::-1])
    if t == 0:
        cv2.imwrite(os.path.join(images_dir, "overlay.png"), overlay(images, pix, true_pixels))


def cell_arrays(cell: PyBulletCell, joints: np.ndarray, pixels: np.ndarray, actions: np.ndarray | None,
                true_pixels: list, true_p: list, redrawn: int) -> dict:
    """The dataset arrays of ``collect_dataset`` from what was collected: joints (T, n), pixels (T, c, m, 2),
    actions (T-1, n), the per-sample truth (T lists of (c, m, 2) and (m, 3)) and the count of redrawn poses;
    the cell adds its image size, nominal intrinsics and its true cameras / markers / lens."""
    return {
        "joints": joints,
        "pixels": pixels,
        "actions": actions if actions is not None else np.diff(joints, axis=0),
        "image_size": cell.image_size.copy(),
        "intrinsics": cell.nominal_intrinsics.copy(),
        "true_pixels": np.stack(true_pixels),
        "true_p_world": np.stack(true_p),
        "true_intrinsics": cell.true_intrinsics.copy(),
        "true_T_cam_world": cell.true_T_cam_world.copy(),
        "marker_ids": np.asarray(cell.marker_ids, dtype=np.float64),
        "redrawn": np.asarray(float(redrawn)),
        **({"true_distortion": cell.true_distortion.copy()} if cell.true_distortion.any() else {}),
    }


def overlay(images, pixels: np.ndarray, true_pixels: np.ndarray | None = None) -> np.ndarray:
    """Cameras side by side (BGR, for cv2.imwrite) with detections (green circles, marker id) and true
    projections (red crosses). images (c, H, W, 3) RGB, pixels / true_pixels (c, m, 2)."""
    import cv2

    tiles = []
    for i, im in enumerate(images):
        bgr = np.ascontiguousarray(im[..., ::-1]).copy()
        if true_pixels is not None:
            for u, v in true_pixels[i]:
                if np.isfinite(u):
                    cv2.drawMarker(bgr, (int(round(u)), int(round(v))), (0, 0, 255), cv2.MARKER_CROSS, 9, 1)
        for j, (u, v) in enumerate(pixels[i]):
            if np.isfinite(u):
                cv2.circle(bgr, (int(round(u)), int(round(v))), 4, (0, 200, 0), 1)
                if j % CORNERS_PER_MARKER == 0:
                    cv2.putText(bgr, str(j // CORNERS_PER_MARKER), (int(u) + 5, int(v) - 5), cv2.FONT_HERSHEY_SIMPLEX,
                                0.5, (0, 160, 0), 1)
        cv2.putText(bgr, f"camera {i}", (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 40), 1)
        tiles.append(bgr)
    return np.concatenate(tiles, axis=1)

