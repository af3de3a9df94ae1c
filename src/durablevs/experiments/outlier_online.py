"""The online learner on streams of wrong detections (issue 16, item 3, the online half), measured.

``dvs outlier-eval --online [--families ur5 iiwa7 random6] [--cells 6] [--stream 40] [--jobs 1]
[--out docs/outliers_online.json]``; ``section(result)`` renders the JSON as markdown (``docs/outliers_online.md``).

Index letters: T samples, c cameras, m features.

Per family x cell seed (the zoo cells of ``experiments.outlier_eval``: ``zoo_eval.zoo_cell``, 2 cameras, 3 fanned
markers): a model is learned (``learning.learn``) from 50 clean samples at 0.4 px. Then two streams go through
an :class:`~durablevs.online.OnlineLearner` built as ``dvs update`` builds it (the model's noise level, the
stream's nominal intrinsics and image sizes; ``observe`` per sample, ``finalize`` at the end), each corrupted by
``sim.corrupt.corrupt`` with the issue's rates (5 % of the corners displaced by 5-60 px, two markers' ids
swapped in 2 % of the samples, one marker's orientation misread, a marker half hidden in 50 % of the samples):

* **unchanged**: ``stream`` samples of the same cell, and the same samples uncorrupted as a control (what the
  learner does without wrong detections). Any model change is a false re-learn (target: none). The
  held-out error (100 clean samples, noise 0.4 px) of the model after the stream over the one before it
  (target <= 1.05). The screen's catch: the wrong observations it excluded (``online.screen``) over those
  present, and the correct ones it excluded.
* **bump**: the same length, camera ``k`` (alternating with the seed) turned by ``bump_deg`` about a random axis
  through its centre and moved by ``bump_mm`` from the middle sample on, with the same corruption. Is
  ``camera-moved`` of camera k found (target: every cell), how many samples after the bump is it adopted, how
  often that camera is re-learned again after the bump (a later alarm while its one-sample fit converges starts
  a new attribution), any other change (a false one: another module, or before the bump), and the held-out
  error of the final model on the bumped cell over that cell's clean floor (mean |noisy - noise-free|; target
  <= 1.5).
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context

import numpy as np

from durablevs.cli.main import main as dvs_main
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.core.metrics import error_stats
from durablevs.experiments.common import (
    machine_info,
    print_result,
    progress_to_stderr,
    turned_pose,
    write_json_and_md,
)
from durablevs.experiments.zoo_eval import zoo_cell
from durablevs.io.dataset import Dataset
from durablevs.learning.learn import learn
from durablevs.online import OnlineLearner
from durablevs.online.screen import DetectionScreen
from durablevs.sim.corrupt import KINDS, corrupt

log = logging.getLogger(__name__)

FAMILIES = ("ur5", "iiwa7", "random6")
NOISE = 0.4
TRAIN_SAMPLES = 50
TEST_SAMPLES = 100
UNCHANGED_RATIO = 1.05  # clean held-out error after / before the unchanged stream
REPAIRED_RATIO = 1.5  # held-out error after the bump / the bumped cell's clean floor
BUMP_DEG, BUMP_MM = 3.0, 5.0


@dataclass
class RecordingScreen(DetectionScreen):
    """``online.screen.DetectionScreen`` that keeps each sample's exclusion mask (c, m) in ``masks``."""

    masks: list = field(default_factory=list)

    def __call__(self, z: np.ndarray) -> np.ndarray:
        out = super().__call__(z)
        self.masks.append(out.copy())
        return out


def bumped(cell, k: int, rng, deg: float = BUMP_DEG, mm: float = BUMP_MM):
    """The zoo cell with camera k turned by ``deg`` about a random axis through its centre and moved by ``mm``."""
    Tc = cell.T_cam_world.copy()
    Tc[k] = np_inv(turned_pose(np_inv(Tc[k]), rng, deg, mm / 1000.0))
    return dataclasses.replace(cell, T_cam_world=Tc)


def stream_through(model, ds: Dataset) -> tuple[OnlineLearner, RecordingScreen]:
    """Feed ``ds`` one sample at a time to an OnlineLearner made as ``dvs update`` makes it (its screen recorded)."""
    learner = OnlineLearner(model, nominal_intrinsics=ds.intrinsics, image_size=ds.image_size)
    screen = RecordingScreen()
    learner.screen = screen
    assert ds.joints is not None and ds.pixels is not None
    for t in range(ds.T):
        learner.observe(ds.joints[t], ds.pixels[t])
    learner.finalize()
    return learner, screen


def screen_scores(masks: list, wrong: np.ndarray, present: np.ndarray) -> dict:
    """The screen's exclusions (a (c, m) mask per sample) against the injected ``wrong`` (T, c, m) over ``present``."""
    ex = np.stack(masks)[:, :wrong.shape[1], :wrong.shape[2]] & present
    w = wrong & present
    tp = int((ex & w).sum())
    return {"wrong": int(w.sum()), "excluded": int(ex.sum()), "caught": tp, "false_exclusions": int((ex & ~w).sum()),
            "recall": tp / int(w.sum()) if w.any() else None,
            "precision": tp / int(ex.sum()) if ex.any() else None,
            "caught_by_kind": None}


def _events(learner: OnlineLearner) -> list[dict]:
    return [{k: e.to_dict()[k] for k in ("t", "kind", "module", "cameras", "features", "detected_at",
                                         "samples_used", "confident")} for e in learner.events]


def _changes(learner: OnlineLearner) -> list:
    """The events that changed the model (``unexplained`` keeps it)."""
    return [e for e in learner.events if e.kind != "unexplained"]


def run_cell(family: str, seed: int, stream: int = 40) -> dict:
    """One cell (module docstring): a JSON-ready row."""
    cell = zoo_cell(family, 2, seed)
    row: dict = {"family": family, "seed": seed, "error": ""}
    tr = cell.dataset(TRAIN_SAMPLES, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    t0 = time.perf_counter()
    try:
        model = learn(tr, seed=seed).model
    except Exception as ex:  # a failing cell is a row of the table
        row["error"] = f"learn: {type(ex).__name__}: {ex}"
        return row
    row["learn_s"] = time.perf_counter() - t0

    def held_out(m, test) -> float:
        return float(error_stats(m.predict_np(test.joints), test.pixels)["mean"])

    before = held_out(model, te)
    row.update(floor=floor, clean_ratio=before / floor)

    # 1. the unchanged cell; the same samples uncorrupted as a control (what the learner does without wrong detections)
    clean = cell.dataset(stream, 3000 + seed, NOISE)
    lc, _ = stream_through(model, clean)
    cr = corrupt(clean, seed)
    t0 = time.perf_counter()
    lr, scr = stream_through(model, cr.dataset)
    after = held_out(lr.model, te)
    present = cr.dataset.observed
    sc = screen_scores(scr.masks, cr.wrong, present)
    ex = np.stack(scr.masks)[:, :cr.wrong.shape[1], :cr.wrong.shape[2]] & present
    sc["caught_by_kind"] = {k: [int((ex & cr.kinds[k] & present).sum()), int((cr.kinds[k] & present).sum())]
                            for k in KINDS}
    row["unchanged"] = {"samples": stream, "injected": cr.info, "alarms": len(lr.alarms),
                        "false_relearns": len(_changes(lr)), "events": _events(lr),
                        "test_before_px": before, "test_after_px": after, "ratio": after / before,
                        "screen": sc, "seconds": time.perf_counter() - t0,
                        "clean_control": {"alarms": len(lc.alarms), "false_relearns": len(_changes(lc)),
                                          "events": _events(lc), "ratio": held_out(lc.model, te) / before}}

    # 2. a camera bumped half way
    k = seed % cell.c
    half = stream // 2
    cell_b = bumped(cell, k, np.random.default_rng(7000 + seed))
    d1, d2 = cell.dataset(half, 4000 + seed, NOISE), cell_b.dataset(stream - half, 5000 + seed, NOISE)
    ds = Dataset(np.concatenate([d1.joints, d2.joints]), np.concatenate([d1.pixels, d2.pixels]), d1.image_size,
                 d1.intrinsics, None, {})
    crb = corrupt(ds, 100 + seed)
    te_b = cell_b.dataset(TEST_SAMPLES, 6000 + seed, NOISE)
    floor_b = error_stats(te_b.extra["true_pixels"], te_b.pixels)["mean"]
    t0 = time.perf_counter()
    lb, scb = stream_through(model, crb.dataset)
    changes = _changes(lb)
    hit = [e for e in changes if e.kind in ("camera-moved", "camera-changed") and e.cameras == [k] and e.t >= half]
    first = hit[0] if hit else None
    row["bump"] = {"samples": stream, "bump_at": half, "camera": k, "deg": BUMP_DEG, "mm": BUMP_MM,
                   "injected": crb.info, "alarms": len(lb.alarms), "events": _events(lb),
                   "found": first is not None,
                   "found_after": None if first is None else int(first.t - half + 1),
                   "first_alarm_after": None if first is None else int(first.detected_at - half + 1),
                   "adoptions": len(hit),  # the bumped camera re-learned again while its fit converges
                   "false_changes": len(changes) - len(hit),
                   "model_before_on_bumped_px": held_out(model, te_b), "floor_px": floor_b,
                   "test_after_px": held_out(lb.model, te_b),
                   "ratio": held_out(lb.model, te_b) / floor_b,
                   "screen": screen_scores(scb.masks, crb.wrong, crb.dataset.observed),
                   "seconds": time.perf_counter() - t0}
    return row


def _task(args: tuple) -> dict:
    import torch

    torch.set_num_threads(1)
    return run_cell(*args)


def summarize(rows: list[dict]) -> dict:
    ok = [r for r in rows if not r["error"]]
    u = [r["unchanged"] for r in ok]
    b = [r["bump"] for r in ok]
    tot = {k: sum(x["screen"][k] for x in u) for k in ("wrong", "caught", "excluded", "false_exclusions")}
    after = [x["found_after"] for x in b if x["found"]]
    return {
        "family": rows[0]["family"], "cells": len(rows), "failed": len(rows) - len(ok),
        "alarms_unchanged": int(sum(x["alarms"] for x in u)),
        "false_relearns": int(sum(x["false_relearns"] for x in u)),
        "unexplained_unchanged": int(sum(e["kind"] == "unexplained" for x in u for e in x["events"])),
        "clean_control_alarms": int(sum(x.get("clean_control", {}).get("alarms", 0) for x in u)),
        "clean_control_false_relearns": int(sum(x.get("clean_control", {}).get("false_relearns", 0) for x in u)),
        "false_relearns_also_clean": int(sum(x["false_relearns"] > 0 and x.get("clean_control", {}).get(
            "false_relearns", 0) > 0 for x in u)),
        "cells_without_false_relearn": int(sum(x["false_relearns"] == 0 for x in u)),
        "unchanged_ratio_max": float(max((x["ratio"] for x in u), default=np.nan)),
        "unchanged_ratio_median": float(np.median([x["ratio"] for x in u])) if u else float("nan"),
        "cells_unchanged_ok": int(sum(x["ratio"] <= UNCHANGED_RATIO for x in u)),
        "screen_recall": tot["caught"] / max(1, tot["wrong"]),
        "screen_precision": tot["caught"] / max(1, tot["excluded"]),
        "screen_wrong": tot["wrong"], "screen_caught": tot["caught"], "screen_false": tot["false_exclusions"],
        "bump_found": int(sum(x["found"] for x in b)),
        "bump_found_after_median": float(np.median(after)) if after else None,
        "bump_found_after_max": int(max(after)) if after else None,
        "bump_false_changes": int(sum(x["false_changes"] for x in b)),
        "bump_adoptions_max": int(max((x.get("adoptions", 0) for x in b), default=0)),
        "unexplained_bump": int(sum(e["kind"] == "unexplained" for x in b for e in x["events"])),
        "bump_ratio_median": float(np.median([x["ratio"] for x in b])) if b else float("nan"),
        "bump_ratio_max": float(max((x["ratio"] for x in b), default=np.nan)),
        "cells_repaired": int(sum(x["found"] and x["ratio"] <= REPAIRED_RATIO for x in b)),
    }


def outlier_online_eval(families=FAMILIES, cells: int = 6, stream: int = 40, jobs: int = 1, partial=None) -> dict:
    """The whole evaluation (module docstring) as one JSON-ready dict; ``partial(result)`` after every cell."""
    t0 = time.perf_counter()
    tasks = [(f, s, stream) for s in range(cells) for f in families]
    rows: list[dict] = []
    cfg = {"families": list(families), "cells": cells, "stream": stream, "train": TRAIN_SAMPLES, "cameras": 2,
           "noise": NOISE, "test_samples": TEST_SAMPLES, "bump_deg": BUMP_DEG, "bump_mm": BUMP_MM,
           "unchanged_ratio": UNCHANGED_RATIO, "repaired_ratio": REPAIRED_RATIO, "jobs": jobs,
           "corruption": "sim.corrupt.corrupt defaults: displaced 0.05 (5-60 px), swaps 0.02, flip "
           "(flip_share 0.10), half_hidden 0.5, occlusion edge",
           "command": f"dvs outlier-eval --online --families {' '.join(families)} --cells {cells} --stream {stream} "
           f"--jobs {jobs}"}

    def result() -> dict:
        rs = sorted(rows, key=lambda r: (r["family"], r["seed"]))
        summ = [summarize(fr) for f in families if (fr := [r for r in rs if r["family"] == f])]
        n = sum(s["cells"] for s in summ)
        checks = {"no_false_relearn": all(s["false_relearns"] == 0 for s in summ),
                  "unchanged_within_1.05": sum(s["cells_unchanged_ok"] for s in summ) == n,
                  "bump_found_everywhere": sum(s["bump_found"] for s in summ) == n,
                  "bump_repaired_everywhere": sum(s["cells_repaired"] for s in summ) == n}
        return {"summary": summ, "checks": checks, "rows": rs,
                "config": {**cfg, "tasks": len(tasks), "tasks_done": len(rows)},
                "machine": machine_info(), "seconds": time.perf_counter() - t0}

    def take(row: dict) -> None:
        rows.append(row)
        if partial is not None:
            partial(result())
        if row["error"]:
            log.info(f"[{len(rows)}/{len(tasks)}] {row['family']} cell {row['seed']}: {row['error'][:120]}")
            return
        u, b = row["unchanged"], row["bump"]
        log.info(f"[{len(rows)}/{len(tasks)}] {row['family']} cell {row['seed']}: unchanged {u['alarms']} alarms, "
                 f"{u['false_relearns']} re-learns, ratio {u['ratio']:.3f}, screen {u['screen']['caught']}/"
                 f"{u['screen']['wrong']}; bump found {b['found']} after {b['found_after']}, "
                 f"{b['false_changes']} false, ratio {b['ratio']:.3f}")

    if jobs <= 1:
        for args in tasks:
            take(_task(args))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            for fu in as_completed([ex.submit(_task, args) for args in tasks]):
                take(fu.result())
    return result()


def _f(x, p: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{p}f}"


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def section(r: dict) -> str:
    """The markdown of an ``outlier_online_eval`` result (``docs/outliers_online.md``)."""
    cfg = r["config"]
    done = cfg.get("tasks_done", 0) < cfg.get("tasks", 0)
    L = ["## Wrong detections: the online learner", "",
         f"`{cfg['command']} --out docs/outliers_online.json` ({r['seconds'] / 60:.0f} min, "
         f"{cfg['jobs']} worker(s) on a shared 2-core machine"
         + (f"; stopped after {cfg['tasks_done']} of {cfg['tasks']} cells: the rows below are those finished"
            if done else "") + ").", "",
         f"Zoo cells, {cfg['cameras']} cameras, 3 markers; model learned from {cfg['train']} clean samples at "
         f"{cfg['noise']} px, then {cfg['stream']}-sample streams corrupted by `sim.corrupt` ({cfg['corruption']}) "
         "fed one at a time to `OnlineLearner` as `dvs update` feeds it. *Unchanged*: the same cell; any model "
         "change is a false re-learn; ratio = clean held-out error after / before the stream (target <= "
         f"{cfg['unchanged_ratio']}). Screen = wrong observations `online.screen` excluded / present. *Bump*: "
         f"one camera turned {cfg['bump_deg']:g} deg and moved {cfg['bump_mm']:g} mm from the middle sample on; "
         "found = `camera-moved` of that camera; after = samples from the bump to the adoption (1: the first "
         "sample after it); adoptions = how often that camera was re-learned after the bump (a later alarm while "
         "its first fit converges starts a new attribution); false = any other change; ratio = "
         f"held-out error on the bumped cell / its clean floor (target <= {cfg['repaired_ratio']}).", "",
         "| robot | cells | unchanged: alarms | false re-learns | ratio median / max | screen caught | "
         "correct excluded | bump: found | after median / max | adoptions max | false changes | ratio median / max |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in r["summary"]:
        n = s["cells"] - s["failed"]
        L.append(f"| {s['family']} | {n} | {s['alarms_unchanged']} | {s['false_relearns']} | "
                 f"{_f(s['unchanged_ratio_median'])} / {_f(s['unchanged_ratio_max'])} | "
                 f"{s['screen_caught']}/{s['screen_wrong']} ({_pct(s['screen_recall'])}) | {s['screen_false']} | "
                 f"{s['bump_found']}/{n} | {_f(s['bump_found_after_median'], 0)} / "
                 f"{s['bump_found_after_max'] if s['bump_found_after_max'] is not None else '-'} | "
                 f"{s.get('bump_adoptions_max', '-')} | {s['bump_false_changes']} | "
                 f"{_f(s['bump_ratio_median'])} / {_f(s['bump_ratio_max'])} |")
    rows = [x for x in r["rows"] if not x["error"]]
    if rows:
        kinds = {k: [sum(x["unchanged"]["screen"]["caught_by_kind"][k][i] for x in rows) for i in (0, 1)]
                 for k in KINDS}
        L += ["", "Screen catch by kind (unchanged streams, all cells): "
              + "; ".join(f"{k} {a}/{b}" for k, (a, b) in kinds.items()) + "."]
        L += ["", "Control: the same unchanged streams without the corruption: "
              f"{sum(s.get('clean_control_alarms', 0) for s in r['summary'])} alarms, "
              f"{sum(s.get('clean_control_false_relearns', 0) for s in r['summary'])} false re-learns; of the cells "
              "with a false re-learn under corruption, "
              f"{sum(s.get('false_relearns_also_clean', 0) for s in r['summary'])} re-learn falsely without it too "
              "(the learned model, not the wrong detections)."]
        L += ["", "`unexplained` reports (alarms no module explains; the model is kept, so no re-learn): "
              f"{sum(s.get('unexplained_unchanged', 0) for s in r['summary'])} on the unchanged streams, "
              f"{sum(s.get('unexplained_bump', 0) for s in r['summary'])} on the bumped ones."]
    failed = [x for x in r["rows"] if x["error"]]
    if failed:
        L += ["", "Failed cells: " + "; ".join(f"{x['family']} {x['seed']}: {x['error'][:100]}" for x in failed)]
    ck = r.get("checks", {})
    L += ["", "Checks: " + "; ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in ck.items()) + "."]
    return "\n".join(L) + "\n"


def run_from_args(a) -> int:
    """``dvs outlier-eval --online``: the parsed options ``a`` (``durablevs.cli.robust``) -> exit status."""
    progress_to_stderr(log)
    for flag, v in (("--cells", a.cells), ("--stream", a.stream), ("--jobs", a.jobs)):
        if v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    if a.stream < 4:
        raise DVSError(f"--stream must be >= 4 samples (half before the bump, half after), found {a.stream}")

    def write(r: dict) -> None:
        write_json_and_md(a.out, r, section)

    r = outlier_online_eval(tuple(a.families), a.cells, a.stream, a.jobs, partial=write)
    write(r)
    print_result(r, a.json, section)
    return 0


def main(argv=None) -> int:
    return dvs_main(["outlier-eval", "--online", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
