"""Mounts: which body carries each camera and each feature (issue 20, eye-in-hand and mixed rigs).

``camera_mount``: one letter per camera, ``W`` fixed in the world (default) / ``H`` carried by the end effector
(a wrist camera). ``feature_mount``: one letter per feature, ``E`` on the end effector (default) / ``W`` fixed in
the world (a marker board on the table). None stands for "all default" everywhere.

The parameter arrays keep their shapes; the mount says which frame a row is in:

* ``p_ee[j]`` is the feature in the end-effector frame for ``E`` and in the world (= base) frame for ``W``;
* ``T_cam_world[k]`` is T_cam_world for ``W`` and T_cam_ee (the camera's fixed pose on the flange) for ``H``.

A hand camera k then sees a world feature j at K T_cam_ee inv(T_world_ee(q)) p_world; a fixed camera sees a world
feature, and a hand camera an ee feature, at a constant pixel. The joint (or pose) Jacobian of a pair is
(feature moves) - (camera moves) with the end effector: ``motion_sign``.

Imports numpy only (the dataset and model file readers use the parsers).
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError

CAMERA_LETTERS = frozenset("WH")
FEATURE_LETTERS = frozenset("EW")


def _parse(s, count: int | None, letters: frozenset, default: str, what: str, meaning: str) -> str | None:
    if s is None:
        return None
    t = str(s).strip().upper()
    per = "camera" if default == "W" else "feature"
    if not t or set(t) - letters:
        raise DVSError(f"{what} must be a string of {meaning} letters, one per {per}, found {s!r}")
    if count is not None and len(t) != count:
        raise DVSError(f"{what} must have one letter per {per} ({count}), found {len(t)} in {s!r}")
    return None if set(t) == {default} else t


def parse_camera_mount(s, c: int | None = None, what: str = "camera_mount") -> str | None:
    """``s`` (c letters W/H, any case, or None) -> the upper-case string, None when every camera is ``W``."""
    return _parse(s, c, CAMERA_LETTERS, "W", what, "'W' (fixed in the world) / 'H' (on the hand)")


def parse_feature_mount(s, m: int | None = None, what: str = "feature_mount") -> str | None:
    """``s`` (m letters E/W, any case, or None) -> the upper-case string, None when every feature is ``E``."""
    return _parse(s, m, FEATURE_LETTERS, "E", what, "'E' (on the end effector) / 'W' (fixed in the world)")


def camera_letters(mount: str | None, c: int) -> str:
    """The c letters (all ``W`` for None)."""
    return mount if mount is not None else "W" * c


def feature_letters(mount: str | None, m: int) -> str:
    """The m letters (all ``E`` for None)."""
    return mount if mount is not None else "E" * m


def hand_cameras(mount: str | None, c: int) -> np.ndarray:
    """(c,) bool, True for the cameras carried by the end effector."""
    return np.array([x == "H" for x in camera_letters(mount, c)], dtype=bool).reshape(c)


def world_features(mount: str | None, m: int) -> np.ndarray:
    """(m,) bool, True for the features fixed in the world."""
    return np.array([x == "W" for x in feature_letters(mount, m)], dtype=bool).reshape(m)


def motion_sign(camera_mount: str | None, feature_mount: str | None, c: int, m: int) -> np.ndarray:
    """(c, m) float: +1 where the feature moves with the end effector and the camera does not (the classic pair),
    -1 where the camera moves and the feature does not (a wrist camera on a world feature), 0 where both or neither
    move (the pixel does not depend on the joints)."""
    return (~world_features(feature_mount, m))[None, :].astype(float) - hand_cameras(camera_mount, c)[:, None]
