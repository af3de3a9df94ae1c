"""Learning accuracy on synthetic cells: learned-model test error vs the true model's, per robot.

``python -m durablevs.experiments.learning_eval [--cells 20] [--samples 50 20] [--structure snap] [--json]
[--out FILE]``

For each robot (ur5, xarm6, iiwa7), camera count (2, 3) and training size, learns on ``cells`` random
cells (0.4 px noise) and evaluates on 100 held-out samples of the same cell. The ratio is
mean test error of the learned model / mean test error of the true model (the noise floor).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.experiments.common import progress_to_stderr
from durablevs.io.jsonable import from_jsonable_number as num
from durablevs.learning.learn import learn
from durablevs.sim.synthetic import make_synthetic_cell

log = logging.getLogger(__name__)

TARGETS = {50: 1.05, 20: 1.2}


def run_cell(robot, cameras, seed, samples, noise=0.4, method="dvs", snap_structure=None):
    cell = make_synthetic_cell(robot, cameras, seed)
    tr = cell.dataset(samples, 1000 + seed, noise)
    te = cell.dataset(100, 2000 + seed, noise)
    t = time.perf_counter()
    try:
        res = learn(tr, method=method, seed=seed, snap_structure=snap_structure)
        secs = time.perf_counter() - t
        e = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
    except Exception as ex:  # a failed cell counts as a failure, not a crash of the table
        secs, e = time.perf_counter() - t, float("inf")
        log.warning(f"  cell {robot}/{cameras}/{seed}: {ex}")
    floor = error_stats(cell.true_model().predict_np(te.joints), te.pixels)["mean"]
    return {
        "robot": robot,
        "cameras": cameras,
        "seed": seed,
        "samples": samples,
        "test_error": e,
        "floor": floor,
        "ratio": e / floor,
        "seconds": secs,
    }


def summarize(robot, cameras, samples, rs) -> dict:
    """One summary row over the cells ``rs`` (rows of ``run_cell``) of one configuration."""
    rat = np.array([r["ratio"] for r in rs])
    tgt = TARGETS.get(samples, 1.05)
    return {
        "robot": robot,
        "cameras": cameras,
        "samples": samples,
        "cells": len(rs),
        "floor_px": float(np.mean([r["floor"] for r in rs])),
        "test_px": float(np.mean([r["test_error"] for r in rs])),
        "ratio_median": float(np.median(rat)),
        "ratio_max": float(rat.max()),
        "target": tgt,
        "cells_within": int((rat <= tgt).sum()),
        "learn_s_median": float(np.median([r["seconds"] for r in rs])),
    }


# ---------------------------------------------------------------------------------------------------
# the `dvs reproduce learning` part of the results page


def learning(cells: int = 10, samples=(50, 20), robots=("ur5", "xarm6", "iiwa7"), cameras=(2, 3)) -> dict:
    """Learned / true-model test error ratio per robot, camera count and training size (``run_cell`` per cell)."""
    t0 = time.perf_counter()
    rows, summary = [], []
    for T in samples:
        for robot in robots:
            for c in cameras:
                rs = [run_cell(robot, c, s, T) for s in range(cells)]
                for r in rs:
                    log.info(
                        f"  learning {robot} c={c} T={T} cell {r['seed']}: ratio {r['ratio']:.3f} "
                        f"({r['seconds']:.1f} s)"
                    )
                rows += rs
                summary.append(summarize(robot, c, T, rs))
    return {
        "summary": summary,
        "rows": rows,
        "seconds": time.perf_counter() - t0,
        "config": {"cells": cells, "samples": list(samples), "robots": list(robots), "cameras": list(cameras)},
    }


def learning_markdown(r: dict) -> str:
    lines = [
        "| robot | cameras | train samples | floor (px) | learned (px) | ratio median | ratio max | cells within "
        "target | learn time median (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in r["summary"]:
        lines.append(
            f"| {s['robot']} | {s['cameras']} | {s['samples']} | {num(s['floor_px']):.3f} | "
            f"{num(s['test_px']):.3f} | {num(s['ratio_median']):.3f} | {num(s['ratio_max']):.3f} | "
            f"{s['cells_within']}/{s['cells']} (<= {s['target']}x) | {num(s['learn_s_median']):.2f} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=20)
    ap.add_argument("--samples", type=int, nargs="+", default=[50, 20])
    ap.add_argument("--robots", nargs="+", default=["ur5", "xarm6", "iiwa7"])
    ap.add_argument("--cameras", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--method", default="dvs")
    ap.add_argument(
        "--structure",
        choices=["free", "snap"],
        default="free",
        help="snap: learn with the kinematic-structure step (learn.snap_kinematic_structure)",
    )
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", help="also write the JSON rows to this file")
    a = ap.parse_args(argv)
    progress_to_stderr(log)
    rows, summary = [], []
    for T in a.samples:
        for robot in a.robots:
            for c in a.cameras:
                rs = []
                for s in range(a.cells):
                    r = run_cell(robot, c, s, T, method=a.method, snap_structure=a.structure == "snap")
                    rs.append(r)
                    log.info(f"  {robot} c={c} T={T} cell {s}: ratio {r['ratio']:.3f} ({r['seconds']:.2f} s)")
                rows += rs
                summary.append(summarize(robot, c, T, rs))
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"summary": summary, "rows": rows}, f, indent=1)
    if a.json:
        print(json.dumps({"summary": summary}))
        return 0
    print(
        "| robot | cameras | train samples | floor (px) | learned (px) | ratio median | ratio max | cells within "
        "target | learn time median (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        print(
            f"| {s['robot']} | {s['cameras']} | {s['samples']} | {s['floor_px']:.3f} | {s['test_px']:.3f} | "
            f"{s['ratio_median']:.3f} | "
            f"{s['ratio_max']:.3f} | {s['cells_within']}/{s['cells']} (<= {s['target']}x) | {s['learn_s_median']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
