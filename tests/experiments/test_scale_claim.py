"""The scale bench judges its learning-time targets on the figure its JSON names (``summary.time_claim``), and
its merge sends the rows of a merged JSON back to the commands that wrote them (hand-made rows, no learning)."""

import json

from durablevs.experiments.scale_bench import _summary, main, merge, section, targets


def _learn(T, wall_sps, cpu_sps):
    return {"row": "learn", "samples": T, "cameras": 2, "features": 12, "seconds": T * wall_sps,
            "seconds_per_sample": wall_sps, "cpu_seconds": T * cpu_sps, "cpu_seconds_per_sample": cpu_sps,
            "peak_rss_mb": 600.0, "ratio": 1.0}


# a loaded machine: wall time 3x the CPU time at 10^4 (100 s wall, 40 s CPU), 2x at 10^3
ROWS = [_learn(1000, 0.008, 0.004), _learn(3000, 0.008, 0.004), _learn(10000, 0.010, 0.004)]


def _res(rows, claim):
    return {"summary": _summary(rows, claim), "rows": rows, "config": {"command": "bench", "claim": claim},
            "machine": {}}


def test_the_time_targets_follow_the_claim():
    cpu, wall, unnamed = _res(ROWS, "cpu"), _res(ROWS, "wall"), _res(ROWS, None)
    assert cpu["summary"]["time_claim"] == "cpu" and cpu["summary"]["claim_learn_10k_seconds"] == 40.0
    assert abs(cpu["summary"]["claim_time_per_sample_spread"] - 1.0) < 1e-12
    assert [met for _, _, met in targets(cpu)[:2]] == [True, True]  # 1.0x spread, 40 s CPU
    assert [met for _, _, met in targets(wall)[:2]] == [True, False]  # 1.25x spread, 100 s wall
    assert [met for _, _, met in targets(unnamed)[:2]] == [True, False] and "time_claim" not in unnamed["summary"]
    md = section(cpu)
    assert "judged on CPU seconds" in md and "(cpu time, the claim)" in md
    assert "judged on wall seconds (the JSON names no claim)" in section(unnamed)
    slow = ROWS[:2] + [_learn(10000, 0.010, 0.007)]  # 1.75x CPU spread, 70 s CPU
    assert [met for _, _, met in targets(_res(slow, "cpu"))[:2]] == [False, False]


def test_a_merged_json_merges_again_by_command(tmp_path):
    old_learn = {"samples": [1000, 3000, 10000], "big_samples": 500, "observations": 0, "command": "learn+big"}
    online = {"samples": [], "big_samples": 0, "observations": 10**6, "command": "online"}
    again = {"samples": [1000, 3000, 10000], "big_samples": 0, "observations": 0, "command": "learn again"}
    big = {**_learn(500, 3.0, 0.6), "row": "big_cell", "cameras": 8, "features": 100}
    on = {"row": "online", "observations": 10**6, "observe_ms_median": 0.3, "observe_ms_p99": 1.0,
          "rss_mb": [[1, 500.0], [2, 501.0]], "rss_growth_mb_after_10pct": 1.0}
    merged = {"summary": {}, "rows": [*ROWS, big, on], "machine": {"cpu": "x"},
              "config": {"command": "learn+big; online; learn again", "parts": [old_learn, online, again]}}
    path = tmp_path / "scale.json"
    path.write_text(json.dumps(merged))
    new = _res([_learn(1000, 0.004, 0.003), _learn(3000, 0.004, 0.003), _learn(10000, 0.004, 0.003)], "cpu")
    new["config"] = {**again, "command": "learn warm", "claim": "cpu"}
    m = merge([str(path)], [new])
    assert [(r["row"], r["command"]) for r in m["rows"]] == [("learn", "learn warm")] * 3 + [
        ("big_cell", "learn+big"), ("online", "online")]
    assert m["config"]["command"] == "learn+big; online; learn warm"  # the parts whose rows are kept
    assert [p["rows_kept"] for p in m["config"]["parts"]] == [1, 1, 0, 3]
    assert m["summary"]["time_claim"] == "cpu" and m["summary"]["claim_learn_10k_seconds"] == 30.0
    assert m["config"]["claim"] == "cpu" and len(m["config"]["replaced"]) == 3


def test_run_and_merge_is_one_command(tmp_path):
    path, out = tmp_path / "scale.json", tmp_path / "out.json"
    path.write_text(json.dumps({**_res(ROWS, None), "config": {"command": "old", "samples": [1000, 3000, 10000],
                                                                "big_samples": 0, "observations": 0}}))
    argv = ["--samples", "--big-samples", "0", "--observations", "0", "--run", "--merge", str(path),
            "--out", str(out), "--md", str(tmp_path / "s.md")]
    assert main(argv) == 0  # no rows asked: the run adds nothing, the merge keeps the old rows
    m = json.loads(out.read_text())
    assert len(m["rows"]) == 3 and m["config"]["command"] == "old"
    assert m["config"]["merge_command"].endswith(" ".join(argv)) and m["summary"]["time_claim"] == "cpu"
    assert "| learn | 10000 |" in (tmp_path / "s.md").read_text()
