"""Datasets: the ``.npz`` format of ../shared/design.md, validated on load, written atomically.

Index letters: T samples, n joints, c cameras, m features (ordered by marker id, then corner).

=============  ==================  ===========================================================
key            shape               meaning
=============  ==================  ===========================================================
joints         (T, n) float64      joint positions, radians (may be absent when actions given)
pixels         (T, c, m, 2)        pixel coordinates; NaN (both coordinates) = not observed
image_size     (c, 2)              optional [width, height] per camera
intrinsics     (c, 4)              optional nominal [fx, fy, cx, cy] (factory values)
actions        (T-1, n)            optional commanded joint deltas
joint_types    str of n letters    optional ``R`` revolute / ``P`` prismatic per joint (default all ``R``;
                                   prismatic joints in metres)
distortion     (c, 5) or (c, 8)    optional nominal OpenCV distortion per camera (plumb_bob k1, k2, p1, p2, k3
                                   / rational_polynomial adds k4, k5, k6): the prior centre of learning
camera_mount   str of c letters    optional ``W`` fixed in the world (default) / ``H`` carried by the end
                                   effector (a wrist camera); ``core.mounts``
feature_mount  str of m letters    optional ``E`` on the end effector (default) / ``W`` fixed in the world
=============  ==================  ===========================================================
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.joint_types import parse_joint_types
from durablevs.core.mounts import camera_letters, feature_letters, parse_camera_mount, parse_feature_mount
from durablevs.io.atomic import atomic_write

OPTIONAL_KEYS = ("image_size", "intrinsics", "actions", "distortion")


@dataclass
class Dataset:
    """A validated dataset. ``pixels`` may be None for joint-only files (``dvs predict`` input)."""

    joints: np.ndarray | None  # (T, n)
    pixels: np.ndarray | None  # (T, c, m, 2)
    image_size: np.ndarray | None = None  # (c, 2)
    intrinsics: np.ndarray | None = None  # (c, 4)
    actions: np.ndarray | None = None  # (T-1, n)
    extra: dict = field(default_factory=dict)  # any other arrays found in the file (kept on save)
    joint_types: str | None = None  # n letters, 'R' revolute / 'P' prismatic; None = all revolute
    distortion: np.ndarray | None = None  # (c, 5) or (c, 8) nominal OpenCV coefficients
    camera_mount: str | None = None  # c letters 'W' world / 'H' hand; None = every camera fixed in the world
    feature_mount: str | None = None  # m letters 'E' end effector / 'W' world; None = every feature on the ee

    @property
    def camera_mounts(self) -> str:
        """The c camera mount letters (all ``W`` when the file gives none)."""
        return camera_letters(self.camera_mount, self.c)

    @property
    def feature_mounts(self) -> str:
        """The m feature mount letters (all ``E`` when the file gives none)."""
        return feature_letters(self.feature_mount, self.m)

    @property
    def mounted(self) -> bool:
        """True when some camera rides on the hand or some feature is fixed in the world."""
        return self.camera_mount is not None or self.feature_mount is not None

    @property
    def distortion8(self) -> np.ndarray | None:
        """The nominal distortion as (c, 8) (zeros appended to plumb_bob's 5), or None."""
        if self.distortion is None:
            return None
        d = np.asarray(self.distortion, dtype=np.float64)
        return np.concatenate([d, np.zeros((d.shape[0], 8 - d.shape[1]))], 1)

    @property
    def types(self) -> str:
        """The joint types, n letters (all ``R`` when the file gives none)."""
        return self.joint_types if self.joint_types is not None else "R" * self.n

    @property
    def T(self) -> int:
        if self.joints is not None:
            return self.joints.shape[0]
        if self.pixels is not None:
            return self.pixels.shape[0]
        assert self.actions is not None, "T needs joints, pixels or actions"
        return self.actions.shape[0] + 1

    @property
    def n(self) -> int:
        rows = self.joints if self.joints is not None else self.actions
        assert rows is not None, "n needs joints or actions"
        return rows.shape[1]

    @property
    def c(self) -> int:
        assert self.pixels is not None, "c needs pixels"
        return self.pixels.shape[1]

    @property
    def m(self) -> int:
        assert self.pixels is not None, "m needs pixels"
        return self.pixels.shape[2]

    @property
    def observed(self) -> np.ndarray:
        """(T, c, m) bool."""
        assert self.pixels is not None, "observed needs pixels"
        return np.isfinite(self.pixels).all(-1)

    def subset(self, idx) -> Dataset:
        idx = np.asarray(idx)
        return Dataset(
            None if self.joints is None else self.joints[idx],
            None if self.pixels is None else self.pixels[idx],
            self.image_size,
            self.intrinsics,
            None,
            {},
            self.joint_types,
            self.distortion,
            self.camera_mount,
            self.feature_mount,
        )

    def save(self, path: str) -> None:
        arrays = {k: v for k, v in self.extra.items()}
        for k in ("joints", "pixels") + OPTIONAL_KEYS:
            v = getattr(self, k)
            if v is not None:
                arrays[k] = v
        if self.joint_types is not None:
            arrays["joint_types"] = np.array(self.joint_types)
        for key in ("camera_mount", "feature_mount"):
            if getattr(self, key) is not None:
                arrays[key] = np.array(getattr(self, key))
        save_npz(path, **arrays)


def save_npz(path: str, **arrays) -> None:
    """Write an npz atomically (see ``io.atomic.atomic_write``)."""
    atomic_write(path, lambda f: np.savez(f, **arrays), "wb", ".npz")


def _array(z, key, path):
    try:
        a = np.asarray(z[key])
    except Exception as e:  # a damaged member
        raise DVSError(f"{path}: key '{key}' could not be read ({e.__class__.__name__})") from None
    if a.dtype == object or not np.issubdtype(a.dtype, np.number):
        raise DVSError(f"{path}: key '{key}' must be numeric, found dtype {a.dtype}")
    return a.astype(np.float64)


def _shape(a, key, path, expected: str, ndim: int):
    if a.ndim != ndim:
        raise DVSError(f"{path}: key '{key}' must have shape {expected}, found shape {tuple(a.shape)}")


def load_dataset(path: str, require_pixels: bool = True, require_joints: bool = True) -> Dataset:
    """Load and validate a dataset file; every problem raises DVSError naming the key and shapes."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DVSError(f"{path}: no such file")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception:
        raise DVSError(f"{path}: not an .npz file (expected numpy arrays 'joints' (T, n) and "
                       "'pixels' (T, c, m, 2))") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise DVSError(f"{path}: not an .npz archive (found a single array)")
    try:
        keys = set(z.files)
    except zipfile.BadZipFile:
        raise DVSError(f"{path}: damaged .npz archive") from None
    joint_types = _joint_types(z, path) if "joint_types" in keys else None
    mounts = {k: _string(z, k, path, example) for k, example in (("camera_mount", "'HW'"), ("feature_mount", "'EEWW'"))
              if k in keys}
    arrays = {k: _array(z, k, path) for k in keys - {"joint_types", "camera_mount", "feature_mount"}}
    joints = arrays.pop("joints", None)
    pixels = arrays.pop("pixels", None)
    image_size = arrays.pop("image_size", None)
    intrinsics = arrays.pop("intrinsics", None)
    actions = arrays.pop("actions", None)
    distortion = arrays.pop("distortion", None)

    if joints is not None:
        _shape(joints, "joints", path, "(T, n)", 2)
        if joints.shape[1] < 1:
            raise DVSError(f"{path}: key 'joints' must have at least one joint column, found shape {joints.shape}")
        if not np.isfinite(joints).all():
            bad = int((~np.isfinite(joints)).any(1).sum())
            raise DVSError(f"{path}: key 'joints' has NaN or inf in {bad} rows; joint positions must be finite")
    if actions is not None:
        _shape(actions, "actions", path, "(T-1, n)", 2)
        if not np.isfinite(actions).all():
            raise DVSError(f"{path}: key 'actions' has NaN or inf; commanded deltas must be finite")
    if joints is None and (require_joints and actions is None):
        raise DVSError(f"{path}: missing key 'joints' (T, n) (or 'actions' (T-1, n)); found keys {sorted(keys)}")
    if pixels is None:
        if require_pixels:
            raise DVSError(f"{path}: missing key 'pixels' (T, c, m, 2); found keys {sorted(keys)}")
    else:
        _shape(pixels, "pixels", path, "(T, c, m, 2)", 4)
        if pixels.shape[3] != 2 or pixels.shape[1] < 1 or pixels.shape[2] < 1:
            raise DVSError(f"{path}: key 'pixels' must have shape (T, c, m, 2), found shape {pixels.shape}")
        if np.isinf(pixels).any():
            raise DVSError(f"{path}: key 'pixels' has inf values; use NaN for features that are not observed")
        half = np.isnan(pixels).any(-1) != np.isnan(pixels).all(-1)
        if half.any():
            raise DVSError(f"{path}: key 'pixels' has {int(half.sum())} features with one NaN coordinate; "
                           "both u and v must be NaN where a feature is not observed")
        if require_pixels and not np.isfinite(pixels).all(-1).any():
            raise DVSError(f"{path}: key 'pixels' has no observed feature (all NaN)")
    T = None
    for key, a, off in (("joints", joints, 0), ("pixels", pixels, 0), ("actions", actions, 1)):
        if a is None:
            continue
        t = a.shape[0] + off
        if T is None:
            T = t
        elif t != T:
            want = "T-1" if off else "T"
            raise DVSError(f"{path}: key '{key}' has {a.shape[0]} rows but the other keys imply {want} = {T - off}")
    if joints is not None and actions is not None and actions.shape[1] != joints.shape[1]:
        raise DVSError(f"{path}: key 'actions' must have shape (T-1, {joints.shape[1]}), found {actions.shape}")
    if T is not None and T < 1:
        raise DVSError(f"{path}: the dataset has no samples (T = 0)")
    c = None if pixels is None else pixels.shape[1]
    for key, a, w in (("image_size", image_size, 2), ("intrinsics", intrinsics, 4)):
        if a is None:
            continue
        if a.ndim != 2 or a.shape[1] != w or (c is not None and a.shape[0] != c):
            exp = f"({c if c is not None else 'c'}, {w})"
            raise DVSError(f"{path}: key '{key}' must have shape {exp}, found shape {a.shape}")
        if not np.isfinite(a).all() or (a[:, :2] <= 0).any():
            what = "width/height" if w == 2 else "focal lengths"
            raise DVSError(f"{path}: key '{key}' must be finite with positive {what}")
    if distortion is not None:
        if distortion.ndim != 2 or distortion.shape[1] not in (5, 8) or (c is not None and distortion.shape[0] != c):
            exp = c if c is not None else "c"
            raise DVSError(f"{path}: key 'distortion' must have shape ({exp}, 5) or ({exp}, 8) (OpenCV plumb_bob "
                           f"or rational_polynomial), found shape {distortion.shape}")
        if not np.isfinite(distortion).all():
            raise DVSError(f"{path}: key 'distortion' must be finite")
    if joint_types is not None:
        n = joints.shape[1] if joints is not None else (actions.shape[1] if actions is not None else None)
        joint_types = parse_joint_types(joint_types, n, f"{path}: key 'joint_types'")
    m = None if pixels is None else pixels.shape[2]
    camera_mount = parse_camera_mount(mounts["camera_mount"], c, f"{path}: key 'camera_mount'") \
        if "camera_mount" in mounts else None
    feature_mount = parse_feature_mount(mounts["feature_mount"], m, f"{path}: key 'feature_mount'") \
        if "feature_mount" in mounts else None
    return Dataset(joints, pixels, image_size, intrinsics, actions, arrays, joint_types, distortion, camera_mount,
                   feature_mount)


def _string(z, key, path, example: str) -> str:
    """The raw string of key ``key`` (a 0-d str array), checked by its parser once the sizes are known."""
    try:
        a = np.asarray(z[key])
    except Exception as e:
        raise DVSError(f"{path}: key '{key}' could not be read ({e.__class__.__name__})") from None
    if a.dtype.kind not in "US" or a.ndim != 0:
        raise DVSError(f"{path}: key '{key}' must be a string such as {example}, found dtype {a.dtype} shape {a.shape}")
    return a.item() if a.dtype.kind == "U" else a.item().decode()


def _joint_types(z, path) -> str:
    """The raw string of key 'joint_types' (checked by ``parse_joint_types`` once n is known)."""
    try:
        a = np.asarray(z["joint_types"])
    except Exception as e:
        raise DVSError(f"{path}: key 'joint_types' could not be read ({e.__class__.__name__})") from None
    if a.dtype.kind not in "US" or a.ndim != 0:
        raise DVSError(f"{path}: key 'joint_types' must be a string such as 'RRPR', found dtype {a.dtype} "
                       f"shape {a.shape}")
    return a.item() if a.dtype.kind == "U" else a.item().decode()
