"""``dvs task-eval`` end to end, one small trial: learn the flange, learn the block in the gripper (5 views,
features-added), grasp it by servoing, lift it and hold it; the docs section renders the stored result."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from durablevs.cli.main import main  # noqa: E402
from durablevs.control import skills  # noqa: E402
from durablevs.experiments import task_eval as te  # noqa: E402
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
    assert ours["depth_mm"] >= 20.0 and 0 <= ours["search_tries"] <= te.INSERT_SEARCH_TRIES


def test_task_eval_rejects_bad_input(capsys):
    assert main(["task-eval", "--task", "grasp", "--trials", "0"]) == 2
    assert "--trials" in capsys.readouterr().err


class _Contact:
    """A robot whose guarded steps all stop on a contact (a peg that never finds the hole)."""

    n_joints = 7

    def __init__(self):
        self.guarded = 0

    def read_joints(self):
        return np.zeros(7)

    def joint_torques(self):
        return np.zeros(7)

    def move_joints(self, q, speed=0.6, guard_nm=None):
        self.guarded += guard_nm is not None
        return guard_nm is not None


def _square_model():
    corners = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    return SimpleNamespace(features=SimpleNamespace(p_ee=torch.as_tensor(corners)))


def test_step_in_takes_the_given_spiral(monkeypatch):
    # the search retries once per spiral offset after the first (none), then gives up; the default spiral has
    # SEARCH_TRIES, the wider one of the insert INSERT_SEARCH_TRIES
    laterals = []
    monkeypatch.setattr(skills, "offset_group", lambda model, idx, off: laterals.append(off) or model)
    monkeypatch.setattr(skills, "joints_for_group", lambda model, uv, q0, limits: (q0, 0.0))
    for spiral, tries in ((None, skills.SEARCH_TRIES),
                          (skills.spiral_offsets(te.INSERT_SEARCH_TRIES, te.INSERT_SEARCH_STEP_M),
                           te.INSERT_SEARCH_TRIES)):
        robot, res = _Contact(), skills.SkillResult()
        skills.step_in(robot, _square_model(), [0, 1, 2, 3], None, np.array([0.0, 0, 1]), [0.005, 0.0], 1.0,
                        None, res, None, spiral=spiral)
        assert res.search_tries == tries and robot.guarded == tries + 1
        assert res.reason == "no way in found by the search"
    radius = np.linalg.norm(skills.spiral_offsets(te.INSERT_SEARCH_TRIES, te.INSERT_SEARCH_STEP_M), axis=1)
    assert radius.max() > 1.7e-3 and np.linalg.norm(skills.spiral_offsets(), axis=1).max() < 0.9e-3


def test_relearn_after_bump_observes_until_the_last_change_has_its_samples(monkeypatch):
    # the cameras of the learner's events are kept in S["relearned"]; a change taken late in the batch gets
    # `samples` observations after its alarm, one pending is decided first; an insert trial takes the insert's spiral
    class Learner:
        model = SimpleNamespace(m=12, meta={})

        def __init__(self, change_at, suspect_until=-1):
            self.t, self.change_at, self.suspect_until = 0, change_at, suspect_until

        state = property(lambda self: "suspect" if self.t <= self.suspect_until else "active")

        def observe(self, q, px):
            self.t += 1
            if self.t - 1 in self.change_at:
                return SimpleNamespace(kind="camera-moved", cameras=[0], detected_at=self.t - 1)
            return None

    cell = SimpleNamespace(n_joints=7, n_cameras=2, command_joints=lambda q: None, read_joints=lambda: np.zeros(7),
                           observe=lambda: np.zeros((2, 12, 2)))
    for learner, n in ((Learner({0}), 4), (Learner({0, 3}), 7), (Learner({0}, suspect_until=5), 6),
                       (Learner({0, 3}), 5)):
        model = SimpleNamespace(m=12, meta={"groups": {"flange": list(range(12))}})
        S = {"cell": cell, "learner": learner, "model": model, "q_mid": np.zeros(7), "home": np.zeros(7)}
        extra = 1 if n == 5 else 24
        kinds = te.relearn_after_bump(S, np.random.default_rng(0), samples=4, extra=extra)
        assert learner.t == n and kinds == ["camera-moved"] * len(learner.change_at) and S["relearned"] == {0}
    called = []
    monkeypatch.setattr(te, "metres_per_unit", lambda model, flange, size: 0.5)
    monkeypatch.setattr(te, "approach", lambda *a, **kw: called.append((a, kw)) or skills.SkillResult(
        reason="object not seen"))
    S.update(task="insert", name="fixture", up_ee=np.array([0.0, 0.0, 1.0]), unit_m=1.0)
    assert te.trial_dvs(S, np.eye(4))["reason"] == "object not seen" and len(called) == 1
    (args, kw), = called
    # the insert's longer spiral, on the model's unit as it is now (not the setup's), finishing on joints
    assert args[5] == 0.5 and kw["finish_on_joints"] and kw["servo_down_to"] == te.INSERT_SERVO_DOWN_TO
    np.testing.assert_array_equal(kw["spiral"], skills.spiral_offsets(te.INSERT_SEARCH_TRIES, te.INSERT_SEARCH_STEP_M))


def test_section_marks_superseded_rows():
    row = {"command": "dvs task-eval --task insert --trials 1", "task": "insert", "clearance_mm": 1.0, "bump": True,
           "trials": 1, "successes": 0, "baseline_successes": None, "open_loop_successes": None,
           "final_error_mm": {"median": 1.0, "p95": 1.0}, "seconds": 3.0, "commit": "aaaaaaa"}
    md = section({"runs": [dict(row, superseded_by="bbbbbbb"), dict(row, commit="bbbbbbb")]})
    assert "| aaaaaaa (superseded by bbbbbbb) |" in md and "| bbbbbbb |" in md
