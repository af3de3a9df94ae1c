"""The scale bench's targets table, its markdown and the merge of separately run parts, from hand-made rows."""

import json

from durablevs.experiments.scale_bench import _summary, merge, section, targets


def _learn(T, sps, rss=600.0):
    return {"row": "learn", "samples": T, "cameras": 2, "features": 12, "seconds": T * sps, "seconds_per_sample": sps,
            "cpu_seconds": T * sps / 2, "cpu_seconds_per_sample": sps / 2, "peak_rss_mb": rss, "ratio": 1.0}


def _online(n, med, rss):
    return {"row": "online", "observations": n, "requested": 10**6, "observe_ms_median": med, "observe_ms_p99": 2.0,
            "normal_observations": n - 10, "observe_cpu_ms_median": med,
            "rss_mb": [[n // 10, 500.0], [n, rss]], "rss_growth_mb_after_10pct": rss - 500.0}


def _res(rows):
    return {"summary": _summary(rows), "rows": rows, "config": {"command": "dvs bench --scale"},
            "machine": {"cpu": "x", "cpus": 2}}


def test_targets_met_and_missed():
    big = {**_learn(500, 0.5, 1500.0), "row": "big_cell", "cameras": 8, "features": 100, "ratio": 1.02}
    ok = _res([_learn(1000, 0.004), _learn(3000, 0.005), _learn(10000, 0.005, 1200.0), big,
               _online(10**6, 0.3, 510.0)])
    assert [met for _, _, met in targets(ok)] == [True] * 6
    # slower per sample at 10^4 (2x), over 60 s, over 2 GB, the big cell at fewer samples, memory growing
    bad = _res([_learn(1000, 0.004), _learn(3000, 0.005), _learn(10000, 0.008, 2500.0), {**big, "samples": 30},
                _online(10**6, 1.5, 700.0)])
    assert [met for _, _, met in targets(bad)] == [False] * 6
    md = section(bad)
    assert md.count("| **no** |") == 6 and "0.030 at 30 samples" not in md and "1.020 at 30 samples" in md
    # a row with an outlier refit: its time is two fits
    rows = [{**_learn(1000, 0.004), "outlier_rounds": 0, "outliers_excluded": 0, "observed_coordinates": 48000},
            {**_learn(10000, 0.008), "outlier_rounds": 1, "outliers_excluded": 1, "observed_coordinates": 480000}]
    md = section(_res(rows))
    assert "1000 2.00, 10000 2.00" in md and "T = 10000: 1 (1 of 240000 observations excluded)" in md
    # rows not run are misses, not passes
    assert [met for _, _, met in targets(_res([_learn(1000, 0.004)]))] == [False] * 6


def test_merge_joins_parts(tmp_path):
    a = {**_res([_learn(1000, 0.004), _learn(10000, 0.004)]), "complete": True}
    a["config"].update(samples=[1000, 10000], big_samples=0, observations=0)
    b = {**_res([_online(10**6, 0.3, 505.0)]), "complete": True}
    b["config"] = {"command": "python -m durablevs.experiments.scale_bench --samples", "samples": [],
                   "big_samples": 0, "observations": 10**6}
    paths = []
    for name, r in (("a.json", a), ("b.json", b)):
        (tmp_path / name).write_text(json.dumps(r))
        paths.append(str(tmp_path / name))
    m = merge(paths)
    assert [r["row"] for r in m["rows"]] == ["learn", "learn", "online"]
    assert m["summary"]["online_observe_ms_median"] == 0.3 and m["summary"]["learn_10k_seconds"] == 40.0
    assert "; " in m["config"]["command"] and m["config"]["observations"] == 10**6 and m["complete"]
    # a row run again by a later part replaces the earlier one, in the earlier one's place
    c = {**_res([_learn(1000, 0.002)]), "complete": True}
    c["config"].update(samples=[1000], big_samples=0, observations=0)
    (tmp_path / "c.json").write_text(json.dumps(c))
    m = merge(paths + [str(tmp_path / "c.json")])
    assert [(r["row"], r["samples"] if "samples" in r else None) for r in m["rows"]] == \
        [("learn", 1000), ("learn", 10000), ("online", None)]
    assert m["rows"][0]["seconds_per_sample"] == 0.002 and m["config"]["replaced"][0]["by_part"] == 2
