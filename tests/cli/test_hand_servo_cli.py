"""``dvs infer`` on a mounted (wrist-camera) model file and ``dvs hand-servo-eval``, in process."""

from __future__ import annotations

import json

import numpy as np

from durablevs.cli.main import main as dvs
from durablevs.core.model import DVSModel
from durablevs.experiments.hand_servo_eval import section
from durablevs.io.model_file import load_model, save_model
from durablevs.sim.zoo_hand import make_hand_cell


def test_infer_on_a_mounted_model_file(tmp_path, capsys):
    cell = make_hand_cell("ur5", 2, "hand")
    model_path, targets, out = tmp_path / "m.json", tmp_path / "t.npz", tmp_path / "j.npz"
    save_model(DVSModel.from_arrays(**cell.true_arrays()), str(model_path))
    assert load_model(str(model_path)).camera_mount == "H"
    q, uv = cell.target_views(3, 5)
    np.savez(targets, pixels=uv, limits=cell.arm.limits)
    assert dvs(["infer", str(model_path), str(targets), "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["targets"] == 3 and info["residual_px"]["max"] < 1e-4
    qi = np.load(out)["joints"]
    assert np.nanmax(np.linalg.norm(cell.project(qi) - uv, axis=-1)) < 1e-4


def test_hand_servo_eval_runs_and_renders(tmp_path, capsys):
    out, md = tmp_path / "r.json", tmp_path / "r.md"
    rc = dvs(["hand-servo-eval", "--robots", "ur5", "--targets", "2", "--cells", "1", "--max-steps", "15",
              "--out", str(out), "--md", str(md), "--quiet", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    r = res["robots"]["ur5"]
    assert set(r["methods"]) == {"dvs", "ibvs-hand"} and r["targets"] == 2
    assert r["inference"]["exact_views_px"]["median"] < 1e-3
    assert json.loads(out.read_text()) == res
    assert md.read_text() == section(res) and "| ur5 |" in section(res)


def test_hand_servo_eval_refuses_bad_counts(capsys):
    assert dvs(["hand-servo-eval", "--targets", "0"]) == 2
    assert "--targets" in capsys.readouterr().err
