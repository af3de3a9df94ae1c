"""The dataset key ``distortion`` and model file version 3 (each camera's lens model and coefficients)."""

import json

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.core.geometry import look_at
from durablevs.core.model import DVSModel
from durablevs.io.dataset import load_dataset, save_npz
from durablevs.io.model_file import load_model, model_to_dict, save_model


def _model(dist):
    rng = np.random.default_rng(1)
    Tc = np.stack([look_at([2, 0.5, 1], [0, 0, 0.3]), look_at([0, 2, 1.2], [0, 0, 0.3])])
    K = np.array([[900.0, 910.0, 640.0, 360.0], [1000.0, 1001.0, 600.0, 400.0]])
    return DVSModel.from_arrays(np.eye(4), rng.normal(size=(3, 4)) * 0.3, rng.normal(size=(4, 3)) * 0.05, K, Tc,
                                dist=dist)


def test_model_file_v3_round_trip_and_old_versions(tmp_path):
    d = np.array([[-0.3, 0.1, 0.001, -0.002, 0.02], [0.0, 0.0, 0.0, 0.0, 0.0]])
    M = _model(d)
    path = str(tmp_path / "m.json")
    save_model(M, path)
    obj = json.load(open(path))
    assert obj["version"] == 4 and obj["distortion"]["models"] == ["plumb_bob", "none"]
    M2 = load_model(path)
    q = np.random.default_rng(0).normal(size=(4, 3))
    assert np.allclose(M2.predict_np(q), M.predict_np(q), atol=1e-9, equal_nan=True)
    assert M2.cameras.dist_models == ["plumb_bob", "none"]
    # a version 2 file (no "distortion") loads as pinholes
    old = model_to_dict(_model(None))
    old["version"] = 2
    del old["distortion"]
    p2 = str(tmp_path / "v2.json")
    json.dump(old, open(p2, "w"))
    assert load_model(p2).params().dist is None
    bad = dict(obj, distortion={"models": ["fisheye", "none"], "coefficients": obj["distortion"]["coefficients"]})
    json.dump(bad, open(p2, "w"))
    with pytest.raises(DVSError, match="distortion"):
        load_model(p2)


def test_dataset_distortion_key(tmp_path):
    px = np.random.default_rng(0).uniform(0, 500, (5, 2, 4, 2))
    q = np.zeros((5, 3))
    p = str(tmp_path / "d.npz")
    save_npz(p, joints=q, pixels=px, distortion=np.zeros((2, 5)))
    ds = load_dataset(p)
    assert ds.distortion.shape == (2, 5) and ds.distortion8.shape == (2, 8)
    ds.save(str(tmp_path / "e.npz"))
    assert load_dataset(str(tmp_path / "e.npz")).distortion.shape == (2, 5)
    for bad in (np.zeros((2, 6)), np.zeros((3, 5)), np.full((2, 8), np.nan)):
        save_npz(p, joints=q, pixels=px, distortion=bad)
        with pytest.raises(DVSError, match="'distortion'"):
            load_dataset(p)


def test_cli_distortion_options_fail_in_one_line(tmp_path, capsys):
    from durablevs.cli.main import main

    assert main(["collect", "--env", "ur5", "--samples", "2", "--distortion", "-0.3,0.1", "--out",
                 str(tmp_path / "d.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--distortion" in err[0]
