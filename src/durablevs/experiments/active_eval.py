"""The active-learning evaluation (issue 19, "Must show"): predicted vs measured held-out error, and samples
needed by active collection vs random actions around home.

``dvs active-eval [--robots ur5 iiwa7 random6] [--cells 20] [--jobs 1] [--out docs/active.json]
[--md docs/active.md]`` (or ``python -m durablevs.experiments.active_eval ...``).

Cells: ``experiments.zoo_eval.zoo_cell`` (independent numpy DH + ``cv2.projectPoints`` generator, 2 cameras,
3 markers, 0.4 px noise). Held-out error and floor exactly as ``zoo_eval.run_cell``: mean pixel distance of the
model's predictions to the noisy pixels of 100 held-out samples (drawn like the training ones), over their
observed features; floor = the same mean for the noise-free truth; ratio = error / floor.

Per cell (``run_cell``):

* random: the first T samples of one random sequence around home (``ZooCell.dataset``) for T in
  ``RANDOM_GRID`` (stopping once the measured ratio <= ``TARGET`` except that 20 and 50 are always learned);
  for each, the measured and the predicted (``learning.accuracy``) held-out error;
* active: the first ``INITIAL`` samples of the same sequence, then ``learning.suggest.collect_active`` with one
  suggestion per round (the truth renders each suggested configuration with 0.4 px noise), until the measured
  ratio <= ``TARGET`` or ``ACTIVE_MAX`` samples;
* samples needed = the first T whose measured ratio <= ``TARGET``; a run that never gets there counts as
  its budget + 1 (censored; the count of those is reported).

Per robot: predicted within 20 % of measured at 20 and 50 samples (count of cells), the same for the *excess*
error (ratio - 1 predicted vs measured within a factor 2: a harder test, the floor dominates the error), the
median samples needed, active / random.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import replace
from multiprocessing import get_context

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.experiments.zoo_eval import NOISE, TEST_SAMPLES, zoo_cell
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.dataset import Dataset
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.accuracy import prediction_of
from durablevs.learning.learn import learn
from durablevs.learning.suggest import collect_active

log = logging.getLogger(__name__)

TARGET = 1.1
RANDOM_GRID = (6, 7, 8, 9, 10, 11, 12, 14, 16, 18, 20, 25, 30, 40, 50)
ALWAYS = (20, 50)
INITIAL = 6
ACTIVE_MAX = 20
WITHIN = 0.2


def prefix(ds: Dataset, T: int) -> Dataset:
    assert ds.joints is not None and ds.pixels is not None
    return replace(ds, joints=ds.joints[:T], pixels=ds.pixels[:T], actions=np.diff(ds.joints[:T], axis=0), extra={})


def measure(model, te: Dataset) -> float:
    assert te.pixels is not None
    e = error_stats(model.predict_np(te.joints), te.pixels)["mean"]
    return float(e) if np.isfinite(e) else float("inf")


def point(model, te: Dataset, floor: float, T: int) -> dict:
    """One curve point: samples, measured error and ratio, predicted error and ratio."""
    e = measure(model, te)
    try:
        p = prediction_of(model)
        pe, pr = p.heldout_px, p.ratio
    except Exception:
        pe = pr = float("nan")
    return {"samples": T, "error": e, "ratio": e / floor, "predicted_error": pe, "predicted_ratio": pr}


def needed(curve: list[dict], budget: int) -> int:
    hit = [c["samples"] for c in curve if c["ratio"] <= TARGET]
    return int(min(hit)) if hit else budget + 1


def run_cell(robot: str, seed: int) -> dict:
    """One cell: both curves (see the module docstring)."""
    t0 = time.perf_counter()
    cell = zoo_cell(robot, 2, seed)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = float(error_stats(te.extra["true_pixels"], te.pixels)["mean"])
    seq = cell.dataset(max(RANDOM_GRID), 1000 + seed, NOISE)
    rnd: list[dict] = []
    reached = False
    for T in RANDOM_GRID:
        if reached and T not in ALWAYS:
            continue
        try:
            res = learn(prefix(seq, T), seed=seed)
            rnd.append(point(res.model, te, floor, T))
        except Exception as ex:
            rnd.append({"samples": T, "error": float("inf"), "ratio": float("inf"), "predicted_error": float("nan"),
                        "predicted_ratio": float("nan"), "failed": f"{type(ex).__name__}: {ex}"[:200]})
        reached = reached or rnd[-1]["ratio"] <= TARGET
    act: list[dict] = []
    rng = np.random.default_rng(5000 + seed)

    def on_round(r, model):
        act.append(point(model, te, floor, r["samples"]))
        if act[-1]["ratio"] <= TARGET:
            raise StopActive

    err = ""
    try:
        collect_active(lambda q: cell.render(q, NOISE, rng), prefix(seq, INITIAL), k=1, tol=-1.0,
                       max_samples=ACTIVE_MAX, seed=seed, on_round=on_round)
    except StopActive:
        pass
    except Exception as ex:  # a failing run is a result of the table
        err = f"{type(ex).__name__}: {ex}"[:200]
    return {"robot": robot, "seed": seed, "floor": floor, "random": rnd, "active": act, "error": err,
            "needed_random": needed(rnd, max(RANDOM_GRID)), "needed_active": needed(act, ACTIVE_MAX),
            "seconds": time.perf_counter() - t0}


class StopActive(Exception):
    """Raised by the evaluation's round callback once the measured target is met (the truth is the judge)."""


def _task(robot: str, seed: int) -> dict:
    import torch

    torch.set_num_threads(1)
    return run_cell(robot, seed)


def summarize(rows: list[dict]) -> dict:
    """Per robot: prediction checks at 20 and 50 samples and the samples-needed comparison."""
    out: dict = {"robot": rows[0]["robot"], "cells": len(rows)}
    for T in ALWAYS:
        pts = [p for r in rows for p in r["random"] if p["samples"] == T]
        rel = [abs(p["predicted_error"] - p["error"]) / p["error"] for p in pts]
        exc = [abs(p["predicted_ratio"] - p["ratio"]) / max(p["ratio"] - 1.0, 1e-9) for p in pts]
        out[f"at{T}"] = {"cells": len(pts), "within20": int(sum(x <= WITHIN for x in rel)),
                         "rel_error_median": float(np.median(rel)) if rel else None,
                         "rel_error_max": float(np.max(rel)) if rel else None,
                         "excess_within_factor2": int(sum(x <= 1.0 for x in exc)),
                         "ratio_measured_median": float(np.median([p["ratio"] for p in pts])) if pts else None,
                         "ratio_predicted_median": float(np.median([p["predicted_ratio"] for p in pts]))
                         if pts else None}
    nr = [r["needed_random"] for r in rows]
    na = [r["needed_active"] for r in rows]
    out.update(needed_random_median=float(np.median(nr)), needed_active_median=float(np.median(na)),
               active_over_random=float(np.median(na) / np.median(nr)),
               random_censored=int(sum(x > max(RANDOM_GRID) for x in nr)),
               active_censored=int(sum(x > ACTIVE_MAX for x in na)), failed=int(sum(bool(r["error"]) for r in rows)))
    return out


def run(robots=("ur5", "iiwa7", "random6"), cells: int = 20, jobs: int = 1, partial: str | None = None) -> dict:
    """The whole evaluation as one JSON-ready dict: {"summary", "rows", "config", "machine"}. partial: a JSON
    file rewritten (atomically) with the rows done so far after each cell."""
    t0 = time.perf_counter()
    tasks = [(r, s) for r in robots for s in range(cells)]
    rows: list[dict] = []

    def take(row):
        rows.append(row)
        if partial:
            write_json_atomic(partial, to_jsonable({"rows": rows}))
        log.info(f"[{len(rows)}/{len(tasks)}] {row['robot']} cell {row['seed']}: needed random "
                 f"{row['needed_random']}, active {row['needed_active']} ({row['seconds']:.0f} s) {row['error']}")

    if jobs <= 1:
        for t in tasks:
            take(_task(*t))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            for fu in as_completed([ex.submit(_task, *t) for t in tasks]):
                take(fu.result())
    rows.sort(key=lambda r: (r["robot"], r["seed"]))
    return assemble(rows, robots, cells, jobs, time.perf_counter() - t0)


def assemble(rows: list[dict], robots, cells: int, jobs: int, seconds: float | None = None) -> dict:
    """The result dict of ``run`` from its rows (also for the rows of an interrupted run's partial file)."""
    robots = [rb for rb in robots if any(r["robot"] == rb for r in rows)]
    summary = {"robots": [summarize([r for r in rows if r["robot"] == rb]) for rb in robots],
               "target_ratio": TARGET, "seconds": seconds}
    return {"summary": summary, "rows": rows,
            "config": {"robots": list(robots), "cells": cells, "cameras": 2, "noise_px": NOISE,
                       "random_grid": list(RANDOM_GRID), "initial": INITIAL, "active_max": ACTIVE_MAX,
                       "suggest_per_round": 1, "test_samples": TEST_SAMPLES, "within": WITHIN,
                       "command": f"dvs active-eval --robots {' '.join(robots)} --cells {cells} --jobs {jobs}"},
            "machine": machine_info()}


def curves(rows: list[dict], key: str, grid) -> list:
    """Median measured ratio at each sample count of ``grid`` (carrying a run's last value forward: a run that
    stopped at the target stays there)."""
    out = []
    for T in grid:
        vals = []
        for r in rows:
            pts = [p for p in r[key] if p["samples"] <= T]
            if pts:
                vals.append(pts[-1]["ratio"])
        out.append(float(np.median(vals)) if vals else float("nan"))
    return out


def figure(res: dict, path: str) -> None:
    """Both curves per robot (median measured ratio vs samples), a PNG written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = res["config"]["robots"]
    grid = list(range(INITIAL, max(RANDOM_GRID) + 1))
    fig, axes = plt.subplots(1, len(robots), figsize=(4 * len(robots), 3.2), squeeze=False)
    for ax, rb in zip(axes[0], robots):
        rows = [r for r in res["rows"] if r["robot"] == rb]
        ax.plot(grid, curves(rows, "random", grid), label="random around home")
        ax.plot(grid, curves(rows, "active", grid), label="active (dvs suggest)")
        ax.axhline(TARGET, color="k", lw=0.8, ls="--")
        ax.set_ylim(0.95, 1.6)
        ax.set_title(rb)
        ax.set_xlabel("samples")
        ax.set_ylabel("held-out error / floor (median)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100), "wb", ".png")
    plt.close(fig)


def section(res: dict) -> str:
    """The markdown section of docs/active.md from the JSON of ``run``."""
    cfg = res["config"]
    lines = ["## Predicted accuracy and active collection", "",
             f"Command: `{cfg['command']}` (zoo cells, {cfg['cameras']} cameras, {cfg['noise_px']} px noise, "
             f"{cfg['test_samples']} held-out samples; held-out error and floor as in `dvs zoo-eval`). "
             f"Active: {cfg['initial']} random samples, then one `dvs suggest` sample per round.", "",
             "| robot | cells | pred. within 20 % @20 | @50 | excess within 2x @20 | @50 | samples to 1.1x: random | "
             "active | active / random | censored r / a |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in res["summary"]["robots"]:
        a20, a50 = s["at20"], s["at50"]
        lines.append(f"| {s['robot']} | {s['cells']} | {a20['within20']}/{a20['cells']} | {a50['within20']}/"
                     f"{a50['cells']} | {a20['excess_within_factor2']}/{a20['cells']} | "
                     f"{a50['excess_within_factor2']}/{a50['cells']} | {s['needed_random_median']:g} | "
                     f"{s['needed_active_median']:g} | {s['active_over_random']:.2f} | "
                     f"{s['random_censored']} / {s['active_censored']} |")
    med = [f"{s['robot']} {s[f'at{T}']['ratio_measured_median']:.3f} / {s[f'at{T}']['ratio_predicted_median']:.3f} "
           f"at {T}" for s in res["summary"]["robots"] for T in ALWAYS]
    lines += ["", "Median held-out ratio, measured / predicted: " + "; ".join(med) + ". Curves in the figure: median "
              "measured ratio, a run's last value carried forward (active runs stop at the target).", "",
              "Targets (issue 19): predicted within 20 % on >= 18/20 cells per robot at 20 and 50 samples; "
              "active / random <= 0.60.", "", "![active vs random](active.png)", ""]
    return "\n".join(lines)


def write_outputs(res: dict, out: str | None, md: str | None) -> None:
    if out:
        write_json_atomic(out, to_jsonable(res))
    if md:
        figure(res, os.path.join(os.path.dirname(os.path.abspath(md)), "active.png"))
        atomic_write(md, lambda f: f.write(section(res)), "w", ".md")


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", default=None)
    p.add_argument("--md", default=None)
    p.add_argument("--render", default=None, help="re-render --out / --md from this JSON (a run's output or the "
                   "rows of an interrupted run's .partial file) instead of running")
    a = p.parse_args(argv)
    progress_to_stderr(log)
    if a.render:
        with open(a.render) as f:
            old = json.load(f)
        cfg = old.get("config", {})
        res = assemble(old["rows"], cfg.get("robots", a.robots), cfg.get("cells", a.cells), cfg.get("jobs", a.jobs),
                       old.get("summary", {}).get("seconds"))
        res["config"] = {**res["config"], **cfg}  # the command that produced the rows
        res["machine"] = old.get("machine", res["machine"])
        write_outputs(res, a.out, a.md)
        return 0
    write_outputs(run(a.robots, a.cells, a.jobs, partial=a.out + ".partial" if a.out else None), a.out, a.md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
