"""The online-recalibration experiments (durablevs.experiments.online_eval): trials, summaries, the figure, the
servo-bump trial and ``dvs online-eval``."""

import json
import types

import pytest

from durablevs.experiments.online_eval import plot, run_trial, servo_bump_trial, summarise

NOISE = 0.4


def test_trial_summary_and_figure(tmp_path, cell, model):
    a = types.SimpleNamespace(samples=4, test_samples=30, noise=NOISE, move_deg=3.0, move_cm=5.0, link_sigma_cm=1.0,
                              alpha=1e-3)
    tr = run_trial("camera-moved", model, cell, cell.dataset(10, 1, NOISE), 11, a)
    assert len(tr["errors"]) == 5 and tr["correct"]
    s = summarise([tr])
    assert s["curve"][0]["ratio_median"] > s["curve"][-1]["ratio_median"]
    plot([s], str(tmp_path / "f.png"))
    assert (tmp_path / "f.png").stat().st_size > 1000


def test_servo_keeps_converging_when_a_camera_is_bumped_mid_run(cell, model):
    a = types.SimpleNamespace(noise=NOISE, move_deg=3.0, move_cm=5.0)
    r = servo_bump_trial(model, cell, 501, a, bump_at=1)
    assert r["online"]["events"] == ["camera-moved"]
    assert r["online"]["final_true_error_px"] < max(0.3, 1.5 * r["no_bump"]["final_true_error_px"])
    assert r["online"]["final_true_error_px"] < r["fixed"]["final_true_error_px"]  # the stale model ends elsewhere
    assert r["online"]["joint_error_rad"] < 0.02


@pytest.mark.slow
def test_online_eval_cli_writes_table_and_figure(tmp_path, capsys):
    from durablevs.cli.main import main

    out = tmp_path / "ev"
    rc = main(["online-eval", "--scenario", "new-marker", "--trials", "1", "--train", "25", "--samples", "3",
               "--test-samples", "20", "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip())
    s = res["summaries"][0]
    assert s["scenario"] == "new-marker" and len(s["curve"]) == 4
    assert (out / "online_eval.png").exists() and (out / "online_new-marker.csv").exists()
