"""The active-learning evaluation (issue 19, "Must show"): predicted vs measured held-out error, and samples
needed by active collection vs random actions around home.

``dvs active-eval [--robots ur5 iiwa7 random6] [--cells 20] [--parts predicted active] [--jobs 1]
[--fits both|warm|fresh] [--out docs/active.json] [--md docs/active.md]`` (or ``python -m
durablevs.experiments.active_eval ...``).

Cells: ``experiments.zoo_eval.zoo_cell`` (independent numpy DH + ``cv2.projectPoints`` generator, 2 cameras,
3 markers, 0.4 px noise). Held-out error and floor exactly as ``zoo_eval.run_cell``: mean pixel distance of the
model's predictions to the noisy pixels of 100 held-out samples (drawn like the training ones: uniform in the
cell's box home +- spread, kept where >= 2 cameras see >= 4 features), over their observed features; floor =
the same mean for the noise-free truth; ratio = error / floor. The held-out set is drawn before either curve
is run and is the same for both.

Per cell (``run_cell``), two parts:

* ``predicted``: learn the first T of one random sequence around home (``ZooCell.dataset``) for T in
  ``PREDICT_AT``; for each, the measured and the predicted (``learning.accuracy``) held-out error.
* ``active``: the random curve, the first T samples of the same sequence for T in ``RANDOM_GRID`` (every count
  up to 30, then by 5), stopping at the first T whose measured ratio <= ``TARGET`` (a point of ``predicted``
  is reused, not learned again); the active curve, ``INITIAL`` configurations spread out over the same box
  (``learning.suggest.spread_design``: no model; a configuration the cameras do not see is skipped, as the
  random sequence skips it), then ``learning.suggest.collect_active`` with one suggestion per round over the
  same box (``Region(home, spread, limits)``: the candidates and the criterion's workspace are draws of the
  box the model predicts in view; each round plans the next ``learning.suggest.HORIZON`` samples together
  and takes the most valuable; each round after the first learns warm from the previous round's model and
  afresh and keeps the better fit, ``--fits`` / ``learning.suggest.round_learn``; the truth renders each
  suggested configuration with 0.4 px noise), until
  the measured ratio <= ``TARGET`` or ``ACTIVE_MAX`` samples. What the active side knows of the cell: home,
  spread and limits (what random collection around home is given), and the samples it collected.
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

from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.experiments.zoo_eval import NOISE, TEST_SAMPLES, zoo_cell
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.dataset import Dataset
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.accuracy import DRAWS, predict_accuracy, prediction_of, state_from_model
from durablevs.learning.learn import learn
from durablevs.learning.suggest import HORIZON, ROUND_FITS, Region, collect_active, spread_design

log = logging.getLogger(__name__)

TARGET = 1.1
EARLY = 1.3  # a diagnostic: samples to a model in the right basin (ratio <= EARLY), then on to TARGET
RANDOM_GRID = tuple(range(6, 31)) + (35, 40, 45, 50)
PREDICT_AT = (20, 50)
ALWAYS = PREDICT_AT  # the name of earlier versions
INITIAL = 6
ACTIVE_MAX = 30
POOL = 300
WITHIN = 0.2
PARTS = ("predicted", "active")
FITS = "both"  # how an active round after the first learns (``learning.suggest.round_learn``)


def prefix(ds: Dataset, T: int) -> Dataset:
    assert ds.joints is not None and ds.pixels is not None
    return replace(ds, joints=ds.joints[:T], pixels=ds.pixels[:T], actions=np.diff(ds.joints[:T], axis=0), extra={})


def measure(model, te: Dataset) -> float:
    assert te.pixels is not None
    e = error_stats(model.predict_np(te.joints), te.pixels)["mean"]
    return float(e) if np.isfinite(e) else float("inf")


def point(model, te: Dataset, floor: float, T: int, region: Region | None = None) -> dict:
    """One curve point: samples, measured error and ratio, predicted error and ratio (``learning.accuracy``, over
    the training joints' support, as ``dvs learn`` records it); with a region also the prediction over the
    region's box (``predicted_error_region``, ``predicted_ratio_region``: the held-out distribution itself)."""
    e = measure(model, te)
    try:
        p = prediction_of(model)
        pe, pr = p.heldout_px, p.ratio
    except Exception:
        pe = pr = float("nan")
    out = {"samples": T, "error": e, "ratio": e / floor, "predicted_error": pe, "predicted_ratio": pr}
    if region is not None:
        try:
            st = state_from_model(model)
            pb = predict_accuracy(model, st, q_work=region.draw(model, st, DRAWS, np.random.default_rng(T)))
            out.update(predicted_error_region=pb.heldout_px, predicted_ratio_region=pb.ratio)
        except Exception:
            out.update(predicted_error_region=float("nan"), predicted_ratio_region=float("nan"))
    return out


def learned_point(ds: Dataset, te: Dataset, floor: float, T: int, seed: int, region: Region | None = None) -> dict:
    """Learn the first T samples of ds and measure them (a failure is a point with an infinite error)."""
    try:
        return point(learn(prefix(ds, T), seed=seed).model, te, floor, T, region)
    except Exception as ex:
        return {"samples": T, "error": float("inf"), "ratio": float("inf"), "predicted_error": float("nan"),
                "predicted_ratio": float("nan"), "failed": f"{type(ex).__name__}: {ex}"[:200]}


def needed(curve: list[dict], budget: int, target: float = TARGET) -> int:
    """The first sample count of ``curve`` whose measured ratio <= target; budget + 1 when none."""
    hit = [c["samples"] for c in curve if c["ratio"] <= target]
    return int(min(hit)) if hit else budget + 1


def region_of(cell) -> Region:
    """What random collection around home is given: home, spread, joint limits."""
    return Region(cell.arm.home, cell.arm.spread, cell.arm.limits)


def seen(cell, q: np.ndarray) -> bool:
    """q (n,): do >= min(2, c) cameras see >= 4 features there (the rule the random samples are kept by)?"""
    return bool(cell._cameras_seeing(q[None], 4)[0] >= min(2, cell.c))


def run_cell(robot: str, seed: int, parts=PARTS, fits: str = FITS) -> dict:
    """One cell: the parts asked for (see the module docstring); fits: the active rounds' learners
    (``collect_active``'s)."""
    t0 = time.perf_counter()
    cell = zoo_cell(robot, 2, seed)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)  # fixed before either curve
    floor = float(error_stats(te.extra["true_pixels"], te.pixels)["mean"])
    seq = cell.dataset(max(RANDOM_GRID), 1000 + seed, NOISE)
    row: dict = {"robot": robot, "seed": seed, "floor": floor, "error": ""}
    region = region_of(cell)
    pred = [learned_point(seq, te, floor, T, seed, region) for T in PREDICT_AT] if "predicted" in parts else []
    row["predicted"] = pred
    row["seconds_predicted"] = time.perf_counter() - t0
    if "active" not in parts:
        row["seconds"] = row["seconds_predicted"]
        return row
    t1 = time.perf_counter()
    done = {p["samples"]: p for p in pred}
    rnd: list[dict] = []
    for T in RANDOM_GRID:
        rnd.append(done[T] if T in done else learned_point(seq, te, floor, T, seed))
        if rnd[-1]["ratio"] <= TARGET:
            break
    row["seconds_random"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    act: list[dict] = []
    rng = np.random.default_rng(5000 + seed)

    def on_round(r, model):
        act.append({**point(model, te, floor, r["samples"]),
                    **{k: r[k] for k in ("learner", "warm_cost", "fresh_cost") if k in r}})
        if act[-1]["ratio"] <= TARGET:
            raise StopActive

    try:
        q0 = spread_design(region, INITIAL, lambda q: seen(cell, q), seed=7000 + seed)
        init = replace(seq, joints=q0, pixels=cell.render(q0, NOISE, rng), actions=np.diff(q0, axis=0), extra={})
        collect_active(lambda q: cell.render(q, NOISE, rng), init, k=1, tol=-1.0, max_samples=ACTIVE_MAX,
                       pool=POOL, seed=seed, on_round=on_round, region=region, horizon=HORIZON, fits=fits)
    except StopActive:
        pass
    except Exception as ex:  # a failing run is a result of the table
        row["error"] = f"{type(ex).__name__}: {ex}"[:200]
    row.update(random=rnd, active=act, needed_random=needed(rnd, max(RANDOM_GRID)),
               needed_active=needed(act, ACTIVE_MAX), seconds_active=time.perf_counter() - t2,
               seconds=time.perf_counter() - t0)
    return row


class StopActive(Exception):
    """Raised by the evaluation's round callback once the measured target is met (the truth is the judge)."""


def _task(robot: str, seed: int, parts=PARTS, fits: str = FITS) -> dict:
    import torch

    torch.set_num_threads(1)
    return run_cell(robot, seed, parts, fits)


def prediction_points(row: dict) -> list[dict]:
    """A row's points at ``PREDICT_AT`` (rows of earlier versions kept them in ``random``)."""
    pts = row.get("predicted")
    if pts is None:
        pts = [p for p in row.get("random", []) if p["samples"] in PREDICT_AT]
    return pts


def summarize(rows: list[dict]) -> dict:
    """Per robot: prediction checks at ``PREDICT_AT`` samples and the samples-needed comparison (over the rows
    that ran each part)."""
    out: dict = {"robot": rows[0]["robot"], "cells": len(rows)}
    for T in PREDICT_AT:
        pts = [p for r in rows for p in prediction_points(r) if p["samples"] == T]
        rel = [abs(p["predicted_error"] - p["error"]) / p["error"] for p in pts]
        exc = [abs(p["predicted_ratio"] - p["ratio"]) / max(p["ratio"] - 1.0, 1e-9) for p in pts]
        relb = [abs(p["predicted_error_region"] - p["error"]) / p["error"] for p in pts
                if "predicted_error_region" in p]
        excb = [abs(p["predicted_ratio_region"] - p["ratio"]) / max(p["ratio"] - 1.0, 1e-9) for p in pts
                if "predicted_ratio_region" in p]
        out[f"at{T}"] = {"cells": len(pts), "within20": int(sum(x <= WITHIN for x in rel)),
                         "rel_error_median": float(np.median(rel)) if rel else None,
                         "rel_error_max": float(np.max(rel)) if rel else None,
                         "excess_within_factor2": int(sum(x <= 1.0 for x in exc)),
                         "ratio_measured_median": float(np.median([p["ratio"] for p in pts])) if pts else None,
                         "ratio_predicted_median": float(np.median([p["predicted_ratio"] for p in pts]))
                         if pts else None}
        if relb:  # the prediction over the held-out box (home +- spread) instead of the training support
            out[f"at{T}"].update(region_within20=int(sum(x <= WITHIN for x in relb)),
                                 region_excess_within_factor2=int(sum(x <= 1.0 for x in excb)),
                                 region_ratio_predicted_median=float(np.median(
                                     [p["predicted_ratio_region"] for p in pts if "predicted_ratio_region" in p])),
                                 excess_ratio_median=float(np.median(
                                     [(p["predicted_ratio"] - 1) / max(p["ratio"] - 1, 1e-9) for p in pts])),
                                 region_excess_ratio_median=float(np.median(
                                     [(p["predicted_ratio_region"] - 1) / max(p["ratio"] - 1, 1e-9) for p in pts
                                      if "predicted_ratio_region" in p])))
    act = [r for r in rows if "needed_active" in r]
    out["active_cells"] = len(act)
    if act:
        nr = [r["needed_random"] for r in act]
        na = [r["needed_active"] for r in act]
        out.update(needed_random_median=float(np.median(nr)), needed_active_median=float(np.median(na)),
                   active_over_random=float(np.median(na) / np.median(nr)),
                   active_over_random_per_cell_median=float(np.median(np.asarray(na) / np.asarray(nr))),
                   active_fewer=int(sum(a < b for a, b in zip(na, nr))),
                   active_more=int(sum(a > b for a, b in zip(na, nr))),
                   random_censored=int(sum(x > max(RANDOM_GRID) for x in nr)),
                   needed_random_early_median=float(np.median([needed(r["random"], max(RANDOM_GRID), EARLY)
                                                               for r in act])),
                   needed_active_early_median=float(np.median([needed(r["active"], ACTIVE_MAX, EARLY)
                                                               for r in act])),
                   active_censored=int(sum(x > ACTIVE_MAX for x in na)))
        # a diagnostic: where the active runs stand (measured and predicted, variance only) at the sample
        # counts the 0.6 target would need, over the cells not yet at the target there
        at: dict = {}
        for T in range(7, 12):
            pts = [p for r in act for p in r["active"] if p["samples"] == T]
            if pts:
                at[str(T)] = {"cells": len(pts), "ratio_median": float(np.median([p["ratio"] for p in pts])),
                              "predicted_ratio_median": float(np.median([p["predicted_ratio"] for p in pts]))}
        out["active_at"] = at
        later = [p for r in act for p in r["active"] if "learner" in p and p["samples"] > INITIAL]
        if later:  # the rounds after the first: which learner's fit was kept (``learning.suggest.round_learn``)
            out["rounds_after_first"] = len(later)
            out["rounds_warm"] = int(sum(p["learner"] == "warm" for p in later))
    out["failed"] = int(sum(bool(r.get("error")) for r in rows))
    return out


def run(robots=("ur5", "iiwa7", "random6"), cells: int = 20, jobs: int = 1, partial: str | None = None,
        parts=PARTS, first: int = 0, fits: str = FITS) -> dict:
    """The whole evaluation as one JSON-ready dict: {"summary", "rows", "config", "machine"}. Cells are the
    seeds first .. first + cells - 1, the robots interleaved (an interrupted run has the same number per
    robot, give or take one). partial: a JSON file rewritten (atomically) with the rows done so far."""
    t0 = time.perf_counter()
    tasks = [(r, s) for s in range(first, first + cells) for r in robots]
    rows: list[dict] = []

    def take(row):
        rows.append(row)
        if partial:
            write_json_atomic(partial, to_jsonable({"rows": rows, "config": config(robots, cells, jobs, parts,
                                                                                   first, fits)}))
        log.info(f"[{len(rows)}/{len(tasks)}] {row['robot']} cell {row['seed']}: needed random "
                 f"{row.get('needed_random')}, active {row.get('needed_active')} ({row['seconds']:.0f} s) "
                 f"{row['error']}")

    if jobs <= 1:
        for t in tasks:
            take(_task(*t, parts, fits))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            for fu in as_completed([ex.submit(_task, *t, parts, fits) for t in tasks]):
                take(fu.result())
    return assemble(rows, robots, cells, jobs, time.perf_counter() - t0, parts, first, fits)


def config(robots, cells: int, jobs: int, parts=PARTS, first: int = 0, fits: str = FITS) -> dict:
    cmd = f"dvs active-eval --robots {' '.join(robots)} --cells {cells} --jobs {jobs}"
    if tuple(parts) != PARTS:
        cmd += f" --parts {' '.join(parts)}"
    if first:
        cmd += f" --first {first}"
    if fits != FITS and "active" in parts:
        cmd += f" --fits {fits}"
    return {"robots": list(robots), "cells": cells, "first": first, "parts": list(parts), "cameras": 2,
            "noise_px": NOISE, "predict_at": list(PREDICT_AT), "random_grid": list(RANDOM_GRID),
            "initial": INITIAL, "initial_design": "spread_design (farthest point in the home box, no model)",
            "active_max": ACTIVE_MAX, "suggest_per_round": 1, "pool": POOL,
            "plan_horizon": HORIZON, "round_fits": fits,
            "region": "home +- spread within the joint limits (candidates and criterion workspace)",
            "test_samples": TEST_SAMPLES, "within": WITHIN, "target_ratio": TARGET, "command": cmd}


def assemble(rows: list[dict], robots, cells: int, jobs: int, seconds: float | None = None, parts=PARTS,
             first: int = 0, fits: str = FITS) -> dict:
    """The result dict of ``run`` from its rows (also for the rows of an interrupted run's partial file)."""
    rows = sorted(rows, key=lambda r: (r["robot"], r["seed"]))
    robots = [rb for rb in robots if any(r["robot"] == rb for r in rows)]
    summary = {"robots": [summarize([r for r in rows if r["robot"] == rb]) for rb in robots],
               "target_ratio": TARGET, "seconds": seconds,
               "cell_seconds_median": float(np.median([r["seconds"] for r in rows])) if rows else None}
    return {"summary": summary, "rows": rows, "config": config(robots, cells, jobs, parts, first, fits),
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


def reached(rows: list[dict], key: str, grid) -> list:
    """Fraction of cells whose ``needed_<key>`` is <= each sample count of ``grid``."""
    need = np.array([r[f"needed_{key}"] for r in rows], float)
    return [float((need <= T).mean()) for T in grid]


def figure(res: dict, path: str) -> None:
    """Per robot: the fraction of cells at <= 1.1x the floor vs samples (top) and the median measured ratio
    (bottom; a run that reached the target stays at its last value), random and active; a PNG written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = [s["robot"] for s in res["summary"]["robots"] if s.get("active_cells")]
    done = [r[f"needed_{k}"] for r in res["rows"] if "needed_active" in r for k in ("random", "active")]
    grid = list(range(min(RANDOM_GRID), min(max(done, default=30) + 2, 31) + 1))
    fig, axes = plt.subplots(2, max(len(robots), 1), figsize=(4 * max(len(robots), 1), 6), squeeze=False)
    for j, rb in enumerate(robots):
        rows = [r for r in res["rows"] if r["robot"] == rb and "needed_active" in r]
        for key, label in (("random", "random around home"), ("active", "active (spread start + dvs suggest)")):
            axes[0, j].step(grid, reached(rows, key, grid), where="post", label=label)
            axes[1, j].plot(grid, curves(rows, key, grid), label=label)
        axes[0, j].set_title(f"{rb} ({len(rows)} cells)")
        axes[0, j].set_ylabel(f"cells at <= {TARGET}x the floor")
        axes[0, j].set_ylim(0, 1.02)
        axes[1, j].axhline(TARGET, color="k", lw=0.8, ls="--")
        axes[1, j].set_ylim(0.95, 1.6)
        axes[1, j].set_ylabel("held-out error / floor, median")
        for i in range(2):
            axes[i, j].set_xlabel("samples")
            axes[i, j].legend(fontsize=7)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=100), "wb", ".png")
    plt.close(fig)


FIGURE = "figures/active_curves.png"  # relative to the markdown's folder


def section(res: dict) -> str:
    """The markdown section of docs/active.md from the JSON of ``run``."""
    cfg = res["config"]
    summ = res["summary"]["robots"]
    lines = ["## Predicted accuracy and active collection", "",
             f"Command: `{cfg['command']}` (zoo cells, {cfg['cameras']} cameras, {cfg['noise_px']} px noise, "
             f"{cfg['test_samples']} held-out samples drawn before either curve; held-out error and floor as in "
             "`dvs zoo-eval`).", ""]
    if any(s[f"at{T}"]["cells"] for s in summ for T in PREDICT_AT):
        lines += ["Predicted held-out error (`learning.accuracy`, from the Gauss-Newton covariance) vs measured, "
                  "random samples around home:", "",
                  "| robot | within 20 % @20 | @50 | median rel. error @20 | @50 | max @20 | @50 | "
                  "excess within 2x @20 | @50 | ratio meas. / pred. @20 | @50 |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for s in summ:
            a, b = s["at20"], s["at50"]
            if not a["cells"]:
                continue
            lines.append(
                f"| {s['robot']} | {a['within20']}/{a['cells']} | {b['within20']}/{b['cells']} | "
                f"{a['rel_error_median']:.3f} | {b['rel_error_median']:.3f} | {a['rel_error_max']:.3f} | "
                f"{b['rel_error_max']:.3f} | {a['excess_within_factor2']}/{a['cells']} | "
                f"{b['excess_within_factor2']}/{b['cells']} | {a['ratio_measured_median']:.3f} / "
                f"{a['ratio_predicted_median']:.3f} | {b['ratio_measured_median']:.3f} / "
                f"{b['ratio_predicted_median']:.3f} |")
        box = [s for s in summ if "region_within20" in s["at20"]]
        if box:
            lines += ["", "The same prediction over the held-out distribution itself (uniform in home +- spread, "
                      "what `dvs suggest --home --spread` weighs) instead of the training joints' range (what "
                      "`dvs learn` records, `learning.accuracy.heldout_draws`): predicted excess / measured "
                      "excess, (pred. ratio - 1) / (meas. ratio - 1), median:", "",
                      "| robot | training range @20 | box @20 | training range @50 | box @50 | box within 20 % @20 "
                      "| @50 | box excess within 2x @20 | @50 |",
                      "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
            for s in box:
                a, b = s["at20"], s["at50"]
                lines.append(f"| {s['robot']} | {a['excess_ratio_median']:.2f} | "
                             f"{a['region_excess_ratio_median']:.2f} | {b['excess_ratio_median']:.2f} | "
                             f"{b['region_excess_ratio_median']:.2f} | "
                             f"{a['region_within20']}/{a['cells']} | {b['region_within20']}/{b['cells']} | "
                             f"{a['region_excess_within_factor2']}/{a['cells']} | "
                             f"{b['region_excess_within_factor2']}/{b['cells']} |")
        lines.append("")
    act = [s for s in summ if s.get("active_cells")]
    if act:
        lines += [f"Samples to reach {TARGET}x the floor (first sample count at or below it; random: the first T "
                  f"of one random sequence around home; active: {cfg['initial']} configurations spread over the "
                  "home box without a model, then one `dvs suggest` sample per round"
                  + (f", the most valuable of the next {cfg['plan_horizon']} planned together"
                     if cfg.get("plan_horizon", 1) > 1 else "")
                  + ", candidates and criterion over the same box"
                  + {"both": "; each round after the first learns warm from the previous round's model and "
                             "afresh and keeps the better fit", "warm": "; each round after the first learns warm "
                             "from the previous round's model (afresh when that does not explain the data)"}.get(
                      cfg.get("round_fits", "fresh"), "")
                  + "):", "",
                  "| robot | cells | random (median) | active (median) | active / random | per-cell ratio "
                  "(median) | active fewer / more | censored r / a |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for s in act:
            lines.append(f"| {s['robot']} | {s['active_cells']} | {s['needed_random_median']:g} | "
                         f"{s['needed_active_median']:g} | {s['active_over_random']:.2f} | "
                         f"{s['active_over_random_per_cell_median']:.2f} | {s['active_fewer']} / "
                         f"{s['active_more']} | {s['random_censored']} / {s['active_censored']} |")
        early = "; ".join(f"{s['robot']} {s['needed_random_early_median']:g} / {s['needed_active_early_median']:g}"
                          for s in act)
        stand = "; ".join(f"{s['robot']} at {T}: {v['ratio_median']:.3f} / {v['predicted_ratio_median']:.3f} "
                          f"({v['cells']} cells)" for s in act for T, v in s.get("active_at", {}).items()
                          if int(T) == int(0.6 * s["needed_random_median"]))
        kept = "; ".join(f"{s['robot']} {s['rounds_warm']} of {s['rounds_after_first']}" for s in act
                         if s.get("rounds_after_first"))
        lines += ["", f"Samples to {EARLY}x the floor (median, random / active): {early}.", ""]
        if kept:
            lines += [f"Active rounds after the first whose warm fit was kept (lower robust cost on the same data "
                      f"than the fresh learner's, or the only one that explains it): {kept}.", ""]
        lines += [
                  "Active runs at the sample count the 0.6 target needs (0.6 x the random median, rounded down), "
                  "over the cells not yet at the target, median measured / predicted ratio (the prediction counts "
                  f"the parameters' variance only): {stand}.", "",
                  f"![active vs random]({FIGURE})", ""]
    lines += ["Targets (issue 19): predicted within 20 % on >= 18/20 cells per robot at 20 and 50 samples; "
              "active / random <= 0.60.", ""]
    return "\n".join(lines)


def write_outputs(res: dict, out: str | None, md: str | None) -> None:
    if out:
        write_json_atomic(out, to_jsonable(res))
    if md:
        if any(s.get("active_cells") for s in res["summary"]["robots"]):
            fig = os.path.join(os.path.dirname(os.path.abspath(md)), FIGURE)
            os.makedirs(os.path.dirname(fig), exist_ok=True)
            figure(res, fig)
        atomic_write(md, lambda f: f.write(section(res)), "w", ".md")


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    progress_to_stderr(log)
    return execute(a)


def add_arguments(p) -> None:
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--first", type=int, default=0, help="first cell seed")
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--fits", default=FITS, choices=list(ROUND_FITS), help="how an active round after the first "
                   "learns: both (warm from the previous round's model and fresh, the better fit), warm (fresh "
                   "when the warm fit does not explain the data), fresh (default: %(default)s)")
    p.add_argument("--out", default=None, help="JSON results (written atomically; rows so far in OUT.partial)")
    p.add_argument("--md", default=None, help="also render the markdown section (and its PNG figure) here")
    p.add_argument("--render", nargs="+", default=None, help="re-render --out / --md from these JSONs (a run's "
                   "output or an interrupted run's .partial file; several: their rows joined per cell) instead of "
                   "running")


def merged(results: list[dict]) -> dict:
    """Several results of ``run`` (e.g. one per part) as one: rows joined per (robot, seed) (a later result's
    keys added to an earlier one's, empty ones not replacing), the commands listed, the cells the smallest
    count; the seconds of the cells summed over the runs."""
    rows: dict = {}
    for res in results:
        for r in res["rows"]:
            row = rows.setdefault((r["robot"], r["seed"]), {})
            before = row.get("seconds", 0.0)
            row.update({k: v for k, v in r.items() if k not in row or (v != [] and v != "")})  # a part not run
            #   leaves an empty list, which does not replace the other run's
            row["seconds"] = before + r.get("seconds", 0.0)
    cfgs = [res.get("config", {}) for res in results]
    robots = list(dict.fromkeys(rb for c in cfgs for rb in c.get("robots", [])))
    parts = [p for p in PARTS if any(p in c.get("parts", PARTS) for c in cfgs)]
    cells = min(int(c.get("cells", 0)) for c in cfgs)
    secs = [res.get("summary", {}).get("seconds") for res in results]
    out = assemble(list(rows.values()), robots, cells, 1,
                   float(sum(x for x in secs if x)) if any(secs) else None, parts)
    out["config"] = {**out["config"], "command": "; ".join(c.get("command", "") for c in cfgs),
                     "merged_from": [c.get("command", "") for c in cfgs]}
    runs = [c for c in cfgs if "active" in c.get("parts", PARTS)]
    if runs:  # the active part's own horizon (runs before planning ahead suggested greedily: 1)
        out["config"]["plan_horizon"] = runs[-1].get("plan_horizon", 1)
        out["config"]["round_fits"] = runs[-1].get("round_fits", "fresh")  # runs before warm rounds: fresh
    out["machine"] = results[-1].get("machine", out["machine"])
    return out


def execute(a) -> int:
    """Run (or re-render) with the parsed arguments of ``add_arguments``; returns 0."""
    if a.render:
        olds = []
        for path in a.render:
            with open(path) as f:
                olds.append(json.load(f))
        if len(olds) == 1:
            old = olds[0]
            cfg = old.get("config", {})
            res = assemble(old["rows"], cfg.get("robots", a.robots), cfg.get("cells", a.cells), 1,
                           old.get("summary", {}).get("seconds"), cfg.get("parts", PARTS), cfg.get("first", 0))
            res["config"] = {**res["config"], **cfg}  # the command that produced the rows
            if "active" in res["config"].get("parts", PARTS):
                res["config"].setdefault("round_fits", "fresh")  # runs before warm rounds learned afresh
            res["machine"] = old.get("machine", res["machine"])
        else:
            res = merged(olds)
        write_outputs(res, a.out, a.md)
        return 0
    if a.cells < 1:
        raise DVSError(f"--cells must be >= 1, found {a.cells}")
    write_outputs(run(a.robots, a.cells, a.jobs, partial=a.out + ".partial" if a.out else None, parts=a.parts,
                      first=a.first, fits=a.fits), a.out, a.md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
