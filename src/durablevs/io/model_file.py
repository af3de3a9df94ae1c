"""Model files (.json): ``{"format": "durablevs-model", "version": 4, ...}``, written atomically.

Version 2 adds ``"joint_types"`` (n letters, ``R`` revolute / ``P`` prismatic); version 1 files (no such key)
still load, as all-revolute arms. Version 3 adds each camera's lens distortion: ``"distortion"`` {"models":
c names out of none / radial / plumb_bob / rational, "coefficients": (c, 8) in OpenCV's order k1, k2, p1, p2,
k3, k4, k5, k6}; files of versions 1 and 2 (no such key) load as pinhole cameras. Version 4 adds the mounts
(``core.mounts``): ``"camera_mount"`` (c letters, ``W`` world / ``H`` hand: that camera's ``cam_rotvec`` /
``cam_trans`` are then T_cam_ee) and ``"feature_mount"`` (m letters, ``E`` end effector / ``W`` world: that row of
``p_ee`` is then a world point); older files load as the classic rig (every camera fixed, every feature on the ee).
Unknown optional top-level keys are ignored (room for additions).
Holds n, m, c, the gauge, every parameter as plain lists (rotations as rotation vectors), the optional
image sizes, free-form ``meta`` (learning method, residuals, the learned pixel-noise level) and the optional
``"joint_support"`` (the training joints' mean, covariance, min, max, count: ``core.support``; in memory it is
``model.meta["joint_support"]``; absent in older files).
Optional ``"groups"``: named feature groups (name -> feature indices, e.g. which features are the flange's,
a learned object's, a fixture's: ``durablevs.control.skills``); in memory ``model.meta["groups"]``; absent in
older files, which load without groups.
Other model kinds (the neural baselines) use the same envelope with ``"kind"`` set; the module that
defines a kind registers it with :func:`register_model_kind` (``durablevs.baselines`` registers ``"nn"``
when imported), so this module knows no model class but DVSModel. A file of a kind not registered yet makes
``load_model`` import the package named for that kind in ``KIND_PROVIDERS`` (a plugin lookup by name, the way
entry points work: io stays below the packages that define model classes).
"""

from __future__ import annotations

import importlib
import json
import os
from collections.abc import Callable

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.joint_types import parse_joint_types
from durablevs.core.model import Cameras, DVSModel, FeatureStructure, Kinematics
from durablevs.core.mounts import camera_letters, feature_letters, parse_camera_mount, parse_feature_mount
from durablevs.core.support import META_KEY as SUPPORT_KEY
from durablevs.core.support import JointSupport
from durablevs.io.atomic import write_json_atomic

FORMAT = "durablevs-model"
VERSION = 4
# version 1: no "joint_types" (all revolute); 1 and 2: no "distortion" (pinholes); 1-3: no mounts (classic rig)
READ_VERSIONS = (1, 2, 3, 4)
GROUPS_KEY = "groups"  # optional top-level: named feature groups (flange, object, fixture)

# kind -> from_dict(dict, path) -> model object with .predict_np(q (T, n)) -> (T, c, m, 2) and .to_dict();
# filled by register_model_kind
MODEL_KINDS: dict[str, Callable] = {}
# kind -> the package whose import registers it
KIND_PROVIDERS = {"nn": "durablevs.baselines"}


def register_model_kind(kind: str, from_dict: Callable) -> None:
    """Make ``load_model`` read files with ``"kind": kind`` through ``from_dict(obj: dict, path: str)``.
    The model class writes its own files (``save_model`` calls its ``to_dict()``, which must set the envelope
    ``"format"``, ``"version"`` and ``"kind"``)."""
    if kind == "dvs":
        raise DVSError("model kind 'dvs' is built in")
    MODEL_KINDS[kind] = from_dict


def model_to_dict(model: DVSModel) -> dict:
    k, f, c = model.kinematics, model.features, model.cameras
    lst = lambda t: t.detach().cpu().numpy().tolist()  # noqa: E731
    return {
        "format": FORMAT,
        "version": VERSION,
        "kind": "dvs",
        "n": model.n,
        "m": model.m,
        "c": model.c,
        "gauge": model.gauge,
        "joint_types": model.kinematics.types,
        "camera_mount": camera_letters(c.mount, model.c),
        "feature_mount": feature_letters(f.mount, model.m),
        "parameters": {
            "base_rotvec": lst(k.base_rotvec),
            "base_trans": lst(k.base_trans),
            "dh": lst(k.dh),
            "dh_columns": ["theta_offset", "d", "a", "alpha"],
            "p_ee": lst(f.p_ee),
            "intrinsics": lst(c.K),
            "cam_rotvec": lst(c.rotvec),
            "cam_trans": lst(c.trans),
        },
        "distortion": {"models": list(c.dist_models), "coefficients": lst(c.distortion),
                       "columns": ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"]},
        "image_size": None if model.image_size is None else np.asarray(model.image_size).tolist(),
        "meta": {k: v for k, v in model.meta.items() if k not in (SUPPORT_KEY, GROUPS_KEY)},
        **({SUPPORT_KEY: model.meta[SUPPORT_KEY]} if SUPPORT_KEY in model.meta else {}),
        **({GROUPS_KEY: model.meta[GROUPS_KEY]} if model.meta.get(GROUPS_KEY) else {}),
    }


def save_model(model, path: str) -> None:
    """Write a model file atomically: a DVSModel, or a registered kind's model (its ``to_dict()``)."""
    obj = model.to_dict() if hasattr(model, "to_dict") else model_to_dict(model)
    write_json_atomic(path, obj)


def json_array(x, shape: tuple, path: str, what: str) -> np.ndarray:
    """A value read from a model file -> float64 array of ``shape``, finite; else a one-line DVSError naming
    the file and ``what``."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise DVSError(f"{path}: {what} is not a numeric array") from None
    if a.shape != shape:
        raise DVSError(f"{path}: {what} must have shape {shape}, found {a.shape}")
    if not np.isfinite(a).all():
        raise DVSError(f"{path}: {what} has NaN or inf")
    return a


def _arr(params, key, shape, path):
    if key not in params:
        raise DVSError(f"{path}: model parameter '{key}' is missing")
    return json_array(params[key], shape, path, f"model parameter '{key}'")


def model_from_dict(obj: dict, path: str = "<model>"):
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise DVSError(f"{path}: not a durablevs model file (expected \"format\": \"{FORMAT}\")")
    kind = obj.get("kind", "dvs")
    if obj.get("version") not in READ_VERSIONS:
        raise DVSError(f"{path}: unsupported model version {obj.get('version')!r} "
                       f"(this durablevs reads versions {', '.join(map(str, READ_VERSIONS))})")
    if kind != "dvs":
        if kind not in MODEL_KINDS and kind in KIND_PROVIDERS:
            importlib.import_module(KIND_PROVIDERS[kind])
        if kind not in MODEL_KINDS:
            raise DVSError(f"{path}: unknown model kind {kind!r}")
        return MODEL_KINDS[kind](obj, path)
    try:
        n, m, c = int(obj["n"]), int(obj["m"]), int(obj["c"])
        params = obj["parameters"]
    except (KeyError, TypeError, ValueError):
        raise DVSError(f"{path}: model file lacks n, m, c or parameters") from None
    if min(n, m, c) < 1:
        raise DVSError(f"{path}: n, m, c must be >= 1, found {n}, {m}, {c}")
    types = obj.get("joint_types") if obj.get("version") != 1 else None
    if types is not None:
        types = parse_joint_types(types, n, f'{path}: "joint_types"')
    kin = Kinematics(_arr(params, "dh", (n, 4), path), _arr(params, "base_rotvec", (3,), path),
                     _arr(params, "base_trans", (3,), path), types)
    version = obj.get("version")
    cmount = parse_camera_mount(obj.get("camera_mount"), c, f'{path}: "camera_mount"') if version == 4 else None
    fmount = parse_feature_mount(obj.get("feature_mount"), m, f'{path}: "feature_mount"') if version == 4 else None
    feat = FeatureStructure(_arr(params, "p_ee", (m, 3), path), fmount)
    dist, dist_models = None, None
    if version in (3, 4) and obj.get("distortion") is not None:
        dobj = obj["distortion"]
        if not isinstance(dobj, dict) or "coefficients" not in dobj or "models" not in dobj:
            raise DVSError(f'{path}: "distortion" must be an object with "models" and "coefficients"')
        dist = json_array(dobj["coefficients"], (c, 8), path, 'distortion "coefficients"')
        dist_models = dobj["models"]
        if not isinstance(dist_models, list) or len(dist_models) != c or \
                any(x not in ("none", "radial", "plumb_bob", "rational") for x in dist_models):
            raise DVSError(f'{path}: distortion "models" must be {c} names out of none, radial, plumb_bob, rational')
    cams = Cameras(_arr(params, "intrinsics", (c, 4), path), _arr(params, "cam_rotvec", (c, 3), path),
                   _arr(params, "cam_trans", (c, 3), path), dist, dist_models, cmount)
    image_size = obj.get("image_size")
    if image_size is not None:
        image_size = np.asarray(image_size, dtype=np.float64)
        if image_size.shape != (c, 2):
            raise DVSError(f"{path}: image_size must have shape ({c}, 2), found {image_size.shape}")
    meta = dict(obj.get("meta") or {})
    if obj.get(SUPPORT_KEY) is not None:  # optional (files written before it was recorded have none)
        JointSupport.from_dict(obj[SUPPORT_KEY], n, f"{path}: joint_support")  # validates; kept as plain lists
        meta[SUPPORT_KEY] = obj[SUPPORT_KEY]
    if obj.get(GROUPS_KEY) is not None:  # optional (older files have none)
        meta[GROUPS_KEY] = read_groups(obj[GROUPS_KEY], m, f'{path}: "{GROUPS_KEY}"')
    return DVSModel(kin, feat, cams, gauge=str(obj.get("gauge", "")), image_size=image_size, meta=meta)


def read_groups(groups, m: int, where: str) -> dict:
    """Named feature groups from a file: name -> distinct feature indices in 0..m-1, no feature in two groups."""
    if not isinstance(groups, dict):
        raise DVSError(f"{where} must be an object of name -> feature indices")
    seen: set = set()
    out = {}
    for k, v in groups.items():
        try:
            idx = [int(i) for i in v]
        except (TypeError, ValueError):
            raise DVSError(f"{where}['{k}'] must be a list of feature indices") from None
        if len(set(idx)) != len(idx) or any(i < 0 or i >= m for i in idx) or seen & set(idx):
            raise DVSError(f"{where}['{k}'] must hold distinct feature indices in 0..{m - 1}, each in one group")
        seen |= set(idx)
        out[str(k)] = idx
    return out


def load_model(path: str):
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DVSError(f"{path}: no such file")
    try:
        with open(path) as f:
            obj = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise DVSError(f"{path}: not a JSON file (expected a durablevs model)") from None
    return model_from_dict(obj, path)
