"""dvs learn's verdict: exit status 3 and one line when the model does not explain the data."""

import json

import pytest

from durablevs.cli.main import main
from durablevs.sim.zoo import make_zoo_cell, shuffled


@pytest.fixture(scope="module")
def zoo_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("verdict")
    ds = make_zoo_cell("ur5", 2, 1).dataset(24, 1, 0.4)
    good, bad = str(d / "good.npz"), str(d / "shuffled.npz")
    ds.save(good)
    shuffled(ds, 0).save(bad)
    return good, bad


def test_a_good_cell_exits_0_and_the_model_file_has_the_verdict(zoo_data, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["learn", zoo_data[0], "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["explains"] and res["model_written"] and res["fit"]["sigma_px"] < 0.6
    fit = json.loads(out.read_text())["meta"]["fit"]
    assert fit["explains"] and len(fit["per_camera"]) == 2 and fit["outlier_share"] < 0.01


def test_shuffled_joints_exit_3_with_one_line_and_no_model(zoo_data, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["learn", zoo_data[1], "--out", str(out)]) == 3
    err = [ln for ln in capsys.readouterr().err.splitlines() if "does not explain" in ln]
    assert len(err) == 1 and "robust residual scale" in err[0] and "no model written" in err[0]
    assert not out.exists()


def test_allow_poor_fit_writes_the_model_and_still_exits_3(zoo_data, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["learn", zoo_data[1], "--out", str(out), "--json", "--allow-poor-fit"]) == 3
    cap = capsys.readouterr()
    res = json.loads(cap.out)  # --json: the object still goes to stdout
    assert res["explains"] is False and res["model_written"] and res["fit"]["sigma_px"] > 2.0
    assert "written to" in cap.err
    meta = json.loads(out.read_text())["meta"]
    assert meta["fit"]["explains"] is False
    # the alternatives were tried before giving up
    assert meta["start"]["candidates_tried"] >= 2


def test_noise_px_is_checked_and_moves_the_threshold(zoo_data, tmp_path, capsys):
    assert main(["learn", zoo_data[0], "--out", str(tmp_path / "m.json"), "--noise-px", "0"]) == 2
    assert "--noise-px" in capsys.readouterr().err
    # a 0.05 px detector: the 0.4 px noise of the data is now 8x too much
    assert main(["learn", zoo_data[0], "--out", str(tmp_path / "m.json"), "--noise-px", "0.05"]) == 3
    assert not (tmp_path / "m.json").exists()
