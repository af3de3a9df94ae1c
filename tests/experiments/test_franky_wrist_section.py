"""experiments.franky_wrist.section / render_into: the wrist study rendered into docs/hardware.md."""

import json

import pytest

from durablevs.core.errors import DVSError
from durablevs.experiments.franky_wrist import BEGIN, END, main, render_into, section


def result():
    gain = {"kd7": 200.0, "inertia7": 0.0759, "kd_dt_over_I": 2.635, "offset_mrad": [-1.77, 1.76],
            "max_abs_offset_mrad": 1.77}
    row = {"strategy": "none", "what": "no correction", "poses": 25, "worst_rad": 1.81e-3, "median_rad": 1.73e-3,
           "over_tol": 25, "worst_1s_later_rad": 1.82e-3, "over_tol_1s_later": 25,
           "corrections_per_pose": [25, 0, 0, 0], "seconds_per_pose": 1.92}
    return {"config": {"command": "python -m durablevs.experiments.franky_wrist --poses 25 --moves 6 --json"},
            "gains": [gain], "strategies": [row], "machine": {"load_average": [1.8]}, "seconds": 399.0}


def test_section_has_a_row_per_gain_and_per_strategy(tmp_path):
    md = section(result())
    assert "| 200 | 0.0759 | 2.63 | -1.77, +1.76 |" in md
    assert "| no correction | 1.81 | 1.73 | 25/25 | 1.82, 25 | 25 / 0 / 0 / 0 | 1.9 |" in md
    js, doc = tmp_path / "w.json", tmp_path / "doc.md"
    js.write_text(json.dumps(result()))
    doc.write_text(f"a\n{BEGIN}\nold\n{END}\nb\n")
    render_into(str(js), str(doc))
    assert doc.read_text() == f"a\n{BEGIN}\n{md}{END}\nb\n"
    doc.write_text("no block\n")
    with pytest.raises(DVSError, match="no '<!-- franky-wrist:begin -->'"):
        render_into(str(js), str(doc))
    with pytest.raises(DVSError, match="--poses and --moves must be >= 1"):
        main(["--poses", "0"])
