"""The lens-distortion evaluation (issue 16, "Must show", distortion lines) on cells of the independent
generator ``durablevs.sim.zoo`` (numpy DH chain + ``cv2.projectPoints`` with the cell's distortion).

``dvs dist-eval [--families ur5 iiwa7 random6] [--cells 20] [--samples 50] [--undistorted-cells 20]
[--json] [--out docs/distortion.json]``.

* distorted cells (``zoo.make_distorted_zoo_cell``: k1 in [-0.4, 0.2], k2 in [-0.2, 0.2], |p1|, |p2| <= 0.002,
  1280x720 or 1200x800, f 800-1300 px, 0.4 px noise): ``learn`` (distortion "auto", no nominal distortion in
  the dataset: the priors are at zero) on ``samples`` samples, tested on 100 held-out ones; ratio = mean test
  error / floor (the mean |noisy - noise-free| distance on the test set). Beside it the pinhole-only model
  (``distortion="none"``) on the same cells. Pass: ratio <= 1.05.
* undistorted cells (the default zoo cells, unchanged): was distortion selected for any camera? Pass: not.

Rows run one after the other in this process (run with ``nice``); ``--out`` is written atomically;
:func:`section` renders the JSON as markdown (``docs/distortion.md``).
"""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.experiments.common import machine_info
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.learn import learn
from durablevs.sim.zoo import make_distorted_zoo_cell, make_zoo_cell

log = logging.getLogger(__name__)
PASS_RATIO = 1.05
NOISE = 0.4
TEST_SAMPLES = 100
FAMILIES = ("ur5", "iiwa7", "random6")


def _learned(tr, te, floor, mode: str) -> dict:
    assert te.pixels is not None and tr.pixels is not None
    t = time.perf_counter()
    try:
        res = learn(tr, distortion=mode)
    except Exception as ex:  # a failed cell is a row, not a crash
        return {"mode": mode, "ratio": float("inf"), "error": f"{type(ex).__name__}: {ex}", "learn_s": 0.0}
    secs = time.perf_counter() - t
    e = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
    d = res.model.meta.get("distortion") or {}
    return {"mode": mode, "test_error": e, "ratio": e / floor, "learn_s": secs,
            "models": d.get("models", ["none"] * tr.c), "coefficients": d.get("coefficients"),
            "bic": d.get("bic"), "fits": d.get("fits", 0)}


def run_distorted(family: str, seed: int, samples: int = 50, pinhole: bool = True) -> dict:
    cell = make_distorted_zoo_cell(family, 2, seed)
    tr = cell.dataset(samples, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    assert te.pixels is not None
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    row = {"family": family, "seed": seed, "true_distortion": cell.distortion.tolist(),
           "image_size": cell.image_size[0].tolist(), "focal": cell.K_true[:, 0].tolist(), "floor": floor,
           "learned": _learned(tr, te, floor, "auto")}
    if pinhole:
        row["pinhole"] = _learned(tr, te, floor, "none")
    return row


def run_undistorted(family: str, seed: int, samples: int = 50) -> dict:
    cell = make_zoo_cell(family, 2, seed)
    tr = cell.dataset(samples, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    assert te.pixels is not None
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    r = _learned(tr, te, floor, "auto")
    return {"family": family, "seed": seed, "floor": floor, "learned": r,
            "selected": any(mo != "none" for mo in r.get("models", []))}


def summarise(fams: dict) -> None:
    """Fill each family's counts from its rows (in place)."""
    for f in fams.values():
        rows, und = f["distorted"], f["undistorted"]
        ratios = [r["learned"]["ratio"] for r in rows]
        f.update({
            "distorted_pass": int(sum(x <= PASS_RATIO for x in ratios)), "distorted_cells": len(rows),
            "pinhole_pass": int(sum(r["pinhole"]["ratio"] <= PASS_RATIO for r in rows if "pinhole" in r)),
            "pinhole_cells": int(sum("pinhole" in r for r in rows)),
            "median_ratio": float(np.median(ratios)) if ratios else None,
            "median_pinhole_ratio": float(np.median([r["pinhole"]["ratio"] for r in rows if "pinhole" in r]))
            if any("pinhole" in r for r in rows) else None,
            "undistorted_not_selected": int(sum(not u["selected"] for u in und)), "undistorted_cells": len(und),
        })


def run(families=FAMILIES, cells: int = 20, undistorted_cells: int = 20, samples: int = 50,
        first_seed: int = 0, out_path: str | None = None, pinhole: bool = True) -> dict:
    """Seed by seed over the families (so that a run cut short covers every family); the JSON is rewritten at
    ``out_path`` after every cell (atomically), with the counts of the rows done so far."""
    args = sys.argv[1:]
    args = args[1:] if args[:1] == ["dist-eval"] else args
    out: dict = {"command": " ".join(["dvs", "dist-eval"] + args), "families": {}, "pass_ratio": PASS_RATIO,
                 "samples": samples, "noise_px": NOISE, "machine": machine_info(), "complete": False}
    fams = out["families"]
    for fam in families:
        fams[fam] = {"distorted": [], "undistorted": []}
    for s in range(first_seed, first_seed + max(cells, undistorted_cells)):
        for fam in families:
            if s < first_seed + cells:
                r = run_distorted(fam, s, samples, pinhole)
                fams[fam]["distorted"].append(r)
                print(f"[dist-eval] {fam} seed {s}: learned {r['learned']['ratio']:.3f} "
                      f"{r['learned'].get('models')} pinhole {r.get('pinhole', {}).get('ratio', float('nan')):.3f}",
                      file=sys.stderr, flush=True)
            if s < first_seed + undistorted_cells:
                u = run_undistorted(fam, s, samples)
                fams[fam]["undistorted"].append(u)
                print(f"[dist-eval] {fam} undistorted seed {s}: selected {u['selected']} "
                      f"ratio {u['learned']['ratio']:.3f}", file=sys.stderr, flush=True)
            summarise(fams)
            if out_path:
                write_outputs(out_path, to_jsonable(out))
    out["complete"] = True
    summarise(fams)
    return out


def write_outputs(path: str, d: dict) -> None:
    """The JSON at ``path`` and its markdown (``section``) next to it (.md), both atomically."""
    write_json_atomic(path, d)
    md = path[:-5] + ".md" if path.endswith(".json") else path + ".md"
    text = section(d)
    atomic_write(md, lambda f: f.write(text.encode()))


def _f(x, nd=3) -> str:
    return "-" if x is None else (f"{x:.{nd}f}" if np.isfinite(x) else "inf")


def section(d: dict) -> str:
    """The markdown of a ``dvs dist-eval`` JSON (docs/distortion.md)."""
    lines = ["## Lens distortion (issue 16)", "",
             f"Command: `{d.get('command', 'dvs dist-eval')}`; {d.get('samples')} training samples, "
             f"{d.get('noise_px')} px noise, 100 test samples; pass: learned / floor <= {d.get('pass_ratio')}.", "",
             "| robot | distorted cells passing (learned, auto) | pinhole-only passing | median ratio learned | "
             "median ratio pinhole | undistorted cells with no distortion selected |",
             "| --- | --- | --- | --- | --- | --- |"]
    for fam, f in d["families"].items():
        lines.append(f"| {fam} | {f['distorted_pass']}/{f['distorted_cells']} | {f['pinhole_pass']}/"
                     f"{f.get('pinhole_cells', f['distorted_cells'])} | {_f(f['median_ratio'])} | "
                     f"{_f(f['median_pinhole_ratio'])} | "
                     f"{f['undistorted_not_selected']}/{f['undistorted_cells']} |")
    lines += ["", "Per distorted cell (k1, k2 of each camera; the models chosen by BIC):", "",
              "| robot | seed | k1 | k2 | models chosen | learned / floor | pinhole / floor | learn s (auto) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for fam, f in d["families"].items():
        for r in f["distorted"]:
            td = np.asarray(r["true_distortion"])
            lines.append(f"| {fam} | {r['seed']} | {', '.join(f'{x:.2f}' for x in td[:, 0])} | "
                         f"{', '.join(f'{x:.2f}' for x in td[:, 1])} | {', '.join(r['learned'].get('models', []))} | "
                         f"{_f(r['learned']['ratio'])} | {_f(r.get('pinhole', {}).get('ratio'))} | "
                         f"{_f(r['learned']['learn_s'], 1)} |")
    if not d.get("complete", True):
        lines += ["", "**Partial run**: the counts above are over the cells finished when the run was stopped."]
    lines += ["", "Learning times were taken on a shared machine (other jobs running): indicative only.", ""]
    return "\n".join(lines)


def zoo_unchanged(new: dict, old: dict) -> dict:
    """A ``dvs zoo-eval --out`` JSON of this code (``new``) against the committed one (``old``, docs/zoo.json):
    per (family, cameras, seed) present in both, the two learned/floor ratios and their difference."""
    key = lambda r: (r["family"], r["cameras"], r["seed"])  # noqa: E731
    old_rows = {key(r): r for r in old.get("rows", [])}
    rows = [{"family": r["family"], "cameras": r["cameras"], "seed": r["seed"], "ratio": r["ratio"],
             "ratio_before": old_rows[key(r)]["ratio"], "difference": r["ratio"] - old_rows[key(r)]["ratio"]}
            for r in new.get("rows", []) if key(r) in old_rows]
    diffs = [abs(r["difference"]) for r in rows]
    return {"rows": rows, "cells": len(rows), "max_abs_difference": max(diffs) if diffs else None}


def zoo_section(z: dict) -> str:
    """Markdown of ``zoo_unchanged``."""
    lines = ["## Undistorted accuracy unchanged (zoo-eval subset)", "",
             f"{z['cells']} zoo cells learned by this code (distortion auto) next to the committed docs/zoo.json; "
             f"largest |ratio difference| {_f(z['max_abs_difference'], 4)}.", "",
             "| robot | cameras | seed | learned / floor now | before |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['family']} | {r['cameras']} | {r['seed']} | {_f(r['ratio'], 4)} | {_f(r['ratio_before'], 4)} |"
              for r in z["rows"]]
    return "\n".join(lines + [""])


def _command_lens(command: str) -> str | None:
    """The ``--distortion`` value of a sim_eval command line (runs stored before the rows named their lens)."""
    for tok in command.split():
        if tok.startswith("--distortion="):
            return tok.split("=", 1)[1]
    toks = command.split()
    return toks[toks.index("--distortion") + 1] if "--distortion" in toks[:-1] else None


def _lens_text(coeffs) -> str:
    """(5,) or (8,) OpenCV coefficients -> 'k1 = -0.3' style text of the non-zero ones."""
    names = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
    parts = [f"{n} = {float(x):.3g}" for n, x in zip(names, coeffs) if float(x) != 0.0]
    return ", ".join(parts) or "none"


def pybullet_section(d: dict) -> str:
    """Markdown of a ``python -m durablevs.experiments.sim_eval --distortion ... --json`` result (PyBullet cells
    whose cameras render through a lens; learning from the detections with no nominal lens). Rows that name
    their lens (``true_distortion``, ``image_size``, ``true_focal_px``, the learner's ``lens_models`` and
    ``lens_coefficients``, ``lens_shift_px``) get a second table; older runs name it from the command line."""
    rows = d.get("rows", [])
    r0 = rows[0] if rows else {}
    if "true_distortion" in r0:
        W, H = r0.get("image_size", ["?", "?"])
        f = r0.get("true_focal_px", [None])[0]
        lens = (f"{_lens_text(r0['true_distortion'][0])} on every camera, {W}x{H} images, f = "
                f"{_f(f, 0)} px (the exact model is monotonic over the whole image: "
                "`sim.pybullet.cell.check_lens_unfolded`)")
    else:
        cmd = _command_lens(d.get("command", ""))
        lens = (f"{_lens_text([float(x) for x in cmd.split(',')])} on every camera (from the command), "
                "640x480 images, f = 579 px" if cmd else "not recorded")
    lines = ["## PyBullet cells with a distorted camera", "", f"Command: `{d.get('command', '')}`.", "",
             f"Lens: {lens}. Learned with `dvs learn` (lens choice `--distortion auto`, no nominal lens in the "
             "dataset); tested with `dvs eval` on held-out samples against the detections, beside the true "
             "geometry (true cameras and lens) on the same detections.", "",
             "| robot | samples (train + test) | learned test error mean (px) | true geometry mean (px) | "
             "learned / true | detection rate | false corners (> 5 px) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['env']} | {r.get('train')} + {r.get('test')} | "
                     f"{_f(r.get('learned_test_error_px', {}).get('mean'))} | "
                     f"{_f(r.get('true_geometry_error_px', {}).get('mean'))} | {_f(r.get('ratio_mean'))} | "
                     f"{_f(r.get('detection_rate'))} | {r.get('false_corners')} |")
    if any("lens_models" in r or "lens_shift_px" in r for r in rows):
        lines += ["", "| robot | lens chosen per camera | learned k1 / k2 per camera | lens shift of the detected "
                  "corners mean / max (px) | farthest detection (normalised radius) |",
                  "| --- | --- | --- | --- | --- |"]
        for r in rows:
            co = r.get("lens_coefficients") or []
            k12 = ", ".join(f"{_f(c[0])} / {_f(c[1])}" for c in co) if co else "-"
            sh = r.get("lens_shift_px") or {}
            lines.append(f"| {r['env']} | {', '.join(r.get('lens_models') or ['-'])} | {k12} | "
                         f"{_f(sh.get('mean'), 1)} / {_f(sh.get('max'), 1)} | {_f(sh.get('max_normalised_radius'))} |")
        corner = ""
        if "image_size" in r0 and r0.get("true_focal_px"):
            W, H = r0["image_size"]
            corner = f" (the image corner is at {_f(float(np.hypot(W - 1, H - 1)) / 2 / r0['true_focal_px'][0])})"
        lines += ["", "Lens shift: |distorted - pinhole projection| of the true corners with the true camera, where "
                  "a corner was detected. Farthest detection: the largest distance of a detected corner from the "
                  f"principal point, in focal lengths{corner}."]
    lines += ["", f"Pass (learned / true <= 1.1 on every robot): {d.get('learning_ok')}.", ""]
    return "\n".join(lines)


def run_from_args(a) -> int:
    if getattr(a, "render_pybullet", None):
        with open(a.render_pybullet) as f:
            text = pybullet_section(json.load(f))
        md = a.render_pybullet[:-5] + ".md" if a.render_pybullet.endswith(".json") else a.render_pybullet + ".md"
        atomic_write(md, lambda f: f.write(text.encode()))
        print(text)
        return 0
    if a.zoo_check:
        with open(a.zoo_check[0]) as f:
            new = json.load(f)
        with open(a.zoo_check[1]) as f:
            old = json.load(f)
        z = zoo_unchanged(new, old)
        if a.out:
            write_json_atomic(a.out, to_jsonable(z))
            md = a.out[:-5] + ".md" if a.out.endswith(".json") else a.out + ".md"
            text = zoo_section(z)
            atomic_write(md, lambda f: f.write(text.encode()))
        print(json.dumps(to_jsonable(z)) if a.json else zoo_section(z))
        return 0
    d = to_jsonable(run(a.families, a.cells, a.undistorted_cells, a.samples, a.first_seed, a.out,
                        not getattr(a, "no_pinhole", False)))
    if a.out:
        write_outputs(a.out, d)
    if a.json:
        print(json.dumps(d))
    else:
        print(section(d))
    return 0
