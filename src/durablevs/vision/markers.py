"""ArUco markers: the printable images and the one detector used by simulated and real cameras.

Index letters: K markers, m = 4K features, c cameras, H x W images.

Features are ordered by marker id (in the order given by ``marker_ids``), then corner, as in the dataset
format of ``durablevs.io.dataset``. The corner order is OpenCV's: top-left, top-right, bottom-right, bottom-left
of the marker *image* (so it is attached to the marker, not to the camera). Pixel coordinates follow
OpenCV: the centre of the top-left pixel is (0, 0).

Needs OpenCV >= 4.7 (the ``cv2.aruco.ArucoDetector`` class; OpenCV 5.x has the same API).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from durablevs.core.errors import DVSError

DEFAULT_DICTIONARY = "DICT_4X4_50"
CORNERS_PER_MARKER = 4


def _aruco():
    import cv2

    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "ArucoDetector"):
        raise DVSError(f"OpenCV {cv2.__version__} has no cv2.aruco.ArucoDetector; install opencv-python-headless>=4.8")
    return cv2.aruco


def get_dictionary(name: str = DEFAULT_DICTIONARY):
    """The predefined ArUco dictionary called ``name`` (e.g. "DICT_4X4_50")."""
    aruco = _aruco()
    code = getattr(aruco, str(name), None)
    if not str(name).startswith("DICT_") or not isinstance(code, int):
        raise DVSError(f"unknown ArUco dictionary '{name}'; expected a cv2.aruco name such as DICT_4X4_50")
    return aruco.getPredefinedDictionary(code)


def dictionary_bits(name: str = DEFAULT_DICTIONARY) -> int:
    """Number of data bits along one side of a marker (4 for DICT_4X4_*)."""
    return int(get_dictionary(name).markerSize)


def dictionary_size(name: str = DEFAULT_DICTIONARY) -> int:
    return int(get_dictionary(name).bytesList.shape[0])


def marker_image(marker_id: int, bit_px: int = 16, dictionary: str = DEFAULT_DICTIONARY, white_bits: int = 1) -> np.ndarray:
    """The printable marker: (S, S) uint8, black square with ``white_bits`` bits of white margin around it.

    S = bit_px * (bits + 2 + 2 * white_bits): the dictionary's data bits, the one-bit black frame that
    every ArUco marker has, and the white margin the detector needs to find that frame's outline.
    The black square's corners (the detected corners) are at ``white_bits * bit_px`` from the edges.
    """
    aruco = _aruco()
    d = get_dictionary(dictionary)
    if not 0 <= int(marker_id) < dictionary_size(dictionary):
        raise DVSError(f"marker id {marker_id} is not in {dictionary} (ids 0..{dictionary_size(dictionary) - 1})")
    inner = bit_px * (int(d.markerSize) + 2)
    img = aruco.generateImageMarker(d, int(marker_id), inner, borderBits=1)
    pad = white_bits * bit_px
    return np.pad(img, pad, constant_values=255).astype(np.uint8)


def make_detector(dictionary: str = DEFAULT_DICTIONARY):
    """A ``cv2.aruco.ArucoDetector`` with sub-pixel corner refinement (the settings every camera uses)."""
    aruco = _aruco()
    params = aruco.DetectorParameters()
    params.cornerRefinementMethod = aruco.CORNER_REFINE_SUBPIX
    # OpenCV >= 4.8 uses min(cornerRefinementWinSize, relativeCornerRefinmentWinSize * module size) px; its
    # default 0.3 module is ~1.5 px for the 20-40 px markers of a typical cell. Half a module halved the p95
    # corner error on rendered images (docs/simulator.md) and stays inside the black frame (1 module wide).
    params.cornerRefinementWinSize = 5
    if hasattr(params, "relativeCornerRefinmentWinSize"):  # (sic) OpenCV's spelling
        params.relativeCornerRefinmentWinSize = 0.5
    # Candidates closer than this share of their perimeter are merged into one; OpenCV's 0.125 merged
    # neighbouring markers on adjacent faces of a small cube (one of them was then lost). Markers found
    # twice at one place are merged in detect_markers instead.
    params.minMarkerDistanceRate = 0.05
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return aruco.ArucoDetector(get_dictionary(dictionary), params)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3|4) uint8 (RGB or BGR, the detector does not care) -> (H, W) uint8."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    elif img.ndim != 2:
        raise DVSError(f"image must have shape (H, W) or (H, W, 3), found {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


SAME_MARKER_PX = 1.0
"""Two detections of one id whose corners all agree within this many pixels are the same marker."""


def _detect_once(gray: np.ndarray, detector, row: dict, out: np.ndarray, offset: int = 0) -> None:
    corners, found, _ = detector.detectMarkers(gray)
    if found is None or len(found) == 0:
        return
    groups: dict = {}
    for cs, f in zip(corners, np.asarray(found).reshape(-1)):
        groups.setdefault(int(f), []).append(np.asarray(cs, dtype=np.float64).reshape(4, 2) - offset)
    for f, found_corners in groups.items():
        if f not in row or not np.isnan(out[4 * row[f]]).all():
            continue
        first = found_corners[0]
        if all(np.abs(c - first).max() <= SAME_MARKER_PX for c in found_corners[1:]):
            k = row[f]
            out[4 * k : 4 * k + 4] = np.mean(found_corners, axis=0)


RETRY_PAD_PX = 2
"""Padding of the second detection pass (see ``detect_markers``)."""


def detect_markers(image: np.ndarray, marker_ids: Sequence[int], detector=None) -> np.ndarray:
    """Detect ArUco markers in one image -> features (m, 2) float64, m = 4 len(marker_ids), NaN = not found.

    Row ``4 k + j`` is corner j (OpenCV order) of marker ``marker_ids[k]``. Markers not in ``marker_ids``
    are ignored. An id found twice at the same place (within ``SAME_MARKER_PX``) is one marker and its
    corners are averaged; an id found at two different places is ambiguous (a reflection, a second
    printout) and is reported as not found rather than guessed.

    Markers still missing after the first pass are looked for again in the image padded by
    ``RETRY_PAD_PX`` replicated pixels (and the corners shifted back). OpenCV's ArucoDetector (4.8 to 5.x)
    sometimes drops a clearly visible marker and finds it once the image is shifted by two pixels; on the
    simulated cells this second pass recovers about 1% of the in-view markers (docs/simulator.md).
    """
    import cv2

    if detector is None:
        detector = make_detector()
    ids = [int(i) for i in marker_ids]
    out = np.full((CORNERS_PER_MARKER * len(ids), 2), np.nan)
    row = {mid: k for k, mid in enumerate(ids)}
    gray = to_gray(image)
    _detect_once(gray, detector, row, out)
    if np.isnan(out).any():
        pad = RETRY_PAD_PX
        padded = cv2.copyMakeBorder(gray, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        _detect_once(padded, detector, row, out, offset=pad)
    return out
