"""Numpy values to plain JSON types and back: the one JSON encoder of durablevs.

* :func:`to_jsonable`: a whole structure (dicts, lists, tuples, numpy arrays and scalars) to plain Python,
  with NaN -> None and +-inf -> "inf" / "-inf" (strict JSON readers reject NaN and Infinity);
  :func:`from_jsonable_number` is its inverse for one number read back.
* :func:`json_default`: the ``default=`` hook of ``json.dump`` for numpy arrays and scalars (values kept as
  they are: NaN stays NaN, as Python's json writes it).
"""

from __future__ import annotations

import math

import numpy as np


def to_jsonable(o):
    """Plain JSON types (numpy scalars/arrays -> Python; inf/NaN -> strings would break readers, so None)."""
    if isinstance(o, dict):
        return {str(k): to_jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [to_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return to_jsonable(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    return o


def from_jsonable_number(x) -> float:
    """Inverse of :func:`to_jsonable` for a number read back from a results file (None -> NaN, "inf", "-inf")."""
    if x is None:
        return float("nan")
    if x == "inf":
        return float("inf")
    if x == "-inf":
        return float("-inf")
    return float(x)


def json_default(o):
    """``json.dump(..., default=json_default)``: numpy scalars -> Python scalars, arrays -> lists."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))
