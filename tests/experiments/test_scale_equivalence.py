"""scale_equivalence.compare from hand-made saved cells (no learning)."""

import json

import numpy as np

from durablevs.experiments.scale_equivalence import CELLS, compare


def _save(path, shift: float, flip_outlier: bool):
    arrays, meta = {}, {"durablevs": str(path)}
    for robot, c, s in CELLS:
        name = f"{robot}-{c}-{s}"
        arrays[f"{name}/dh"] = np.arange(1.0, 25.0).reshape(6, 4) + (shift if name == "ur5-2-0" else 0.0)
        out = np.zeros((50, c, 12), bool)
        out[0, 0, 0] = flip_outlier and name == "scara-3-0"
        arrays[f"{name}/outliers"] = out
        meta[name] = {"dist_models": None, "joint_types": None, "prediction_std_px": 0.1}
    np.savez(path, meta=json.dumps(meta), **arrays)


def test_compare_reports_differences(tmp_path):
    _save(tmp_path / "a.npz", 0.0, False)
    _save(tmp_path / "b.npz", 24e-6, True)
    res = compare(str(tmp_path / "a.npz"), str(tmp_path / "b.npz"))
    rows = {r["cell"]: r for r in res["rows"]}
    assert abs(rows["ur5-2-0"]["max_rel_param_diff"] - 1e-6) < 1e-12 and rows["iiwa7-2-0"]["max_rel_param_diff"] == 0
    assert not rows["scara-3-0"]["same_outliers"] and rows["ur5-2-0"]["same_outliers"]
    assert not res["summary"]["all_same_outliers"] and res["summary"]["all_same_lens_models"]
