"""ArUco markers: the printable images and the one detector used by simulated and real cameras.

Index letters: K markers, m = 4K features, c cameras, H x W images.

Features are ordered by marker id (in the order given by ``marker_ids``), then corner, as in the dataset
format of ``durablevs.io.dataset``. The corner order is OpenCV's: top-left, top-right, bottom-right, bottom-left
of the marker *image* (so it is attached to the marker, not to the camera). Pixel coordinates follow
OpenCV: the centre of the top-left pixel is (0, 0).

Needs OpenCV >= 4.7 (the ``cv2.aruco.ArucoDetector`` class; OpenCV 5.x has the same API).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.atomic import atomic_write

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


def marker_image(
    marker_id: int, bit_px: int = 16, dictionary: str = DEFAULT_DICTIONARY, white_bits: int = 1
) -> np.ndarray:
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


# ---------------------------------------------------------------------------------------------------
# printable sheets at true size (``dvs markers``)

INCH_M = 0.0254
PAGES_M = {"A4": (0.210, 0.297), "letter": (0.2159, 0.2794)}
"""Paper sizes, (width, height) in metres."""
PAGE_MARGIN_M = 0.010
LABEL_M = 0.006
"""Height of the line under each marker that prints its id and size."""


def parse_ids(spec: str) -> list[int]:
    """Marker ids from "0-3", "0,2,5-7" or "4" -> [0, 1, 2, 3], ... (in the order given, each once).

    Raises DVSError (one line) for anything else, an empty list, a repeated id or a descending range."""
    ids: list[int] = []
    for part in str(spec).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise DVSError(f"--ids {spec!r}: expected ids and ranges such as 0-3 or 0,2,5-7") from None
        if a < 0 or b < a:
            raise DVSError(f"--ids {spec!r}: ids are >= 0 and ranges go up (0-3), found {part!r}")
        ids += range(a, b + 1)
    if len(set(ids)) != len(ids):
        raise DVSError(f"--ids {spec!r}: each id once (two markers with one id cannot be told apart)")
    return ids


def sheet_layout(n: int, size_m: float, page: str = "A4") -> list[tuple[int, float, float]]:
    """Where n markers of black-square side ``size_m`` go: [(page index, x, y)] in metres from the page's
    top-left corner to the black square's top-left corner, row by row, as many per page as fit.

    Each marker gets a white quiet zone of a quarter of its side all round (two modules of a 6x6 marker,
    more for 4x4), then a line for its label, inside a ``PAGE_MARGIN_M`` page margin."""
    if page not in PAGES_M:
        raise DVSError(f"--page must be one of {', '.join(PAGES_M)}, found {page!r}")
    W, H = PAGES_M[page]
    quiet = 0.25 * size_m
    cell_w, cell_h = size_m + 2 * quiet, size_m + 2 * quiet + LABEL_M
    biggest = min((W - 2 * PAGE_MARGIN_M) / 1.5, (H - 2 * PAGE_MARGIN_M - LABEL_M) / 1.5)
    if not 0 < size_m <= biggest:  # NaN too
        raise DVSError(
            f"--size must be in (0, {biggest:.3f}] m for an {page} page (black square side with its "
            f"quiet zone), found {size_m}"
        )
    cols = int((W - 2 * PAGE_MARGIN_M) // cell_w)
    rows = int((H - 2 * PAGE_MARGIN_M) // cell_h)
    out = []
    for k in range(n):
        p, r = divmod(k, cols * rows)
        row, col = divmod(r, cols)
        out.append((p, PAGE_MARGIN_M + col * cell_w + quiet, PAGE_MARGIN_M + row * cell_h + quiet))
    return out


def _label(marker_id: int, size_m: float, dictionary: str) -> str:
    return f"id {marker_id}  {size_m * 1000:.1f} mm  {dictionary}"


def _check_ids(ids: Sequence[int], dictionary: str) -> list[int]:
    ids = [int(i) for i in ids]
    if not ids:
        raise DVSError("no marker ids given")
    n = dictionary_size(dictionary)
    bad = [i for i in ids if not 0 <= i < n]
    if bad:
        raise DVSError(f"marker id(s) {bad} are not in {dictionary} (ids 0..{n - 1})")
    return ids


def marker_sheet(
    ids: Sequence[int], size_m: float, dpi: float = 300, page: str = "A4", dictionary: str = DEFAULT_DICTIONARY
) -> list[np.ndarray]:
    """Printable pages of ArUco markers at true size: one (H, W) uint8 image per page at ``dpi``.

    The black square of every marker (the detected corners) is ``size_m`` metres wide, that is
    round(size_m * dpi / 0.0254) pixels; white quiet zone and layout as in ``sheet_layout``; the id, size and
    dictionary are printed small under each marker. Print at 100 % (no "fit to page")."""
    import cv2

    ids = _check_ids(ids, dictionary)
    if not 50 <= dpi <= 2400:
        raise DVSError(f"--dpi must be between 50 and 2400, found {dpi}")
    layout = sheet_layout(len(ids), size_m, page)
    d = get_dictionary(dictionary)
    px = lambda m: int(round(m / INCH_M * dpi))  # noqa: E731
    side = px(size_m)
    if side < int(d.markerSize) + 2:
        raise DVSError(f"--size {size_m} m is {side} px at {dpi} dpi: too small to draw; use a larger --size or --dpi")
    W, H = PAGES_M[page]
    pages = [np.full((px(H), px(W)), 255, np.uint8) for _ in range(layout[-1][0] + 1)]
    scale = max(px(0.0025) / 22.0, 0.3)  # Hershey simplex: about 22 px high at scale 1; text about 2.5 mm high
    for mid, (p, x, y) in zip(ids, layout):
        img = _aruco().generateImageMarker(d, mid, side, borderBits=1)
        r0, c0 = px(y), px(x)
        pages[p][r0 : r0 + side, c0 : c0 + side] = img
        base = r0 + side + px(0.25 * size_m) + px(0.0035)
        cv2.putText(
            pages[p],
            _label(mid, size_m, dictionary),
            (c0, base),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            96,
            max(1, int(round(scale * 1.5))),
            cv2.LINE_AA,
        )
    return pages


def save_marker_sheet(
    path: str,
    ids: Sequence[int],
    size_m: float,
    dpi: float = 300,
    page: str = "A4",
    dictionary: str = DEFAULT_DICTIONARY,
) -> list[str]:
    """Write the sheet: ``.png`` (cv2, one file per page: PATH, or PATH-1.png, PATH-2.png ... when there are
    several) or ``.pdf`` (matplotlib's PDF backend, one page each, vector placement at true size). Returns the
    files written; nothing is written when an argument is bad. DVSError when matplotlib is missing for PDF."""
    import cv2

    ext = os.path.splitext(path)[1].lower()
    if ext not in (".pdf", ".png"):
        raise DVSError(f"--out {path}: expected a .pdf or .png file name")
    ids = _check_ids(ids, dictionary)
    if ext == ".png":
        pages = marker_sheet(ids, size_m, dpi, page, dictionary)
        stem = path[: -len(ext)]
        paths = [path] if len(pages) == 1 else [f"{stem}-{k + 1}.png" for k in range(len(pages))]
        for p, img in zip(paths, pages):
            ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
            atomic_write(p, lambda f, b=buf: f.write(b.tobytes()), "wb", ".png")
        return paths
    try:
        import matplotlib
    except ImportError:
        raise DVSError("PDF output needs matplotlib (pip install 'durablevs[viz]'); or write a .png") from None
    matplotlib.use("Agg")
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    layout = sheet_layout(len(ids), size_m, page)
    W, H = PAGES_M[page]
    d = get_dictionary(dictionary)
    cells = int(d.markerSize) + 2

    def write(f):
        with PdfPages(f) as pdf:
            for p in range(layout[-1][0] + 1):
                fig = Figure(figsize=(W / INCH_M, H / INCH_M))
                for mid, (q, x, y) in zip(ids, layout):
                    if q != p:
                        continue
                    img = _aruco().generateImageMarker(d, mid, 64 * cells, borderBits=1)  # crisp where a viewer smooths
                    ax = fig.add_axes((x / W, 1 - (y + size_m) / H, size_m / W, size_m / H))
                    ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="none", aspect="auto")
                    ax.set_axis_off()
                    fig.text(
                        x / W,
                        1 - (y + 1.25 * size_m + 0.0035) / H,
                        _label(mid, size_m, dictionary),
                        fontsize=6,
                        color="0.35",
                        va="baseline",
                    )
                pdf.savefig(fig)

    atomic_write(path, write, "wb", ".pdf")
    return [path]
