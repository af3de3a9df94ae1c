"""experiments.franka_sim_demo.section / render_into: the stored demo result rendered into docs/hardware.md."""

import json

import pytest

from durablevs.core.errors import DVSError
from durablevs.experiments.franka_sim_demo import BEGIN, END, render_into, section


def result(readback_max=1.9e-3):
    return {
        "versions": {"franky-control": "2.0.0", "franky-sim": "1.0.4"}, "samples": 50, "test_samples": 20,
        "cameras": 2, "seconds": 480.0, "simulator_gone": True,
        "readback": {"commands": 125, "max_rad": readback_max, "median_rad": 1.7e-3, "p95_rad": 1.8e-3,
                     "max_rad_per_joint": [3e-4] * 6 + [readback_max], "within_tol_fraction": 0.02},
        "test_error": {"learned_mean": 0.298, "true_geometry_mean": 0.281, "ratio": 0.298 / 0.281},
        "servo": {"targets": 3, "within_tol": 3, "final_px": [0.12, 0.27, 0.10], "steps": [10, 11, 2]},
        "checks": {"readback": readback_max <= 1e-3, "test_error_ratio": True, "targets": True,
                   "simulator_gone": True},
    }


def test_section_states_each_check_and_marks_misses():
    md = section(result())
    assert "| held-out error, learned / true geometry | <= 1.1 | 0.298 / 0.281 px = 1.060 | yes |" in md
    assert "1.90 mrad" in md and "| **no** |" in md  # the read-back miss is shown as one
    assert "3/3" in md and "0.30, 0.30, 0.30, 0.30, 0.30, 0.30, 1.90" in md
    assert "| **no** |" not in section(result(readback_max=8e-4))
    base = {"test_error": {"learned_mean": 0.306, "true_geometry_mean": 0.268}, "servo": {"converged": 3, "targets": 3}}
    assert "0.306 / 0.268 px = 1.142; 3/3 targets" in section(result(), base)


def test_render_into_replaces_only_the_marked_block(tmp_path):
    js, md = tmp_path / "r.json", tmp_path / "doc.md"
    js.write_text(json.dumps(result()))
    md.write_text(f"# head\n\n{BEGIN}\nold numbers\n{END}\n\ntail\n")
    render_into(str(js), str(md))
    text = md.read_text()
    assert text.startswith("# head\n") and text.endswith("\ntail\n") and "old numbers" not in text
    assert section(result()) in text
    md.write_text("no block here\n")
    with pytest.raises(DVSError, match="no '<!-- franka-sim:begin -->'"):
        render_into(str(js), str(md))
