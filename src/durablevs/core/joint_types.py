"""Joint types: one letter per joint, ``R`` revolute (radians) / ``P`` prismatic (metres).

The one definition of what a joint-types string may be, used by the dataset and model files, the model and the
CLI; imports neither numpy nor torch, so the file readers stay light.
"""

from __future__ import annotations

from durablevs.core.errors import DVSError

LETTERS = frozenset("RP")


def parse_joint_types(types, n: int | None = None, what: str = "joint_types") -> str:
    """``types`` (a string of R/P letters, any case) -> the upper-case string; DVSError naming ``what`` when a
    letter is not R / P or, with ``n`` given, when there are not n letters."""
    s = str(types).strip().upper()
    if not s or set(s) - LETTERS:
        raise DVSError(f"{what} must be a string of 'R' (revolute) / 'P' (prismatic) letters, one per joint, "
                       f"found {types!r}")
    if n is not None and len(s) != n:
        raise DVSError(f"{what} must have one letter per joint ({n}), found {types!r}")
    return s
