"""ROS ``camera_info`` YAML files read back: the nominal intrinsics and lens distortion a user's camera driver
publishes (``OpenCVCameraRig(camera_info=...)``), and what ``dvs export`` writes (``io.export.camera_info_yaml``).
A few lines of parsing for the keys named in :func:`read_camera_info`: no YAML library needed."""

from __future__ import annotations

import os
import re

import numpy as np

from durablevs.core.errors import DVSError

CAMERA_INFO_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}  # ROS distortion_model -> coefficients


def _yaml_scalar(text: str, key: str):
    m = re.search(rf"^\s*{key}\s*:\s*([^\n#]+)", text, re.M)
    return None if m is None else m.group(1).strip().strip("'\"")


def _yaml_matrix(text: str, key: str, path: str) -> np.ndarray:
    m = re.search(rf"^\s*{key}\s*:(.*?)\bdata\s*:\s*\[([^\]]*)\]", text, re.M | re.S)
    if m is None:
        raise DVSError(f"{path}: camera_info has no '{key}' with a 'data: [...]' list")
    try:
        return np.array([float(x) for x in m.group(2).replace("\n", " ").split(",") if x.strip()])
    except ValueError:
        raise DVSError(f"{path}: camera_info '{key}' data must be numbers") from None


def read_camera_info(path: str) -> dict:
    """A ROS ``camera_info`` YAML file (what ``camera_calibration`` writes and ``dvs export`` reads back) ->
    {"intrinsics": (4,) [fx, fy, cx, cy] from ``camera_matrix``, "distortion": (5,) or (8,) OpenCV coefficients
    from ``distortion_coefficients`` (``distortion_model`` plumb_bob or rational_polynomial; zeros for an
    empty list), "image_size": (2,) [width, height] or None, "model": the distortion model name,
    "camera_name" (or None), "camera_matrix" (3, 3), and "rectification_matrix" (3, 3) / "projection_matrix"
    (3, 4) when present}. Only the keys named here are read (a few lines of parsing: no YAML library
    needed); a missing or malformed one is a one-line DVSError naming the file and key."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            text = f.read()
    except OSError as e:
        raise DVSError(f"{path}: camera_info could not be read ({e.strerror})") from None
    K = _yaml_matrix(text, "camera_matrix", path)
    if K.size != 9 or not np.isfinite(K).all() or K[0] <= 0 or K[4] <= 0:
        raise DVSError(f"{path}: camera_info 'camera_matrix' must hold 9 numbers (3x3, positive fx, fy)")
    model = _yaml_scalar(text, "distortion_model") or "plumb_bob"
    if model not in CAMERA_INFO_MODELS:
        raise DVSError(f"{path}: camera_info distortion_model {model!r} is not supported "
                       f"(expected {' or '.join(CAMERA_INFO_MODELS)})")
    want = CAMERA_INFO_MODELS[model]
    try:
        d = _yaml_matrix(text, "distortion_coefficients", path)
    except DVSError:
        d = np.zeros(0)
    if d.size == 0:
        d = np.zeros(want)
    if d.size not in (4, 5, 8) or d.size > want or not np.isfinite(d).all():
        raise DVSError(f"{path}: camera_info 'distortion_coefficients' must hold {want} numbers for {model}, "
                       f"found {d.size}")
    d = np.concatenate([d, np.zeros(want - d.size)])
    w, h = _yaml_scalar(text, "image_width"), _yaml_scalar(text, "image_height")
    try:
        size = None if w is None or h is None else np.array([float(w), float(h)])
    except ValueError:
        raise DVSError(f"{path}: camera_info image_width / image_height must be numbers") from None
    out = {"intrinsics": np.array([K[0], K[4], K[2], K[5]]), "distortion": d, "image_size": size, "model": model,
           "camera_name": _yaml_scalar(text, "camera_name"), "camera_matrix": K.reshape(3, 3)}
    for key, shape in (("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
        try:
            M = _yaml_matrix(text, key, path)
        except DVSError:
            continue  # optional: durablevs reads only the intrinsics and distortion
        if M.size == shape[0] * shape[1]:
            out[key] = M.reshape(shape)
    return out


# A checkerboard calibration's intrinsics as the prior of learning: relative sigmas of the focal lengths and of the
# principal point (relative to the image size, as ``core.residuals.intrinsics_prior_weights`` reads them)
CAMERA_INFO_SIGMA = (0.003, 0.003)


def with_camera_info(ds, infos: list, names: list[str] | None = None):
    """The dataset ``ds`` with its nominal intrinsics (c, 4) and distortion (c, 5) or (c, 8) replaced by one
    camera_info per camera (``infos``: :func:`read_camera_info` dicts, camera k's at k; ``names`` the files, for
    the messages): the prior centre of learning (``dvs learn --camera-info``; the sigmas are the caller's,
    e.g. :data:`CAMERA_INFO_SIGMA`). A dataset without ``image_size`` takes the files'. One-line DVSError when
    the count differs from the dataset's cameras or a file's image size differs from the dataset's."""
    import dataclasses

    names = names or [f"camera_info {k}" for k in range(len(infos))]
    if len(infos) != ds.c:
        raise DVSError(f"--camera-info: {len(infos)} file(s) for {ds.c} camera(s); give one camera_info per camera, "
                       "comma-separated, in the dataset's camera order")
    size = None if ds.image_size is None else np.asarray(ds.image_size, np.float64).copy()
    for k, (info, name) in enumerate(zip(infos, names)):
        s = info.get("image_size")
        if s is None or not np.any(s):
            continue
        if size is not None and not np.allclose(size[k], s):
            raise DVSError(f"{name}: camera_info image {s[0]:g}x{s[1]:g} but the dataset's camera {k} is "
                           f"{size[k][0]:g}x{size[k][1]:g}")
    if size is None and all(i.get("image_size") is not None and np.all(i["image_size"] > 0) for i in infos):
        size = np.array([i["image_size"] for i in infos], np.float64)
    K = np.array([i["intrinsics"] for i in infos], np.float64)
    width = max(len(i["distortion"]) for i in infos)
    if ds.distortion is not None:
        width = max(width, np.asarray(ds.distortion).shape[1])
    D = np.array([np.concatenate([i["distortion"], np.zeros(width - len(i["distortion"]))]) for i in infos])
    return dataclasses.replace(ds, intrinsics=K, distortion=D, image_size=size)
