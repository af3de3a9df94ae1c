"""dvs synth on the zoo generator, in process."""

from __future__ import annotations

import json

import numpy as np

from durablevs.cli.main import main as dvs
from durablevs.io.dataset import load_dataset
from durablevs.io.model_file import load_model


def test_synth_writes_a_zoo_scara_with_its_joint_types(tmp_path, capsys):
    out = tmp_path / "s.npz"
    rc = dvs(["synth", "--robot", "scara", "--cameras", "3", "--samples", "8", "--seed", "2", "--markers", "5",
              "--layout", "cube", "--out", str(out), "--json"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert (info["n"], info["m"], info["c"], info["joint_types"]) == (4, 20, 3, "RRPR")
    ds = load_dataset(str(out))
    assert ds.joint_types == "RRPR" and ds.pixels.shape == (8, 3, 20, 2)
    np.testing.assert_allclose(ds.actions, np.diff(ds.joints, axis=0))


def test_true_model_of_a_prismatic_arm_renders_the_synthetic_pixels(tmp_path, capsys):
    out, true = tmp_path / "g.npz", tmp_path / "t.json"
    rc = dvs(["synth", "--robot", "gantry", "--samples", "6", "--noise", "0", "--out", str(out),
              "--true-model-out", str(true)])
    assert rc == 0
    capsys.readouterr()
    ds = load_dataset(str(out))
    model = load_model(str(true))
    assert model.kinematics.types == ds.joint_types and "P" in ds.joint_types
    obs = ds.observed
    assert np.abs(model.predict_np(ds.joints)[obs] - ds.pixels[obs]).max() < 1e-6
