"""The simulator evaluation script, detection part only (learning is covered by the learner's own tests)."""

import json

import pytest

pytest.importorskip("pybullet")

from durablevs.experiments import sim_eval  # noqa: E402

pytestmark = pytest.mark.sim


def test_sim_eval_detection_only(capsys):
    rc = sim_eval.main(["--robots", "xarm6", "--train", "2", "--test", "2", "--no-learn", "--quiet", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    (row,) = out["rows"]
    assert row["env"] == "xarm6" and row["markers_in_view"] > 0
    assert 0.0 <= row["detection_rate"] <= 1.0 and row["corner_error_px"]["mean"] < 1.0


def test_sim_eval_bad_robot(capsys):
    assert sim_eval.main(["--robots", "kuka", "--no-learn"]) == 2
    assert "sim_eval: error" in capsys.readouterr().err
