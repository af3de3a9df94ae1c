"""The eye-in-hand learning evaluation (issue 20, first "Must show"): ``learn`` on the independent cells of
``durablevs.sim.zoo_hand``.

``dvs hand-eval [--rigs hand mixed] [--robots ur5 iiwa7 random6] [--cells 20] [--samples 50] [--json] [--out FILE]``
(or ``python -m durablevs.experiments.hand_eval ...``).

Per rig x robot x cell seed (``run_cell``): ``learn`` on ``samples`` samples at 0.4 px, tested on 100 held-out
ones; ratio = mean error of the learned model against the noisy test pixels / the floor, the mean
|noisy - noise-free| pixel distance on the same test set (as ``experiments.zoo_eval`` defines it). Pass:
ratio <= 1.05; a row passes with >= 19 of 20 cells (the same share of fewer cells). Also the in-process learn
seconds (disturbed by whatever else runs on the machine), the fit verdict (``fit.explains``) and the hand-eye
error: the learned hand camera's motion between test samples against the truth's (rotation in degrees,
translation relative to the true motion), which checks T_ee_cam and the kinematics together without
depending on the gauge.

``--out`` is rewritten atomically after every cell (a long run keeps what it has); progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import time

import numpy as np
import torch

from durablevs.core.metrics import error_stats
from durablevs.core.model import camera_extrinsics
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.experiments.zoo_eval import NOISE, PASS_RATIO, TEST_SAMPLES, fit_verdict
from durablevs.io.atomic import write_json_atomic
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.learn import learn
from durablevs.sim.zoo_hand import make_hand_cell

log = logging.getLogger(__name__)
RIGS = ("hand", "mixed")
ROBOTS = ("ur5", "iiwa7", "random6")
NEED_SHARE = 19 / 20
OUT = "docs/eye_in_hand.json"


def rotation_deg(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) rotation angle in degrees."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def hand_eye_error(model, cell, q: np.ndarray) -> dict:
    """Camera 0's motion between consecutive samples q (T, n), learned against true: the median rotation error
    (deg) and translation error over the true translation (the learned model's units are scaled to the truth's
    by their median motion ratio first). Gauge-free: relative motions of the camera in its own frame."""
    P = model.params()
    with torch.no_grad():
        T_we = model.kinematics(torch.as_tensor(q))
        T_cw = camera_extrinsics(T_we, P.T_cam_world, model.camera_mount)[:, 0].numpy()  # (T, 4, 4)
    T_true = cell.camera_poses(q)[:, 0]  # camera 0 is the hand camera of every zoo_hand rig
    rel_l = T_cw[1:] @ np.linalg.inv(T_cw[:-1])
    rel_t = T_true[1:] @ np.linalg.inv(T_true[:-1])
    tl, tt = np.linalg.norm(rel_l[:, :3, 3], axis=1), np.linalg.norm(rel_t[:, :3, 3], axis=1)
    s = float(np.median(tt / np.maximum(tl, 1e-12)))
    rot = rotation_deg(rel_l[:, :3, :3] @ np.swapaxes(rel_t[:, :3, :3], -1, -2))
    trans = np.linalg.norm(s * rel_l[:, :3, 3] - rel_t[:, :3, 3], axis=1) / np.maximum(tt, 1e-12)
    return {"rotation_deg": float(np.median(rot)), "translation_rel": float(np.median(trans))}


def run_cell(robot: str, rig: str, seed: int, samples: int = 50) -> dict:
    """One cell (see the module docstring): a JSON-ready row."""
    cell = make_hand_cell(robot, seed, rig)
    tr = cell.dataset(samples, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    row: dict = {"robot": robot, "rig": rig, "seed": seed, "n": cell.n, "m": cell.m, "c": cell.c,
                 "samples": samples, "floor": floor, "error": ""}
    t = time.perf_counter()
    try:
        res = learn(tr, seed=seed)
    except Exception as ex:  # a failing cell is a result of the table, not a crash of it
        row.update(learn_s=time.perf_counter() - t, test_error=float("inf"), ratio=float("inf"), explains=None,
                   fit_reason="", error=f"{type(ex).__name__}: {ex}")
        return row
    row["learn_s"] = time.perf_counter() - t
    e = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
    e = e if np.isfinite(e) else float("inf")
    explains, reason = fit_verdict(res)
    row.update(test_error=e, ratio=e / floor, explains=explains, fit_reason=reason,
               lens=res.model.meta.get("distortion", {}).get("models"),
               excluded=res.model.meta.get("outliers", {}).get("excluded"))
    try:
        row["hand_eye"] = hand_eye_error(res.model, cell, te.joints)
    except Exception as ex:
        row["hand_eye"] = {"error": f"{type(ex).__name__}: {ex}"}
    return row


def summarise(rows: list[dict]) -> list[dict]:
    """Per rig x robot: cells, passed (ratio <= PASS_RATIO), the median / worst ratio, the median learn seconds,
    cells whose fit verdict said 'explains', and whether the row meets >= 19/20."""
    out = []
    keys = sorted({(r["rig"], r["robot"]) for r in rows}, key=lambda k: (RIGS.index(k[0]) if k[0] in RIGS else 9,
                                                                       k[1]))
    for rig, robot in keys:
        rs = [r for r in rows if r["rig"] == rig and r["robot"] == robot]
        ratios = [r["ratio"] for r in rs]
        passed = sum(1 for x in ratios if x <= PASS_RATIO)
        rot = [r["hand_eye"]["rotation_deg"] for r in rs if "rotation_deg" in r.get("hand_eye", {})]
        out.append({"rig": rig, "robot": robot, "cells": len(rs), "passed": passed,
                    "median_ratio": statistics.median(ratios), "worst_ratio": max(ratios),
                    "median_learn_s": statistics.median(r["learn_s"] for r in rs),
                    "explains": sum(1 for r in rs if r.get("explains")),
                    "median_hand_eye_rotation_deg": statistics.median(rot) if rot else None,
                    "meets": passed >= NEED_SHARE * len(rs)})
    return out


def run(rigs=RIGS, robots=ROBOTS, cells: int = 20, samples: int = 50, out: str | None = None) -> dict:
    """Every rig x robot x seed 0..cells-1, one cell at a time; the result (rows, summary, machine)."""
    rows: list[dict] = []
    result: dict = {}
    t0 = time.perf_counter()
    for seed in range(cells):  # seeds outermost: a cut-short run still covers every row
        for rig in rigs:
            for robot in robots:
                row = run_cell(robot, rig, seed, samples)
                rows.append(row)
                log.info(f"{rig} {robot} seed {seed}: ratio {row['ratio']:.3f}, learn {row['learn_s']:.1f} s"
                         + (f", {row['error']}" if row["error"] else ""))
                result = {"command": "dvs hand-eval", "rigs": list(rigs), "robots": list(robots), "cells": cells,
                          "samples": samples, "noise_px": NOISE, "test_samples": TEST_SAMPLES,
                          "pass_ratio": PASS_RATIO, "rows": rows, "summary": summarise(rows),
                          "seconds": time.perf_counter() - t0, "machine": machine_info(),
                          "note": "learn seconds measured on a shared, loaded machine"}
                if out:
                    write_json_atomic(out, to_jsonable(result))
    return result


def section(result: dict) -> str:
    """The markdown table of a ``dvs hand-eval`` result."""
    lines = [f"Eye-in-hand learning on `sim.zoo_hand` cells (`{result.get('command', 'dvs hand-eval')}`): "
             f"{result['samples']} training samples at {result['noise_px']} px, {result['test_samples']} held-out "
             f"test samples; ratio = mean test error / noise floor; pass <= {result['pass_ratio']}x, a row needs "
             ">= 19/20 (the same share of fewer cells). Learn seconds on a shared, loaded machine.", "",
             "| rig | robot | cells | <= 1.05x | median ratio | worst | fit explains | hand-eye rot. (deg) "
             "| median learn s | meets |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in result["summary"]:
        rot = s.get("median_hand_eye_rotation_deg")
        lines.append(f"| {s['rig']} | {s['robot']} | {s['cells']} | {s['passed']}/{s['cells']} | "
                     f"{s['median_ratio']:.3f} | {s['worst_ratio']:.3f} | {s['explains']}/{s['cells']} | "
                     f"{'-' if rot is None else f'{rot:.3f}'} | {s['median_learn_s']:.1f} | "
                     f"{'yes' if s['meets'] else 'no'} |")
    return "\n".join(lines) + "\n"


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rigs", nargs="+", default=list(RIGS), choices=RIGS)
    p.add_argument("--robots", nargs="+", default=list(ROBOTS))
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--json", action="store_true", help="the summary as JSON on stdout (else the markdown table)")
    p.add_argument("--out", help="write the whole result, rows included, to this JSON file (atomically)")


def run_from_args(a) -> int:
    progress_to_stderr(log)
    result = run(a.rigs, a.robots, a.cells, a.samples, a.out)
    print(json.dumps(to_jsonable(result["summary"]), indent=1) if a.json else section(result))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m durablevs.experiments.hand_eval", description=__doc__)
    add_args(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
