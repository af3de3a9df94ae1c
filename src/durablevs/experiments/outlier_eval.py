"""Wrong detections and camera dropout (issue 16, items 3-4, "Must show").

``dvs outlier-eval [--families ur5 iiwa7 random6] [--cells 20] [--samples 50] [--servo-targets 50] [--jobs 2]
[--out docs/outliers.json]`` (or ``python -m durablevs.experiments.outlier_eval ...``); ``section(result)`` renders
the JSON as markdown (``docs/outliers.md``).

Learning, per family x cell seed (zoo cells with 2 cameras and 3 fanned markers, 50 training samples at
0.4 px, ``experiments.zoo_eval.zoo_cell``): the training set is corrupted by ``sim.corrupt.corrupt`` (5 %
displaced corners, ID swaps in 2 % of the samples, one marker's orientation misread, a half-hidden marker in 50 %
of the samples, its hidden corners on the occluder edge); the test set (100 held-out samples) is not. Ratio =
mean test error / the clean floor (mean |noisy - noise-free| on the same test set). Beside the robust learner
(``learn``, default): its screening fit (round 0: first stage-a start, no exclusion) on every cell, and the
plain learner (``learn(..., outliers=False)``: no exclusion, every start it wants; slow on such data) on the
first ``plain_cells`` cells of each family.

Outlier detection is scored against the injected mask (``Corrupted.wrong``): over the observations present in
the corrupted training set, recall = excluded & wrong / wrong, precision = excluded & wrong / excluded. A
half-hidden marker's two moved corners count as two wrong observations (its two visible corners are correct
and an exclusion of them is a false positive). Recall is also given per kind and for the wrong observations
moved by more than 5 noise sigmas (2 px).

Shuffled joints (``sim.zoo.shuffled`` of a corrupted set): the verdict must stay poor.

Servo (``experiments.servo_eval``'s synthetic cells and loop): ``servo_targets`` targets, the same targets
with and without camera 1 dark (all NaN) for 5 consecutive observations from the second one:
converged count and final error.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

import numpy as np

from durablevs.cli.main import main as dvs_main
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.common import machine_info, print_result, progress_to_stderr, write_json_and_md
from durablevs.experiments.servo_eval import servo_eval
from durablevs.experiments.zoo_eval import zoo_cell
from durablevs.learning.learn import learn
from durablevs.sim.corrupt import KINDS, corrupt
from durablevs.sim.dropout import DarkCamera
from durablevs.sim.zoo import shuffled

log = logging.getLogger(__name__)

FAMILIES = ("ur5", "iiwa7", "random6")
PASS_RATIO = 1.05
NOISE = 0.4
TEST_SAMPLES = 100
DETECTABLE_PX = 5 * NOISE


def detection_scores(excluded: np.ndarray, wrong: np.ndarray, present: np.ndarray) -> dict:
    """Recall / precision of ``excluded`` against ``wrong``, both (T, c, m) bool, over ``present`` (T, c, m)."""
    e, w = excluded & present, wrong & present
    tp = int((e & w).sum())
    return {"wrong": int(w.sum()), "excluded": int(e.sum()), "true_positive": tp,
            "recall": tp / int(w.sum()) if w.any() else None,
            "precision": tp / int(e.sum()) if e.any() else None}


def run_cell(family: str, seed: int, samples: int = 50, plain: bool = True) -> dict:
    """One learning cell (module docstring): a JSON-ready row."""
    cell = zoo_cell(family, 2, seed)
    tr = cell.dataset(samples, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    cr = corrupt(tr, seed)
    row: dict = {"family": family, "seed": seed, "floor": floor, "injected": cr.info, "error": ""}
    rounds: list = []
    t = time.perf_counter()
    try:
        res = learn(cr.dataset, seed=seed, rounds=rounds)
    except Exception as ex:  # a failing cell is a row of the table
        row.update(error=f"{type(ex).__name__}: {ex}", ratio=float("inf"), plain_ratio=None,
                   first_start_ratio=float("inf"))
        return row
    row["learn_s"] = time.perf_counter() - t

    def ratio(model) -> float:
        e = error_stats(model.predict_np(te.joints), te.pixels)["mean"]
        return float(e / floor) if np.isfinite(e) else float("inf")

    first = rounds[0]
    assert res.fit is not None and first.fit is not None and res.outliers is not None
    row.update(ratio=ratio(res.model), explains=bool(res.fit.explains), fit_reason=res.fit.reason,
               first_start_ratio=ratio(first.model), first_start_explains=bool(first.fit.explains),
               rounds=len(rounds) - 1, outliers=res.model.meta.get("outliers", {}))
    row.update(plain_ratio=None, plain_explains=None)
    if plain:  # the plain learner (no exclusion, every start it wants)
        t = time.perf_counter()
        p = learn(cr.dataset, seed=seed, outliers=False)
        assert p.fit is not None
        row.update(plain_ratio=ratio(p.model), plain_explains=bool(p.fit.explains),
                   plain_learn_s=time.perf_counter() - t)
    present = cr.dataset.observed
    row["detection"] = detection_scores(res.outliers, cr.wrong, present)
    row["detection_by_kind"] = {k: detection_scores(res.outliers, cr.kinds[k], present) for k in KINDS}
    row["detection_detectable"] = detection_scores(res.outliers, cr.wrong & (cr.offset_px > DETECTABLE_PX),
                                                   present)
    return row


def run_shuffled(family: str, seed: int, samples: int = 50) -> dict:
    cell = zoo_cell(family, 2, seed)
    cr = corrupt(cell.dataset(samples, 1000 + seed, NOISE), seed)
    try:
        res = learn(shuffled(cr.dataset, seed), seed=seed)
        assert res.fit is not None
        return {"family": family, "seed": seed, "explains": bool(res.fit.explains), "reason": res.fit.reason,
                "error": ""}
    except Exception as ex:
        return {"family": family, "seed": seed, "explains": None, "reason": "", "error": f"{type(ex).__name__}: {ex}"}


def _task(kind: str, args: tuple) -> tuple[str, dict]:
    import torch

    torch.set_num_threads(1)
    if kind == "cell":
        return kind, run_cell(*args)
    if kind == "shuffled":
        return kind, run_shuffled(*args)
    return kind, run_servo(*args)


def run_servo(targets: int, seed: int = 0, env: str = "synth-ur5", dark_camera: int = 1, dark_from: int = 1,
              dark_steps: int = 5) -> dict:
    """The servo check (module docstring): ``experiments.servo_eval.servo_eval`` with the ``dvs`` law, without
    and with camera ``dark_camera`` returning no image for ``dark_steps`` observations from observation
    ``dark_from`` (``sim.dropout.DarkCamera``)."""
    out: dict = {"env": env, "targets": targets, "seed": seed, "dark_camera": dark_camera, "dark_from": dark_from,
                 "dark_steps": dark_steps}
    for name, wrap in (("clean", None), ("dropout", lambda cell: DarkCamera(cell, dark_camera, dark_from,
                                                                               dark_steps))):
        r = servo_eval(env, targets, seed=seed, methods=("dvs",), wrap_cell=wrap)["methods"]["dvs"]
        fe = r["final_error_px"]
        out[name] = {"converged": r["converged_count"], "final_px_median": fe["median"], "final_px_max": fe["max"],
                     "final_true_px_median": r["final_true_error_px"]["median"], "reasons": r["reasons"],
                     "steps_median": r["steps_total"]["median"],
                     "per_target_final_px": r["per_target"]["final_error_px"]}
    return out


def summarize(rows: list[dict]) -> dict:
    ok = [r for r in rows if not r["error"]]
    rat = np.array([r["ratio"] for r in rows], float)
    prows = [r for r in ok if r.get("plain_ratio") is not None]
    prat = np.array([r["plain_ratio"] for r in prows] or [np.nan], float)
    frat = np.array([r["first_start_ratio"] for r in rows], float)
    tot = {k: sum(r["detection"][k] for r in ok) for k in ("wrong", "excluded", "true_positive")}
    det = {k: sum(r["detection_detectable"][k] for r in ok) for k in ("wrong", "excluded", "true_positive")}
    by_kind = {k: {"wrong": sum(r["detection_by_kind"][k]["wrong"] for r in ok),
                   "found": sum(r["detection_by_kind"][k]["true_positive"] for r in ok)} for k in KINDS}
    rec = [r["detection"]["recall"] for r in ok if r["detection"]["recall"] is not None]
    prec = [r["detection"]["precision"] for r in ok if r["detection"]["precision"] is not None]
    return {
        "family": rows[0]["family"], "cells": len(rows), "failed": len(rows) - len(ok),
        "passed": int((rat <= PASS_RATIO).sum()), "ratio_median": float(np.median(rat)),
        "ratio_max": float(rat.max()), "explains": int(sum(bool(r.get("explains")) for r in ok)),
        "plain_cells": len(prows), "plain_passed": int((prat <= PASS_RATIO).sum()),
        "plain_ratio_median": float(np.median(prat)), "plain_ratio_max": float(prat.max()),
        "plain_explains": int(sum(bool(r.get("plain_explains")) for r in prows)),
        "first_start_passed": int((frat <= PASS_RATIO).sum()), "first_start_ratio_median": float(np.median(frat)),
        "first_start_explains": int(sum(bool(r.get("first_start_explains")) for r in ok)),
        "recall": tot["true_positive"] / max(1, tot["wrong"]),
        "precision": tot["true_positive"] / max(1, tot["excluded"]),
        "recall_min_cell": float(min(rec)) if rec else None, "precision_min_cell": float(min(prec)) if prec else None,
        "cells_recall_precision_95": int(sum(1 for r in ok if (r["detection"]["recall"] or 0) >= 0.95
                                             and (r["detection"]["precision"] or 0) >= 0.95)),
        "recall_detectable": det["true_positive"] / max(1, det["wrong"]),
        "by_kind": by_kind, "wrong": tot["wrong"], "excluded": tot["excluded"],
        "learn_s_median": float(np.median([r["learn_s"] for r in ok])) if ok else None,
    }


def outlier_eval(families=FAMILIES, cells: int = 20, samples: int = 50, shuffled_sets: int = 2,
                 servo_targets: int = 50, jobs: int = 2, plain_cells: int = 5, partial=None) -> dict:
    """The whole evaluation (module docstring) as one JSON-ready dict. Tasks run seed by seed across the
    families; ``partial(result)``, when given, receives the result so far after every finished task."""
    t0 = time.perf_counter()
    tasks: list[tuple[str, tuple]] = [("cell", (f, s, samples, s < plain_cells)) for s in range(cells)
                                      for f in families]
    tasks += [("shuffled", (f, s, samples)) for s in range(shuffled_sets) for f in families]
    if servo_targets:
        tasks.insert(0, ("servo", (servo_targets,)))
    out: dict = {"cell": [], "shuffled": [], "servo": []}
    cfg = {"families": list(families), "cells": cells, "samples": samples, "cameras": 2, "noise": NOISE,
           "test_samples": TEST_SAMPLES, "shuffled_sets": shuffled_sets, "servo_targets": servo_targets,
           "plain_cells": plain_cells, "pass_ratio": PASS_RATIO, "detectable_px": DETECTABLE_PX, "jobs": jobs,
           "corruption": "sim.corrupt.corrupt defaults: displaced 0.05 (5-60 px), swaps 0.02, flip "
           "(flip_share 0.10), half_hidden 0.5, occlusion edge"}

    def result() -> dict:
        rows = sorted(out["cell"], key=lambda r: (r["family"], r["seed"]))
        return {
            "summary": [summarize(fr) for f in families if (fr := [r for r in rows if r["family"] == f])],
            "shuffled": sorted(out["shuffled"], key=lambda r: (r["family"], r["seed"])),
            "servo": out["servo"][0] if out["servo"] else None,
            "rows": rows,
            "config": {**cfg, "tasks": len(tasks), "tasks_done": sum(map(len, out.values()))},
            "machine": machine_info(),
            "seconds": time.perf_counter() - t0,
        }

    def take(kind, row):
        out[kind].append(row)
        if partial is not None:
            partial(result())
        if kind == "cell":
            log.info(f"[{sum(map(len, out.values()))}/{len(tasks)}] {row['family']} cell {row['seed']}: ratio "
                     f"{row['ratio']:.3f} (first start {row['first_start_ratio']:.3f}, plain {row['plain_ratio']}), "
                     f"detection {row.get('detection')} "
                     f"{row['error'][:80]}")
        else:
            log.info(f"[{sum(map(len, out.values()))}/{len(tasks)}] {kind}: {str(row)[:300]}")

    if jobs <= 1:
        for kind, args in tasks:
            take(*_task(kind, args))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            for fu in as_completed([ex.submit(_task, kind, args) for kind, args in tasks]):
                take(*fu.result())
    return result()


def _f(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.3f}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def section(r: dict) -> str:
    """The markdown of an ``outlier_eval`` result (``docs/outliers.md``)."""
    cfg = r["config"]
    L = ["## Wrong detections and camera dropout", "",
         f"`dvs outlier-eval --families {' '.join(cfg['families'])} --cells {cfg['cells']} --samples "
         f"{cfg['samples']} --plain-cells {cfg.get('plain_cells')} --shuffled {cfg['shuffled_sets']} "
         f"--servo-targets {cfg['servo_targets']} --out {cfg.get('out', 'docs/outliers.json')}` (the servo part "
         "may come from a "
         "separate run, merged with `--keep-servo --servo-json FILE`) "
         f"({r['seconds'] / 60:.0f} min with {cfg['jobs']} workers on a shared 2-core machine"
         + (f"; stopped after {cfg['tasks_done']} of {cfg['tasks']} tasks: the cells below are those finished"
            if cfg.get("tasks_done", 0) < cfg.get("tasks", 0) else "") + ").", "",
         f"Zoo cells, {cfg['cameras']} cameras, 3 markers, {cfg['samples']} training samples at {cfg['noise']} px, "
         f"corrupted by `sim.corrupt` ({cfg['corruption']}); {cfg['test_samples']} clean held-out samples. "
         "Ratio = held-out error / clean floor; pass = ratio <= 1.05. Recall and precision are counted over the "
         "observations of the corrupted training set against the injected mask (a half-hidden marker contributes "
         "its two moved corners; its visible corners are correct).", "",
         "| robot | robust: passed | median / max ratio | explains | screening fit: passed | plain learner: "
         "passed | median / max ratio | explains | recall | precision | cells with both >= 95% | recall (> 2 px) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in r["summary"]:
        L.append(f"| {s['family']} | {s['passed']}/{s['cells']} | {_f(s['ratio_median'])} / "
                 f"{_f(s['ratio_max'])} | {s['explains']}/{s['cells']} | {s['first_start_passed']}/{s['cells']} | "
                 f"{s['plain_passed']}/{s['plain_cells']} | "
                 f"{_f(s['plain_ratio_median'])} / {_f(s['plain_ratio_max'])} | {s['plain_explains']}/"
                 f"{s['plain_cells']} | {_pct(s['recall'])} | {_pct(s['precision'])} | "
                 f"{s['cells_recall_precision_95']}/{s['cells']} | {_pct(s['recall_detectable'])} |")
    L += ["", "Screening fit: round 0 of the robust learner (first start, nothing excluded). Plain learner: "
          f"`learn(..., outliers=False)` on the first {cfg.get('plain_cells')} cells of each family."]
    if r["summary"]:
        L += ["", "Recall by kind (all cells): " + "; ".join(
            f"{k} {sum(s['by_kind'][k]['found'] for s in r['summary'])}/"
            f"{sum(s['by_kind'][k]['wrong'] for s in r['summary'])}" for k in KINDS) + "."]
    if r["shuffled"]:
        poor = sum(1 for x in r["shuffled"] if x["explains"] is False)
        L += ["", f"Shuffled joints (corrupted sets): {poor}/{len(r['shuffled'])} judged poor fits."]
    sv = r.get("servo")
    if sv:
        L += ["", f"Servo ({sv['env']}, {sv['targets']} targets, camera {sv['dark_camera']} dark (all NaN) for "
              f"{sv['dark_steps']} consecutive steps from step {sv['dark_from']}):", "",
              "| run | converged | final error median / max (px) |", "|---|---|---|"]
        for k in ("clean", "dropout"):
            x = sv[k]
            L.append(f"| {k} | {x['converged']}/{sv['targets']} | {_f(x['final_px_median'])} / "
                     f"{_f(x['final_px_max'])} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    return dvs_main(["outlier-eval", *(sys.argv[1:] if argv is None else argv)])


def run_from_args(a) -> int:
    """``dvs outlier-eval``: the parsed options ``a`` (``durablevs.cli.robust``) -> exit status. ``--keep-servo``
    / ``--keep-learning``: take that part from the existing ``--out`` file instead of running it."""
    progress_to_stderr(log)
    for flag, v in (("--samples", a.samples), ("--jobs", a.jobs)):
        if v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    for flag, v in (("--cells", a.cells), ("--shuffled", a.shuffled), ("--servo-targets", a.servo_targets)):
        if v < 0:
            raise DVSError(f"{flag} must be >= 0, found {v}")
    old = None
    if (a.keep_servo or a.keep_learning) and a.out and os.path.exists(a.out):
        with open(a.out) as f:
            old = json.load(f)
    servo_old = old
    if a.keep_servo and a.servo_json:
        with open(a.servo_json) as f:
            servo_old = json.load(f)

    def write(r: dict) -> None:
        write_json_and_md(a.out, r, section)

    r = outlier_eval(tuple(a.families), 0 if (a.keep_learning and old) else a.cells, a.samples,
                     0 if (a.keep_learning and old) else a.shuffled,
                     0 if (a.keep_servo and servo_old) else a.servo_targets, a.jobs, a.plain_cells,
                     partial=None if (a.keep_learning and old) else write)
    if servo_old is not None and a.keep_servo:
        r["servo"] = servo_old.get("servo")
        r["config"]["servo_targets"] = servo_old["config"]["servo_targets"]
    if old is not None and a.keep_learning:
        for k in ("summary", "shuffled", "rows"):
            r[k] = old[k]
        for k in ("families", "cells", "samples", "shuffled_sets", "plain_cells", "tasks", "tasks_done"):
            if k in old["config"]:
                r["config"][k] = old["config"][k]
        r["seconds"] += old["seconds"]
    write(r)
    print_result(r, a.json, section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
