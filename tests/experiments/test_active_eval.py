"""The active / scale evaluations' summaries and markdown from hand-made rows (no learning)."""

from durablevs.experiments.active_eval import merged, needed, section, summarize
from durablevs.experiments.scale_bench import section as scale_section


def _pt(T, ratio, pred):
    return {"samples": T, "error": 0.5 * ratio, "ratio": ratio, "predicted_error": 0.5 * pred,
            "predicted_ratio": pred}


def test_summary_counts_and_section():
    rows = [{"robot": "ur5", "seed": s, "floor": 0.5, "error": "",
             "random": [_pt(6, 2.0, 1.3), _pt(12, 1.09, 1.07), _pt(20, 1.05, 1.04), _pt(50, 1.02, 1.6)],
             "active": [_pt(6, 2.0, 1.3), _pt(8, 1.08, 1.06)]} for s in range(3)]
    for r in rows:
        r["needed_random"] = needed(r["random"], 50)
        r["needed_active"] = needed(r["active"], 30)
    s = summarize(rows)
    assert s["needed_random_median"] == 12 and s["needed_active_median"] == 8
    assert abs(s["active_over_random"] - 8 / 12) < 1e-12
    assert s["at20"]["within20"] == 3 and s["at50"]["within20"] == 0  # 1.6 vs 1.02: 57 % off
    assert needed([_pt(6, 1.5, 1.1)], 30) == 31  # censored
    res = {"summary": {"robots": [s]}, "rows": rows,
           "config": {"command": "dvs active-eval", "cameras": 2, "noise_px": 0.4, "test_samples": 100,
                      "initial": 6}}
    md = section(res)
    assert "| ur5 | 3/3 | 0/3 |" in md  # predicted within 20 % at 20 and 50
    assert "| ur5 | 3 | 12 | 8 | 0.67 | 0.67 | 3 / 0 | 0 / 0 |" in md
    assert s["needed_random_early_median"] == 12 and s["needed_active_early_median"] == 8


def test_parts_run_apart_are_joined_per_cell():
    pred = {"rows": [{"robot": "ur5", "seed": s, "floor": 0.5, "error": "", "seconds": 1.0,
                      "predicted": [_pt(20, 1.05, 1.04), _pt(50, 1.02, 1.6)]} for s in range(2)],
            "config": {"robots": ["ur5"], "cells": 2, "parts": ["predicted"], "command": "A"}}
    act = {"rows": [{"robot": "ur5", "seed": s, "floor": 0.5, "error": "", "seconds": 2.0, "predicted": [],
                     "random": [_pt(12, 1.09, 1.07)], "active": [_pt(8, 1.08, 1.06)], "needed_random": 12,
                     "needed_active": 8 + s} for s in range(2)],
           "config": {"robots": ["ur5"], "cells": 2, "parts": ["active"], "command": "B"}}
    res = merged([pred, act])
    s = res["summary"]["robots"][0]
    assert s["at20"]["within20"] == 2 and s["at50"]["within20"] == 0
    assert s["active_cells"] == 2 and s["needed_active_median"] == 8.5
    assert res["config"]["command"] == "A; B" and len(res["rows"]) == 2
    assert res["rows"][0]["seconds"] == 3.0 and len(res["rows"][0]["predicted"]) == 2
    pred_only = summarize(pred["rows"])
    assert pred_only["active_cells"] == 0 and "needed_random_median" not in pred_only


def test_scale_section_renders_rows_and_failures():
    res = {"config": {"command": "dvs bench --scale"},
           "summary": {"time_per_sample_spread": 1.2, "learn_10k_seconds": 30.0, "learn_10k_peak_rss_mb": 900.0,
                       "big_cell_ratio": 1.03, "online_observe_ms_median": 0.4},
           "rows": [{"row": "learn", "samples": 1000, "cameras": 2, "features": 12, "seconds": 3.0,
                     "seconds_per_sample": 0.003, "peak_rss_mb": 400.0, "ratio": 1.01},
                    {"row": "online", "observations": 1000, "observe_ms_median": 0.4, "observe_ms_p99": 1.0,
                     "rss_mb": [[100, 300.0], [1000, 301.0]]},
                    {"row": "big_cell", "error": "MemoryError"}]}
    md = scale_section(res)
    assert "| learn | 1000 | 2 x 12 | 3.0 | 3.0 ms (nan ms) | 400 | 1.010 |" in md
    assert "failed: MemoryError" in md and "300 -> 301" in md


def test_bound_section_sets_the_bound_against_the_random_median():
    from durablevs.experiments.active_bound import section

    bound = {"config": {"command": "python -m durablevs.experiments.active_bound --robots ur5 --cells 2",
                        "pool": 400, "t_min": 6},
             "summary": {"robots": [{"robot": "ur5", "cells": 2, "needed_bound_median": 9.0, "censored": 0},
                                    {"robot": "iiwa7", "cells": 2, "needed_bound_median": 10.0, "censored": 0}],
                         "target_ratio": 1.1}}
    act = {"summary": {"robots": [{"robot": "ur5", "active_cells": 2, "needed_random_median": 15.0,
                                   "needed_active_median": 10.5}]}}
    text = section(bound, act)
    assert "| ur5 | 2 | 9 | 10.5 | 15 | 0.60 | 0.70 | 9.0 |" in text
    assert "| iiwa7 | 2 | 10 | | | | | |" in text  # no active-eval row for it
    assert "| ur5 | 2 | 9 | | | | | |" in section(bound)
    from durablevs.experiments.active_bound import reference

    bound["reference"] = reference(act, "docs/active.json")  # what --active stores in the JSON
    assert section(bound) == text


def test_merged_keeps_the_active_runs_plan_horizon():
    pred = {"rows": [{"robot": "ur5", "seed": 0, "floor": 0.5, "error": "", "seconds": 1.0,
                      "predicted": [_pt(20, 1.05, 1.04), _pt(50, 1.02, 1.6)]}],
            "config": {"robots": ["ur5"], "cells": 1, "parts": ["predicted"], "command": "A"}}
    act = {"rows": [{"robot": "ur5", "seed": 0, "floor": 0.5, "error": "", "seconds": 2.0, "predicted": [],
                     "random": [_pt(12, 1.09, 1.07)], "active": [_pt(8, 1.08, 1.06)], "needed_random": 12,
                     "needed_active": 8}],
           "config": {"robots": ["ur5"], "cells": 1, "parts": ["active"], "command": "B"}}
    assert merged([pred, act])["config"]["plan_horizon"] == 1  # a run before planning ahead
    act["config"]["plan_horizon"] = 4
    res = merged([pred, act])
    assert res["config"]["plan_horizon"] == 4
    assert "most valuable of the next 4" in section(res)
