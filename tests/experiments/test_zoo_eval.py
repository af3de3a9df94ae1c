"""dvs zoo-eval on a tiny configuration: the JSON schema, and the counting (not the learner's accuracy)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from durablevs.cli.main import main as dvs
from durablevs.experiments import zoo_eval as Z


def test_tiny_zoo_eval_writes_the_schema(tmp_path, capsys):
    out = tmp_path / "zoo.json"
    rc = dvs(["zoo-eval", "--families", "planar", "--cameras", "2", "--cells", "1", "--samples", "20",
              "--shuffled", "1", "--targets", "2", "--branch-targets", "1", "--cli-cells", "0", "--jobs", "1",
              "--json", "--out", str(out)])
    assert rc == 0
    printed = json.loads(capsys.readouterr().out)  # --json: one object on stdout, the summaries only
    full = json.loads(out.read_text())
    assert set(printed) == set(full) - {"rows", "shuffled_rows"}
    (s,) = full["summary"]
    assert {"family", "cameras", "cells", "passed", "ratio_median", "ratio_max", "silent_bad",
            "good_flagged_poor", "learn_s_median"} <= set(s)
    assert (s["family"], s["cameras"], s["cells"]) == ("planar", 2, 1)
    (sh,) = full["shuffled"]
    assert sh["datasets"] == 1 and sh["cli_runs"] == 0
    (inf,) = full["inference"]
    assert inf["targets"] == 2 and set(inf) >= {"error_median_px", "error_max_px", "branch_targets", "branch_flagged"}
    (row,) = full["rows"]
    assert row["floor"] > 0 and row["learn_s"] > 0 and len(row["inference"]["errors_px"]) == 2
    assert full["config"]["families"] == ["planar"]
    assert len(row["inference"]["errors_noisy_px"]) == 2
    # the results page's section: the command that reproduces the run, and one verdict per claim
    md = "\n".join(Z.zoo_section(full, full))
    assert Z.zoo_command(full["config"]) in md and "--cells 1 --samples 20" in md
    claims = Z.zoo_checks(full)
    assert any("shuffled" in c["claim"] for c in claims) and all(isinstance(c["holds"], bool) for c in claims)
    assert sum(line.startswith("| planar, 2 cameras") for line in md.splitlines()) == 1


def _row(ratio, explains, family="ur5"):
    return {"family": family, "cameras": 2, "seed": 0, "ratio": ratio, "explains": explains, "error": "",
            "learn_s": 1.0}


def test_learning_summary_counts_silent_failures_and_false_alarms():
    rows = [_row(1.01, True), _row(1.5, None), _row(1.5, False), _row(1.02, False), _row(float("inf"), True)]
    s = Z.summarize_learning(rows)
    assert s["passed"] == 2
    assert s["silent_bad"] == 2  # ratio > 1.2 and no poor-fit verdict (None or True)
    assert s["good_flagged_poor"] == 1
    assert s["verdicts"] == 4


def test_shuffled_summary_counts_poor_fits_and_exit_status_3():
    rows = [dict(_row(9.0, False), poor_fit=True), dict(_row(9.0, True), poor_fit=False)]
    cli = [{"shuffled": True, "exit_status": 3}, {"shuffled": True, "exit_status": 0},
           {"shuffled": False, "exit_status": 0}]
    s = Z.summarize_shuffled(rows, cli)
    assert (s["datasets"], s["poor_fit"], s["cli_runs"], s["cli_status3"]) == (2, 1, 2, 1)


@pytest.mark.parametrize("fit,expect", [
    (None, (None, "")),
    ({"explains": False, "reason": "residual 30x the noise"}, (False, "residual 30x the noise")),
    (SimpleNamespace(explains=True, reason=""), (True, "")),
])
def test_fit_verdict_reads_objects_and_dicts(fit, expect):
    res = SimpleNamespace(fit=fit) if fit is not None else SimpleNamespace()
    assert Z.fit_verdict(res) == expect


def test_a_shuffled_dataset_is_run_and_counted(monkeypatch):
    """run_shuffled learns on the permuted joints; with a verdict saying "poor", the summary counts it."""
    seen = {}

    def fake_learn(ds, seed):
        seen["joints"] = ds.joints
        return SimpleNamespace(fit={"explains": False, "reason": "shuffled"}), 0.1, ""

    monkeypatch.setattr(Z, "_learn", fake_learn)
    r = Z.run_shuffled("ur5", 2, 0, samples=12)
    ds = Z.make_zoo_cell("ur5", 2, 0).dataset(12, 1000, Z.NOISE)
    assert not (seen["joints"] == ds.joints).all()
    assert r["poor_fit"] and Z.summarize_shuffled([r], [])["poor_fit"] == 1


def test_mount_options_reach_the_cell():
    import numpy as np

    even = Z.zoo_cell("ur5", 2, 0, {"markers": 2, "layout": "mixed"})
    odd = Z.zoo_cell("ur5", 2, 1, {"markers": 2, "layout": "mixed"})
    assert even.m == odd.m == 8
    assert odd.info["layout"] == "cube" and even.info["layout"] == "fanned"
    np.testing.assert_allclose(odd.normals_flange, [[0, 0, 1], [1, 0, 0]])  # the cube's bottom, then a side
