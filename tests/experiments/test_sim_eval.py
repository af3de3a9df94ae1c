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


def test_sim_eval_resolution_focal_and_a_folding_lens(capsys):
    # 1280x720 at the default 45 deg field of view (f = 869 px): k1 = -0.3 folds inside the image
    assert sim_eval.main(["--robots", "ur5", "--distortion=-0.3,0,0,0,0", "--resolution", "1280x720",
                          "--no-learn", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "folds back" in err and "f = 869 px" in err and len(err.strip().splitlines()) == 1
    assert sim_eval.main(["--robots", "ur5", "--resolution", "1280by720", "--no-learn"]) == 2
    assert "--resolution must be WxH" in capsys.readouterr().err
    assert sim_eval.main(["--robots", "ur5", "--focal", "-5", "--no-learn"]) == 2
    assert "--focal must be" in capsys.readouterr().err
    rc = sim_eval.main(["--robots", "ur5", "--distortion=-0.3,0,0,0,0", "--resolution", "1280x720", "--focal",
                        "1200", "--train", "1", "--test", "1", "--no-learn", "--quiet", "--json"])
    assert rc == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    assert row["image_size"] == [1280, 720] and row["true_focal_px"] == [1200.0, 1200.0]
    assert row["true_distortion"][0] == [-0.3, 0.0, 0.0, 0.0, 0.0]
    assert row["lens_shift_px"]["count"] > 0 and row["lens_shift_px"]["max"] > 0.5  # the lens moves the corners
