"""``dvs task-eval`` end to end, one small trial: learn the flange, learn the block in the gripper (5 views,
features-added), grasp it by servoing, lift it and hold it; the docs section renders the stored result."""

import json

import pytest

pytest.importorskip("pybullet")

from durablevs.cli.main import main  # noqa: E402
from durablevs.experiments.task_eval import section  # noqa: E402
from durablevs.io.model_file import load_model  # noqa: E402


@pytest.mark.sim
@pytest.mark.slow
def test_one_grasp_trial_end_to_end(tmp_path, capsys):
    model = tmp_path / "m.json"
    rc = main(["task-eval", "--task", "grasp", "--trials", "1", "--seed", "1", "--no-baselines", "--samples", "30",
               "--model", str(model), "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["task"] == "grasp" and r["trials"] == 1 and r["successes"] == 1
    assert r["object_events"] == ["features-added"] and r["final_error_mm"]["median"] < 10.0
    groups = load_model(str(model)).meta["groups"]
    assert groups["flange"] == list(range(12)) and groups["object"] == list(range(12, 20))
    r["command"] = "dvs task-eval --task grasp --trials 1"
    md = section({"runs": [r], "intro": "x"})
    assert "| grasp | 1 | 1/1 | - | - |" in md


@pytest.mark.sim
@pytest.mark.slow
def test_one_insert_trial_end_to_end(tmp_path, capsys):
    # the fixture learned in the gripper, the peg into its hole (guarded steps, the spiral search if it touches)
    rc = main(["task-eval", "--task", "insert", "--trials", "1", "--seed", "1", "--no-baselines", "--out",
               str(tmp_path / "r.json"), "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    assert r["successes"] == 1 and r["clearance_mm"] == 1.0 and r["final_error_mm"]["median"] < 1.0
    ours = json.loads((tmp_path / "r.json").read_text())["per_trial"][0]["dvs"]
    assert ours["depth_mm"] >= 20.0 and 0 <= ours["search_tries"] <= 12


def test_task_eval_rejects_bad_input(capsys):
    assert main(["task-eval", "--task", "grasp", "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err
