"""dvs synth --rig hand | mixed (sim/zoo_hand.py), in process."""

from __future__ import annotations

import json

import numpy as np
import pytest

from durablevs.cli.main import main as dvs
from durablevs.io.dataset import load_dataset
from durablevs.io.model_file import load_model


@pytest.mark.parametrize("rig,c", [("hand", 1), ("mixed", 2)])
def test_synth_writes_a_hand_rig(tmp_path, capsys, rig, c):
    out = tmp_path / "h.npz"
    rc = dvs(["synth", "--rig", rig, "--robot", "ur5", "--samples", "6", "--seed", "1", "--markers", "5",
              "--out", str(out), "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    k = info["m"] - 20
    assert (info["c"], info["rig"]) == (c, rig) and k == (0 if rig == "hand" else 12)
    ds = load_dataset(str(out))
    assert ds.pixels.shape == (6, c, info["m"], 2)
    assert (ds.camera_mount, ds.feature_mount) == ("H" + "W" * (c - 1), "E" * k + "W" * 20)


def test_cameras_is_refused_for_a_hand_rig(tmp_path, capsys):
    rc = dvs(["synth", "--rig", "hand", "--cameras", "2", "--out", str(tmp_path / "x.npz")])
    assert rc == 2
    assert "--cameras" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_true_model_of_a_mixed_rig_renders_the_synthetic_pixels(tmp_path, capsys):
    out, true = tmp_path / "m.npz", tmp_path / "t.json"
    rc = dvs(["synth", "--rig", "mixed", "--robot", "iiwa7", "--samples", "6", "--noise", "0", "--out", str(out),
              "--true-model-out", str(true)])
    assert rc == 0
    capsys.readouterr()
    ds = load_dataset(str(out))
    model = load_model(str(true))
    assert (model.camera_mount, model.feature_mount) == (ds.camera_mount, ds.feature_mount)
    obs = ds.observed
    assert np.abs(model.predict_np(ds.joints)[obs] - ds.pixels[obs]).max() < 1e-6
