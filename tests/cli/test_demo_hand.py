"""``dvs demo --hand-camera``: bad input is one line; the whole demo (slow) writes its figure and summary."""

import json

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("matplotlib")

from durablevs.cli.main import main  # noqa: E402

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("argv", [["--env", "kuka"], ["--samples", "3"], ["--synthetic"]])
def test_demo_hand_camera_bad_input_is_one_line(tmp_path, capsys, argv):
    rc = main(["demo", "--hand-camera", *argv, "--out", str(tmp_path / "d")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("dvs: error:")


@pytest.mark.slow
def test_demo_hand_camera_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--hand-camera", "--samples", "24", "--test-samples", "3", "--targets", "1",
               "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["hand_camera"] and "hand_camera.png" in summary["files"] and (out / "hand_camera.png").exists()
    assert summary["test_error"]["true_geometry_mean"] < 1.0
    assert summary["geometry"]["worst_ratio"] <= 1.1, summary["geometry"]  # learned / true geometry
    assert summary["servo"]["converged"] == summary["servo"]["targets"] == 1
    from durablevs.io.dataset import load_dataset

    d = load_dataset(str(out / "train.npz"))
    assert d.camera_mounts == "H" and d.T == 24
