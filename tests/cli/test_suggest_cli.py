"""dvs learn --report / --json (predicted accuracy) and dvs suggest, through the CLI entry point."""

import json

import numpy as np
import pytest

from durablevs.cli.main import main


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("suggest")
    assert main(["synth", "--robot", "ur5", "--samples", "20", "--seed", "2", "--out", str(d / "tr.npz")]) == 0
    return d


def test_learn_report_and_json_carry_the_prediction(model_file, capsys):
    d = model_file
    capsys.readouterr()
    assert main(["learn", str(d / "tr.npz"), "--out", str(d / "m.json"), "--json", "--report"]) == 0
    cap = capsys.readouterr()
    out = json.loads(cap.out)
    assert 1.0 < out["predicted"]["ratio"] < 1.3
    assert "information" not in out["predicted"]
    assert "predicted held-out error" in cap.err
    meta = json.load(open(d / "m.json"))["meta"]
    assert np.asarray(meta["predicted"]["information"]).shape[0] == len(meta["predicted"]["free"])


def test_suggest_writes_k_joint_rows_and_rejects_bad_limits(model_file, capsys):
    d = model_file
    if not (d / "m.json").exists():
        assert main(["learn", str(d / "tr.npz"), "--out", str(d / "m.json")]) == 0
    capsys.readouterr()
    assert main(["suggest", str(d / "m.json"), "--pool", "40", "--k", "2", "--out", str(d / "next.npz"),
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["k"] == 2 and out["ratio_after"] < out["ratio_before"]
    assert np.load(d / "next.npz")["joints"].shape == (2, 6)
    assert main(["suggest", str(d / "m.json"), "--limits", "0:1,0:1", "--out", str(d / "x.npz")]) == 2
    assert "--limits" in capsys.readouterr().err
    assert not (d / "x.npz").exists()


def test_suggest_over_a_home_box_and_bad_boxes(model_file, capsys):
    d = model_file
    if not (d / "m.json").exists():
        assert main(["learn", str(d / "tr.npz"), "--out", str(d / "m.json")]) == 0
    q = np.load(d / "tr.npz")["joints"]
    home = q.mean(0)
    args = ["suggest", str(d / "m.json"), "--pool", "40", "--k", "2", "--home", ",".join(f"{v:.6f}" for v in home),
            "--spread", "0.2"]
    assert main(args + ["--out", str(d / "box.npz")]) == 0
    j = np.load(d / "box.npz")["joints"]
    assert j.shape == (2, 6) and (np.abs(j - home) <= 0.2 + 1e-5).all()
    assert main(args + ["--horizon", "4", "--out", str(d / "plan.npz")]) == 0  # 2 of a plan of 4, still in the box
    j = np.load(d / "plan.npz")["joints"]
    assert j.shape == (2, 6) and (np.abs(j - home) <= 0.2 + 1e-5).all()
    capsys.readouterr()
    assert main(args + ["--horizon", "0", "--out", str(d / "y.npz")]) == 2
    assert "--horizon" in capsys.readouterr().err
    assert main(args[:-4] + ["--home", "0,0", "--spread", "0.2", "--out", str(d / "y.npz")]) == 2
    assert "--home" in capsys.readouterr().err
    assert main(args[:-4] + ["--spread", "0.2", "--out", str(d / "y.npz")]) == 2
    assert "go together" in capsys.readouterr().err
    assert not (d / "y.npz").exists()


def test_collect_active_in_pybullet_stops_at_the_budget(tmp_path, capsys):
    pytest.importorskip("pybullet")
    out = tmp_path / "a.npz"
    assert main(["collect", "--env", "ur5", "--active", "--samples", "9", "--initial", "8", "--tol", "0",
                 "--out", str(out), "--json", "--quiet"]) == 0
    d = np.load(out)
    assert d["joints"].shape == (9, 6) and d["pixels"].shape[0] == 9 and d["true_pixels"].shape[0] == 9
    assert d["active_rounds"][:, 0].tolist() == [8.0, 9.0] and float(d["active_stopped"]) == 0.0
    assert main(["collect", "--env", "ur5", "--active", "--samples", "4", "--initial", "6",
                 "--out", str(tmp_path / "b.npz")]) == 2
