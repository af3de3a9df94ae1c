"""Before / after tables of the package redesign, from the JSON files beside this script.

    python docs/redesign/compare.py > /tmp/redesign_tables.md

bench_before.json / learning_eval_before*.json: `dvs bench --json` and
`python -m durablevs.experiments.learning_eval --cells 5 --json` on commit b4c75db (before the move);
bench_after.json / learning_eval_after*.json: the same commands on the redesigned package. Each pair ran on the same
2-core machine in the same session; single-query timings move by up to 2x with the VM's speed phases
(`setup.numpy_small_matmul_us` is the probe), so compare ratios, not single rows.
"""

import glob
import json
import os

HERE = os.path.dirname(os.path.abspath(__file__))


def load(name):
    with open(os.path.join(HERE, name)) as f:
        return json.load(f)


def ms(x):
    return "" if x is None else f"{x * 1e3:.4g}"


def bench_table(b0, b1):
    rows = ["| row | ours before (ms) | ours after (ms) | reference before (ms) | reference after (ms) | "
            "speed-up before | speed-up after |", "|---|---|---|---|---|---|---|"]
    for row, q0 in b0["queries"].items():
        q1 = b1["queries"].get(row, {})
        s0, s1 = b0["speedup"].get(row), b1["speedup"].get(row)
        rows.append(f"| {row} | {ms(q0.get('median_s'))} | {ms(q1.get('median_s'))} | "
                    f"{ms(b0['reference'].get(row, {}).get('median_s'))} | "
                    f"{ms(b1['reference'].get(row, {}).get('median_s'))} | "
                    f"{'' if s0 is None else f'{s0:.1f}x'} | {'' if s1 is None else f'{s1:.1f}x'} |")
    for v in b1.get("startup", {}).values():
        if isinstance(v, dict):
            rows.append(f"| start-up: `{v['command']}` | | {ms(v['median_s'])} | | | | |")
    p0, p1 = b0["setup"]["numpy_small_matmul_us"], b1["setup"]["numpy_small_matmul_us"]
    rows.append("")
    rows.append(f"Speed probe (us, before / after each run): before {p0['before']:.2f} / {p0['after']:.2f}, "
                f"after {p1['before']:.2f} / {p1['after']:.2f}.")
    return "\n".join(rows)


def learning_table(pairs):
    head = "| robot | cameras | samples | " + " | ".join(f"{n}: ratio median / max, within, learn s" for n, _ in pairs)
    rows = [head + " |", "|" + "---|" * (3 + len(pairs))]
    runs = [load(f)["summary"] for _, f in pairs]
    for i, s in enumerate(runs[0]):
        cells = []
        for r in runs:
            x = r[i]
            assert (x["robot"], x["cameras"], x["samples"]) == (s["robot"], s["cameras"], s["samples"])
            cells.append(f"{x['ratio_median']:.4f} / {x['ratio_max']:.4f}, {x['cells_within']}/{x['cells']}, "
                         f"{x['learn_s_median']:.2f}")
        rows.append(f"| {s['robot']} | {s['cameras']} | {s['samples']} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def runs_table():
    """runs/bench_{before,after}_K.json: `dvs bench --json --skip learn` (after: also `startup`), four runs each."""
    rows_of = ("forward_full_model", "gradient_full_model", "infer_pose_from_image", "infer_joints_from_pose",
               "infer_joints_from_image")
    out = ["| row | before: range over runs (ms) | after: range over runs (ms) |", "|---|---|---|"]
    runs = {s: [json.load(open(f)) for f in sorted(glob.glob(os.path.join(HERE, "runs", f"bench_{s}_*.json")))]
            for s in ("before", "after")}
    for row in rows_of:
        cells = []
        for s in ("before", "after"):
            v = [b["queries"][row]["median_s"] * 1e3 for b in runs[s]]
            cells.append(f"{min(v):.4f}-{max(v):.4f} ({len(v)} runs)")
        out.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(out)


if __name__ == "__main__":
    print("## dvs bench\n")
    print(bench_table(load("bench_before.json"), load("bench_after.json")))
    print("\n## dvs bench --skip learn, repeated\n")
    print(runs_table())
    print("\n## learning_eval --cells 5\n")
    print(learning_table([("before", "learning_eval_before.json"), ("before, rerun", "learning_eval_before_rerun.json"),
                          ("after", "learning_eval_after.json"), ("after, rerun", "learning_eval_after_rerun.json")]))
