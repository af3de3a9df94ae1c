"""experiments.franka_sim_demo: the stored demo result rendered into docs/hardware.md, and the held-out errors of
the learned model and the true geometry scored on the same detections."""

import json

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.core.metrics import held_out_errors
from durablevs.experiments.franka_sim_demo import BEGIN, END, render_into, section


def result(readback_max=1.9e-3):
    return {
        "versions": {"franky-control": "2.0.0", "franky-sim": "1.0.4"}, "samples": 50, "test_samples": 20,
        "cameras": 2, "seconds": 480.0, "simulator_gone": True, "passed": readback_max <= 1e-3,
        "config": {"command": "dvs demo --robot franka-sim --json"}, "machine": {"load_average": [3.5, 3.0, 2.0]},
        "readback": {"commands": 250, "asked": 125, "corrections": 125, "max_rad": readback_max, "median_rad": 1.7e-3,
                     "p95_rad": 1.8e-3, "max_rad_per_joint": [3e-4] * 6 + [readback_max], "within_tol_fraction": 0.02},
        "test_error": {"learned_mean": 0.298, "true_geometry_mean": 0.350, "ratio": 0.298 / 0.350, "features": 230,
                       "learned_visible_mean": 0.22, "true_geometry_visible_mean": 0.27, "visible_ratio": 0.22 / 0.27,
                       "visible_features": 196, "unpaired_ratio": 0.298 / 0.27},
        "servo": {"targets": 3, "within_tol": 3, "final_px": [0.12, 0.27, 0.10], "steps": [10, 11, 2]},
        "checks": {"readback": readback_max <= 1e-3, "test_error_ratio": True, "targets": True,
                   "simulator_gone": True},
    }


def test_section_states_each_check_and_marks_misses():
    md = section(result())
    assert ("| held-out error on the same 230 detections, learned / true geometry | <= 1.1 | 0.298 / 0.350 px = "
            "0.851 | yes |") in md
    assert "125 asked positions (250 commands, 125 of them read-back corrections)" in md
    assert "1.90 mrad" in md and "| **no** |" in md  # the read-back miss is shown as one
    assert "3/3" in md and "0.30, 0.30, 0.30, 0.30, 0.30, 0.30, 1.90" in md
    assert "visible: learned 0.220 / true 0.270 px = 0.815" in md and "only for the true geometry, is 1.104" in md
    assert "| **no** |" not in section(result(readback_max=8e-4))
    base = {"command": "dvs demo --env panda --json --out DIR", "servo": {"converged": 3, "targets": 3},
            "test_error": {"learned_mean": 0.307, "true_geometry_mean": 0.359, "ratio": 0.854, "visible_ratio": 0.828,
                           "unpaired_ratio": 1.146}}
    md = section(result(), base, (result(readback_max=8e-4),))
    assert "0.307 / 0.359 px = 0.854 (visible markers only: 0.828; unpaired, as before: 1.146); 3/3 targets" in md
    assert "Run 2 of the same command: read-back worst 0.80 mrad (125 corrections" in md and "all checks: yes" in md


def test_held_out_errors_score_both_on_the_same_detections():
    # 1 sample, 1 camera, 3 features: the third is detected but its marker is not "visible" (a grazing view)
    pixels = np.array([[[[10.0, 10.0], [20.0, 20.0], [30.0, 30.0]]]])
    true_all = pixels + np.array([0.3, 0.0])                # the true geometry: 0.3 px off on every detection
    true_all[0, 0, 2] = [30.0, 31.0]                       # ... and 1 px off on the grazing one
    true_visible = true_all.copy()
    true_visible[0, 0, 2] = np.nan
    pred = pixels + np.array([0.0, 0.2])                   # the learned model: 0.2 px off, also on the grazing one
    e = held_out_errors(pred, pixels, true_all, true_visible)
    assert e["features"] == 3 and e["visible_features"] == 2
    assert e["learned_mean"] == pytest.approx(0.2) and e["true_geometry_mean"] == pytest.approx((0.3 + 0.3 + 1) / 3)
    assert e["ratio"] == pytest.approx(0.2 / (1.6 / 3)) and e["visible_ratio"] == pytest.approx(0.2 / 0.3)
    assert e["unpaired_ratio"] == pytest.approx(0.2 / 0.3)  # every detection over the visible ones only
    pixels[0, 0, 1] = np.nan                                 # a missed detection counts for neither
    e = held_out_errors(pred, pixels, true_all, true_visible)
    assert e["features"] == 2 and e["visible_features"] == 1 and e["true_geometry_mean"] == pytest.approx(0.65)


def test_render_into_replaces_only_the_marked_block(tmp_path):
    js, md, js2 = tmp_path / "r.json", tmp_path / "doc.md", tmp_path / "r2.json"
    js.write_text(json.dumps(result()))
    js2.write_text(json.dumps(result(readback_max=8e-4)))
    md.write_text(f"# head\n\n{BEGIN}\nold numbers\n{END}\n\ntail\n")
    render_into(str(js), str(md))
    text = md.read_text()
    assert text.startswith("# head\n") and text.endswith("\ntail\n") and "old numbers" not in text
    assert section(result()) in text
    render_into(str(js), str(md), None, str(js2))
    assert "Run 2 of the same command" in md.read_text()
    md.write_text("no block here\n")
    with pytest.raises(DVSError, match="no '<!-- franka-sim:begin -->'"):
        render_into(str(js), str(md))
