import json
import os
import subprocess
import sys

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset, load_dataset, save_npz

GOOD = dict(joints=np.zeros((5, 6)), pixels=np.ones((5, 2, 4, 2)))


def _write(tmp_path, name="d.npz", **arrays):
    p = tmp_path / name
    np.savez(p, **arrays)
    return str(p)


BAD_CASES = {
    "missing joints": (dict(pixels=np.ones((5, 2, 4, 2))), "joints"),
    "missing pixels": (dict(joints=np.zeros((5, 6))), "pixels"),
    "joints rank": (dict(joints=np.zeros(5), pixels=np.ones((5, 2, 4, 2))), "joints"),
    "pixels rank": (dict(joints=np.zeros((5, 6)), pixels=np.ones((5, 2, 4))), "pixels"),
    "pixels last axis": (dict(joints=np.zeros((5, 6)), pixels=np.ones((5, 2, 4, 3))), "pixels"),
    "T mismatch": (dict(joints=np.zeros((4, 6)), pixels=np.ones((5, 2, 4, 2))), "rows"),
    "NaN joints": (dict(joints=np.full((5, 6), np.nan), pixels=np.ones((5, 2, 4, 2))), "NaN"),
    "nothing observed": (dict(joints=np.zeros((5, 6)), pixels=np.full((5, 2, 4, 2), np.nan)), "no observed"),
    "half NaN": (dict(joints=np.zeros((5, 6)),
                      pixels=np.where(np.arange(2) == 0, np.nan, 1.0) * np.ones((5, 2, 4, 2))), "both"),
    "intrinsics shape": (dict(**GOOD, intrinsics=np.ones((3, 4))), "intrinsics"),
    "image_size shape": (dict(**GOOD, image_size=np.ones((2, 3))), "image_size"),
    "actions shape": (dict(**GOOD, actions=np.zeros((5, 6))), "actions"),
    "strings": (dict(joints=np.array(["a"] * 5), pixels=np.ones((5, 2, 4, 2))), "numeric"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_datasets_name_the_key(tmp_path, case):
    arrays, word = BAD_CASES[case]
    path = _write(tmp_path, **arrays)
    with pytest.raises(DVSError) as e:
        load_dataset(path)
    msg = str(e.value)
    assert word in msg and "\n" not in msg


def test_not_an_npz_and_missing_file(tmp_path):
    p = tmp_path / "x.npz"
    p.write_text("hello")
    with pytest.raises(DVSError, match="not an .npz"):
        load_dataset(str(p))
    with pytest.raises(DVSError, match="no such file"):
        load_dataset(str(tmp_path / "nope.npz"))


def test_good_dataset_and_atomic_save(tmp_path):
    path = _write(tmp_path, **GOOD, image_size=np.array([[640, 480], [640, 480]]))
    ds = load_dataset(path)
    assert (ds.T, ds.n, ds.c, ds.m) == (5, 6, 2, 4)
    out = tmp_path / "o.npz"
    ds.save(str(out))
    assert load_dataset(str(out)).joints.shape == (5, 6)
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]
    with pytest.raises(DVSError, match="does not exist"):
        save_npz(str(tmp_path / "no" / "dir.npz"), a=np.zeros(1))


def _dvs(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "durablevs.cli", *args], capture_output=True, text=True, cwd=cwd)


def _one_line_error(r):
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dvs: error:"), r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("case", ["missing joints", "T mismatch", "NaN joints", "nothing observed", "pixels rank"])
def test_cli_learn_bad_input_one_line_no_output(tmp_path, case):
    arrays, _ = BAD_CASES[case]
    path = _write(tmp_path, **arrays)
    out = tmp_path / "model.json"
    r = _dvs("learn", path, "--out", str(out))
    _one_line_error(r)
    assert not out.exists()


def test_cli_bad_files_and_models(tmp_path):
    _one_line_error(_dvs("learn", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "m.json")))
    txt = tmp_path / "t.npz"
    txt.write_text("not numpy")
    _one_line_error(_dvs("learn", str(txt), "--out", str(tmp_path / "m.json")))
    data = _write(tmp_path, **GOOD)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"hello": 1}))
    _one_line_error(_dvs("eval", str(bad), data))
    notjson = tmp_path / "nj.json"
    notjson.write_text("{{{")
    _one_line_error(_dvs("predict", str(notjson), data, "--out", str(tmp_path / "p.npz")))
    assert not (tmp_path / "p.npz").exists()
    _one_line_error(_dvs("learn", data))  # missing --out
    _one_line_error(_dvs("synth", "--robot", "nosuch", "--out", str(tmp_path / "s.npz")))
    _one_line_error(_dvs("learn", data, "--out", str(tmp_path / "nodir" / "m.json")))


def test_joint_types_round_trip_and_validation(tmp_path):
    ds = Dataset(np.zeros((3, 4)), np.zeros((3, 1, 4, 2)), joint_types="RRPR")
    ds.save(str(tmp_path / "a.npz"))
    back = load_dataset(str(tmp_path / "a.npz"))
    assert back.joint_types == "RRPR" and back.types == "RRPR" and "joint_types" not in back.extra
    assert back.subset([0]).joint_types == "RRPR"
    assert Dataset(np.zeros((3, 2)), None).types == "RR"
    for bad, msg in (("RRX", "'R' .revolute."), ("RRP", "one letter per joint")):
        np.savez(tmp_path / "b.npz", joints=np.zeros((3, 4)), pixels=np.zeros((3, 1, 4, 2)), joint_types=bad)
        with pytest.raises(DVSError, match=msg):
            load_dataset(str(tmp_path / "b.npz"))
