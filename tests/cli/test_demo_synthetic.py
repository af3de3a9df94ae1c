"""``dvs demo --synthetic`` (the demo without PyBullet): learns on a ``sim.zoo`` cell and reaches its targets,
judged on the true pixels (the observed error cannot go below the 0.4 px observation noise)."""

import json

import pytest

pytest.importorskip("matplotlib")

from durablevs.cli.main import main  # noqa: E402


def test_synthetic_demo_learns_and_reaches_its_targets(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--synthetic", "--env", "ur5", "--out", str(out), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert not s["rendered"] and s["servo"]["judged_on"] == "true pixels"
    t = s["test_error"]
    assert t["learned_mean"] <= 1.1 * t["true_geometry_mean"], t
    assert s["servo"]["targets"] == 3 and s["servo"]["converged"] == 3, s["servo"]
    assert s["servo"]["median_final_px"] < 0.3  # well under the 0.5 px observed-error floor of noisy pixels
    assert (out / "model.json").exists() and (out / "servo.png").exists()
