"""dvs bench / reproduce: the JSON contract, tiny runs of Table I, the fast-path kernels and the results page."""

import json
import os

import numpy as np
import pytest

from durablevs import cli
from durablevs.experiments import common, report
from durablevs.experiments import table1 as t1
from durablevs.io.jsonable import to_jsonable


def test_time_call_counts_and_warms_up():
    calls = []
    st = common.time_call(lambda i: calls.append(i), 5, warmup=2)
    assert calls == [0, 1, 0, 1, 2, 3, 4]
    assert st["repeats"] == 5 and 0 <= st["min_s"] <= st["median_s"] <= st["p95_s"]


# ---------------------------------------------------------------------------------------------------
# dvs bench output, read by the results page (the bench's own tests: tests/experiments/test_bench.py)


# ---------------------------------------------------------------------------------------------------
# dvs reproduce table1


@pytest.fixture(scope="module")
def tiny_table1(tmp_path_factory):
    import contextlib
    import io

    out = tmp_path_factory.mktemp("t1")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["reproduce", "table1", "--sizes", "14", "--cells", "1", "--envs", "ur5-synthetic",
                       "--methods", "nn4,nofull,true", "--json", "--out", str(out)])
    assert rc == 0
    return json.loads(buf.getvalue()), out


def test_reproduce_table1_tiny(tiny_table1):
    t, out = tiny_table1
    assert {r["method"] for r in t["rows"]} == {"nn4", "nofull", "true"}
    by = {r["method"]: r for r in t["rows"]}
    assert by["true"]["test_px"]["mean"] == pytest.approx(0.5, abs=0.15)  # the 0.4 px noise floor
    assert by["nofull"]["test_px"]["mean"] < by["nn4"]["test_px"]["mean"]
    assert t["checks"][0]["env"] == "ur5-synthetic" and t["checks"][0]["samples"] == 14
    for f in ("table1.json", "table1.md", "table1_error_vs_samples.png"):
        assert os.path.getsize(out / f) > 0
    md = (out / "table1.md").read_text()
    assert "NN4" in md and "DVS-NoFull" in md and "true model (floor)" in md


def test_table1_markdown_quotes_the_paper():
    rows = []
    for m, v in (("dvs", 0.52), ("true", 0.5), ("nn2", 9.0)):
        rows.append({"env": "ur5-synthetic", "samples": 50, "method": m, "seconds_median": 1.0,
                     "test_px": t1._summary([v, v + 0.02]), "per_cell": [{"test": v}, {"test": v + 0.02}]})
    t = {"config": {"envs": ["ur5-synthetic"], "sizes": [50], "methods": ["nn2", "dvs", "true"], "cells": 2},
         "rows": rows}
    md = t1.table1_markdown(t)
    assert "(13.87)" in md and "(0.64)" in md  # the paper's NN2 and DVS at 50 samples, UR5 (sim)
    c = t1.table1_checks(rows)[0]
    assert c["dvs_within_1.1x_floor"] and c["dvs_5x_better_than_best_nn"] and c["best_nn"] == "nn2"


def test_reproduce_bad_input_is_one_line():
    assert cli.main(["reproduce", "table1", "--envs", "mars"]) == 2
    assert cli.main(["reproduce", "table1", "--methods", "nn1,magic"]) == 2
    assert cli.main(["reproduce", "nothing"]) == 2


def test_failed_fit_is_a_failure_not_a_crash(ur5_cell):
    from durablevs.io.dataset import Dataset

    te = ur5_cell.dataset(5, 3, 0.4)
    bad = Dataset(te.joints[:2], np.full((2, 2, 12, 2), np.nan))
    r = t1.run_method("dvs", bad, te, 0)
    assert r["test"] == float("inf") and "error" in r


# ---------------------------------------------------------------------------------------------------
# the results page, from stored parts (no rerun)


def test_results_page_from_stored_parts(tmp_path, tiny_table1, bench_json):
    t, _ = tiny_table1
    m = common.machine_info()
    store = {"table1": {"data": t, "seconds": 12.0, "command": "dvs reproduce table1 --quick", "quick": True,
                        "machine": m, "date": "2026-01-01 00:00"},
             "table2": {"data": bench_json, "seconds": 3.0, "command": "dvs bench --quick", "quick": True,
                        "machine": m, "date": "2026-01-01 00:00"}}
    (tmp_path / "results.json").write_text(json.dumps(to_jsonable(store)))
    res = report.results_page(str(tmp_path), parts=(), quick_cfg={}, full_cfg={})
    page = open(res["page"]).read()
    assert "## Table I" in page and "## Table II" in page and "took **12 s**" in page
    assert "paper (quoted" in page
    for f in ("table1_error_vs_samples.png", "table2_speed.png"):
        assert os.path.getsize(tmp_path / "figures" / f) > 0

