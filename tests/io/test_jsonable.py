"""The one JSON encoder of durablevs (io.jsonable) and the atomic writer (io.atomic)."""

import json
import math

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.jsonable import from_jsonable_number, json_default, to_jsonable


def test_to_jsonable_gives_plain_types_and_from_jsonable_number_reads_them_back():
    o = {1: np.float64(2.5), "a": np.arange(3), "t": (np.int64(4), float("nan")), "inf": [np.inf, -np.inf]}
    j = to_jsonable(o)
    assert j == {"1": 2.5, "a": [0, 1, 2], "t": [4, None], "inf": ["inf", "-inf"]}
    assert json.loads(json.dumps(j)) == j
    assert math.isnan(from_jsonable_number(None))
    assert from_jsonable_number("inf") == math.inf and from_jsonable_number("-inf") == -math.inf
    assert from_jsonable_number(3) == 3.0


def test_json_default_is_the_numpy_hook_of_json_dump():
    s = json.dumps({"x": np.array([1.0, 2.0]), "y": np.int32(3)}, default=json_default)
    assert json.loads(s) == {"x": [1.0, 2.0], "y": 3}
    with pytest.raises(TypeError):
        json.dumps({"z": object()}, default=json_default)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    p = tmp_path / "a.json"
    write_json_atomic(str(p), {"k": 1})
    assert json.loads(p.read_text()) == {"k": 1}

    def boom(f):
        f.write("partial")
        raise RuntimeError("stop")

    with pytest.raises(RuntimeError):
        atomic_write(str(tmp_path / "b.txt"), boom, "w")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.json"]
    with pytest.raises(DVSError, match="does not exist"):
        write_json_atomic(str(tmp_path / "no" / "c.json"), {})
