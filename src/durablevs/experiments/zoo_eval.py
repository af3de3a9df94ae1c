"""The zoo evaluation (issue 15, "Must show"): learning, shuffled joints and inference on cells of the
independent generator ``durablevs.sim.zoo``.

``dvs zoo-eval [--families ...] [--cameras 2 3] [--cells 20] [--samples 50] [--jobs 2] [--json] [--out FILE]``
(or ``python -m durablevs.experiments.zoo_eval ...``).

Per family x camera count x cell seed (``run_cell``):

* learning: ``learn`` on ``samples`` samples (0.4 px), tested on 100 held-out ones; ratio = mean test error of
  the learned model / floor, the floor being the mean |noisy - noise-free| pixel distance on the same test set
  (the generator is the truth). In-process learn seconds, and the fit verdict where ``LearnResult`` has one
  (``fit.explains``, ``fit.reason``; None for a result without one).
* inference: ``targets`` targets from the training distribution (joints known), ``infer_joints`` with no
  starting guess on the target view's noise-free pixels; score = mean pixel distance between the TRUE cell's
  noise-free pixels at the inferred joints and at the target's joints, over the target's observed features
  (this measures the learned model and the choice among solutions). The same targets with 0.4 px of detection
  noise are reported beside it (``errors_noisy_px``): there the noise fitted by the n joints sets a floor of
  about 0.4 * sqrt(2 n / observed coordinates) px per feature.
* branch targets: up to ``branch_targets`` of those targets moved on purpose to ``ZooCell.other_branch(q)`` (the
  same flange pose, so the same image, with joints > 1 rad away); the solver is started there (q0 = the other
  branch) and its answer is read for ``JointsResult.extrapolated``: a solution on a branch the training data
  never visited should be flagged.

Per family (``run_shuffled``): ``shuffled`` datasets (the joints permuted across samples), learned in process;
poor fit = ``fit.explains`` is False. The real ``dvs learn`` is run (``run_cli``) on ``cli_cells`` good cells
(wall time including start-up, exit status) and ``cli_cells`` shuffled ones (exit status 3 expected).

Rows run in parallel processes (``jobs``, spawn); progress lines on stderr; ``--out`` is written atomically.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context

import numpy as np

from durablevs.cli.main import main as dvs_main
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.choices import ZOO_FAMILIES
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.inference.joints import infer_joints
from durablevs.io.atomic import write_json_atomic
from durablevs.io.jsonable import from_jsonable_number as num
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.learn import learn
from durablevs.sim.zoo import make_zoo_cell, shuffled

log = logging.getLogger(__name__)

PASS_RATIO = 1.05
BAD_RATIO = 1.2
NOISE = 0.4
TEST_SAMPLES = 100


def fit_verdict(res) -> tuple[bool | None, str]:
    """(explains, reason) of a LearnResult's ``fit`` (an object or a dict), (None, '') when it has none."""
    fit = getattr(res, "fit", None)
    if fit is None:
        return None, ""
    get = fit.get if isinstance(fit, dict) else lambda k, d=None: getattr(fit, k, d)
    ex = get("explains", None)
    return (None if ex is None else bool(ex)), str(get("reason", "") or "")


def _learn(ds, seed: int):
    """(LearnResult or None, seconds, error text)."""
    t = time.perf_counter()
    try:
        res = learn(ds, seed=seed)
        return res, time.perf_counter() - t, ""
    except Exception as ex:  # a failing cell is a result of the table, not a crash of it
        return None, time.perf_counter() - t, f"{type(ex).__name__}: {ex}"


def _pixel_error(a, b, obs) -> float:
    """Mean pixel distance (T, c, m, 2) over ``obs`` (T, c, m); inf where a is missing."""
    e = np.linalg.norm(a - b, axis=-1)[obs]
    if e.size == 0:
        return float("nan")
    return float(np.where(np.isfinite(e), e, np.inf).mean())


def _inference(cell, model, seed: int, targets: int, branch_targets: int) -> dict:
    out: dict = {"targets": 0, "errors_px": [], "branch_tried": 0, "branch_flagged": None, "branch_errors": []}
    if targets < 1:
        return out
    tg = cell.dataset(targets, 3000 + seed, NOISE)
    true_px = tg.extra["true_pixels"]
    clean = np.where(tg.observed[..., None], true_px, np.nan)  # the target view, noise-free
    try:
        res = infer_joints(model, clean)
        res_noisy = infer_joints(model, tg.pixels)
    except Exception as ex:
        out["error"] = f"{type(ex).__name__}: {ex}"
        return out
    out["targets"] = targets
    for key, r in (("errors_px", res), ("errors_noisy_px", res_noisy)):
        at = cell.project(r.q)
        out[key] = [_pixel_error(at[t : t + 1], true_px[t : t + 1], tg.observed[t : t + 1]) for t in range(targets)]
    out["joint_change_max"] = [float(np.abs(res.q[t] - tg.joints[t]).max()) for t in range(targets)]
    out["in_support_flagged"] = int(np.asarray(res.extrapolated).sum())
    flags: list = []
    rng = np.random.default_rng(4000 + seed)
    for t in range(min(branch_targets, targets)):
        q2 = cell.other_branch(tg.joints[t], seed=seed + t)
        if q2 is None:
            continue
        px2 = cell.render(q2[None], NOISE, rng)
        if (np.isfinite(px2[..., 0]).sum(-1) >= 4).sum() < 1:
            continue
        try:
            r2 = infer_joints(model, px2, q0=q2[None])
        except Exception:
            continue
        out["branch_tried"] += 1
        flags.append(bool(np.asarray(r2.extrapolated).reshape(-1)[0]))
        true2 = cell.project(q2[None])
        out["branch_errors"].append(_pixel_error(cell.project(r2.q), true2, np.isfinite(px2[..., 0])))
    if flags:
        out["branch_flagged"] = int(sum(flags))
    return out


def zoo_cell(family: str, cameras: int, seed: int, mount: dict | None = None):
    """The zoo cell of one row. ``mount``: {"markers": 1-6, "layout": "fanned" | "cube" | "mixed"} (default 3
    fanned markers; mixed: cube on odd seeds)."""
    mount = mount or {}
    layout = mount.get("layout", "fanned")
    if layout == "mixed":
        layout = "cube" if seed % 2 else "fanned"
    return make_zoo_cell(family, cameras, seed, markers=int(mount.get("markers", 3)), layout=layout)


def run_cell(family: str, cameras: int, seed: int, samples: int = 50, targets: int = 20,
             branch_targets: int = 10, mount: dict | None = None) -> dict:
    """One learning cell (see the module docstring): a JSON-ready row."""
    cell = zoo_cell(family, cameras, seed, mount)
    tr = cell.dataset(samples, 1000 + seed, NOISE)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    res, secs, err = _learn(tr, seed)
    row = {"family": family, "cameras": cameras, "seed": seed, "n": cell.n, "joint_types": cell.joint_types,
           "m": cell.m, "samples": samples, "floor": floor, "learn_s": secs, "error": err}
    if res is None:
        row.update(test_error=float("inf"), ratio=float("inf"), explains=None, fit_reason="")
        row["inference"] = {"targets": 0, "errors_px": [], "branch_tried": 0, "branch_flagged": None,
                            "branch_errors": [], "error": "learning failed"}
        return row
    try:
        e = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
    except Exception as ex:
        e, row["error"] = float("inf"), f"{type(ex).__name__}: {ex}"
    e = e if np.isfinite(e) else float("inf")
    explains, reason = fit_verdict(res)
    row.update(test_error=e, ratio=e / floor, explains=explains, fit_reason=reason)
    row["inference"] = _inference(cell, res.model, seed, targets, branch_targets)
    return row


def run_shuffled(family: str, cameras: int, seed: int, samples: int = 50, mount: dict | None = None) -> dict:
    """One shuffled-joints dataset of a zoo cell, learned in process: did learning say it explains nothing?"""
    cell = zoo_cell(family, cameras, seed, mount)
    ds = shuffled(cell.dataset(samples, 1000 + seed, NOISE), seed)
    res, secs, err = _learn(ds, seed)
    explains, reason = fit_verdict(res) if res is not None else (None, "")
    return {"family": family, "cameras": cameras, "seed": seed, "learn_s": secs, "error": err,
            "explains": explains, "fit_reason": reason, "poor_fit": explains is False}


def run_cli(family: str, cameras: int, seed: int, samples: int = 50, shuffle: bool = False,
            mount: dict | None = None) -> dict:
    """``dvs learn`` in a subprocess on one zoo dataset: wall seconds (start-up included) and exit status."""
    cell = zoo_cell(family, cameras, seed, mount)
    ds = cell.dataset(samples, 1000 + seed, NOISE)
    if shuffle:
        ds = shuffled(ds, seed)
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "train.npz")
        ds.save(path)
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "durablevs.cli", "learn", path, "--out", os.path.join(d, "m.json"),
                            "--json"], capture_output=True, text=True)
        wall = time.perf_counter() - t
    last = (r.stderr.strip().splitlines() or [""])[-1]
    return {"family": family, "cameras": cameras, "seed": seed, "shuffled": shuffle, "wall_s": wall,
            "exit_status": r.returncode, "message": last if r.returncode else ""}


WARM: list[bool] = []


def _task(kind: str, args: tuple) -> tuple[str, dict]:
    """One task in a worker: one torch thread; a first, untimed learning run per process (lazy imports and
    first-call set-up would otherwise be timed in whichever cell comes first)."""
    import torch

    torch.set_num_threads(1)
    if not WARM:
        _learn(make_zoo_cell("ur5", 2, 0).dataset(20, 0, NOISE), 0)
        WARM.append(True)
    return kind, (run_cell(*args) if kind == "cell" else run_shuffled(*args))


# ---------------------------------------------------------------------------------------------------
# summaries


def summarize_learning(rows: list[dict]) -> dict:
    """One row per family x cameras: pass count (ratio <= 1.05), median / max ratio, silent bad cells (ratio >
    1.2 without a poor-fit verdict; must be 0), good cells with a poor-fit verdict (must be 0), median learn s."""
    rat = np.array([r["ratio"] for r in rows], float)
    ex = [r["explains"] for r in rows]
    return {
        "family": rows[0]["family"], "cameras": rows[0]["cameras"], "cells": len(rows),
        "passed": int((rat <= PASS_RATIO).sum()), "ratio_median": float(np.median(rat)),
        "ratio_max": float(rat.max()),
        "silent_bad": int(sum(1 for r, e in zip(rat, ex) if r > BAD_RATIO and e is not False)),
        "good_flagged_poor": int(sum(1 for r, e in zip(rat, ex) if r <= PASS_RATIO and e is False)),
        "verdicts": int(sum(e is not None for e in ex)),
        "failed": int(sum(bool(r["error"]) for r in rows)),
        "learn_s_median": float(np.median([r["learn_s"] for r in rows])),
    }


def summarize_shuffled(rows: list[dict], cli: list[dict]) -> dict:
    c = [r for r in cli if r["shuffled"]]
    return {
        "family": rows[0]["family"], "datasets": len(rows), "poor_fit": int(sum(r["poor_fit"] for r in rows)),
        "verdicts": int(sum(r["explains"] is not None for r in rows)),
        "cli_runs": len(c), "cli_status3": int(sum(r["exit_status"] == 3 for r in c)),
    }


def summarize_inference(rows: list[dict]) -> dict:
    errs = np.array([e for r in rows for e in r["inference"]["errors_px"]], float)
    noisy = np.array([e for r in rows for e in r["inference"].get("errors_noisy_px", [])], float)
    inside = [r["inference"].get("in_support_flagged") for r in rows if r["inference"]["targets"]]
    tried = sum(r["inference"]["branch_tried"] for r in rows)
    flagged = [r["inference"]["branch_flagged"] for r in rows if r["inference"]["branch_tried"]]
    have = bool(flagged) and all(f is not None for f in flagged)
    return {
        "family": rows[0]["family"], "targets": int(errs.size),
        "error_median_px": float(np.median(errs)) if errs.size else float("nan"),
        "error_max_px": float(errs.max()) if errs.size else float("nan"),
        "above_1px": int((errs > 1.0).sum()),
        "noisy_error_median_px": float(np.median(noisy)) if noisy.size else float("nan"),
        "noisy_error_max_px": float(noisy.max()) if noisy.size else float("nan"),
        "in_distribution_flagged": int(sum(inside)) if inside and None not in inside else None,
        "branch_targets": int(tried),
        "branch_flagged": int(sum(flagged)) if have else None,
        "branch_share": (sum(flagged) / tried) if have and tried else None,
    }


def zoo_eval(families=ZOO_FAMILIES, cameras=(2, 3), cells: int = 20, samples: int = 50, jobs: int = 2,
             shuffled_sets: int = 20, targets: int = 20, branch_targets: int = 10, cli_cells: int = 2,
             mount: dict | None = None) -> dict:
    """The whole evaluation (see the module docstring) as one JSON-ready dict."""
    t0 = time.perf_counter()
    for f in families:  # bad names fail here, once, with the generator's one-line message
        zoo_cell(f, min(cameras), 0, mount)
    tasks: list[tuple[str, tuple]] = [
        ("cell", (f, c, s, samples, targets, branch_targets, mount)) for f in families for c in cameras
        for s in range(cells)]
    tasks += [("shuffled", (f, cameras[0], s, samples, mount)) for f in families for s in range(shuffled_sets)]
    cell_rows: list[dict] = []
    sh_rows: list[dict] = []
    done = 0

    def take(kind, row):
        nonlocal done
        done += 1
        if kind == "cell":
            cell_rows.append(row)
            inf = row["inference"]["errors_px"]
            log.info(f"[{done}/{len(tasks)}] {row['family']} c={row['cameras']} cell {row['seed']}: ratio "
                     f"{row['ratio']:.3f}, learn {row['learn_s']:.2f} s, explains {row['explains']}, inference "
                     f"median {np.median(inf) if inf else float('nan'):.3f} px {row['error'][:80]}")
        else:
            sh_rows.append(row)
            log.info(f"[{done}/{len(tasks)}] {row['family']} shuffled {row['seed']}: explains {row['explains']} "
                     f"{row['error'][:80]}")

    if jobs <= 1:
        for kind, args in tasks:
            take(*_task(kind, args))
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as ex:
            futs = [ex.submit(_task, kind, args) for kind, args in tasks]
            for fu in as_completed(futs):
                take(*fu.result())
    cli_rows = []
    for f in families:  # one at a time, after the pool: wall times without the workers' load
        for s in range(cli_cells):
            for shuffle in (False, True):
                r = run_cli(f, cameras[0], s, samples, shuffle, mount)
                cli_rows.append(r)
                log.info(f"dvs learn {f} c={cameras[0]} cell {s}{' shuffled' if shuffle else ''}: exit "
                         f"{r['exit_status']}, {r['wall_s']:.2f} s")
    key = lambda r: (r["family"], r["cameras"], r["seed"])  # noqa: E731
    cell_rows.sort(key=key)
    sh_rows.sort(key=key)
    summary = [summarize_learning([r for r in cell_rows if r["family"] == f and r["cameras"] == c])
               for f in families for c in cameras if cells]
    sh_summary = [summarize_shuffled([r for r in sh_rows if r["family"] == f],
                                     [r for r in cli_rows if r["family"] == f]) for f in families if shuffled_sets]
    inf_summary = [summarize_inference([r for r in cell_rows if r["family"] == f]) for f in families if cells]
    good_cli = [r for r in cli_rows if not r["shuffled"]]
    return {
        "summary": summary,
        "shuffled": sh_summary,
        "inference": inf_summary,
        "cli": {"runs": cli_rows,
                "wall_s_median": float(np.median([r["wall_s"] for r in good_cli])) if good_cli else None,
                "good_status3": int(sum(r["exit_status"] == 3 for r in good_cli))},
        "learn_s_median": float(np.median([r["learn_s"] for r in cell_rows])) if cell_rows else None,
        "rows": cell_rows,
        "shuffled_rows": sh_rows,
        "config": {"families": list(families), "cameras": list(cameras), "cells": cells, "samples": samples,
                   "noise": NOISE, "test_samples": TEST_SAMPLES, "shuffled_sets": shuffled_sets, "targets": targets,
                   "branch_targets": branch_targets, "cli_cells": cli_cells, "jobs": jobs, "mount": mount or {},
                   "pass_ratio": PASS_RATIO, "bad_ratio": BAD_RATIO},
        "machine": machine_info(),
        "seconds": time.perf_counter() - t0,
    }


def _f(x, fmt=".3f") -> str:
    if x is None:
        return "n/a"
    return format(num(x), fmt)


def zoo_command(cfg: dict) -> str:
    """The ``dvs zoo-eval`` command line that reproduces a run with config ``cfg`` (the JSON's "config")."""
    mount = cfg.get("mount") or {}
    parts = ["dvs zoo-eval", "--families", *cfg["families"], "--cameras", *map(str, cfg["cameras"]),
             "--cells", str(cfg["cells"]), "--samples", str(cfg["samples"]), "--shuffled", str(cfg["shuffled_sets"]),
             "--targets", str(cfg["targets"]), "--branch-targets", str(cfg["branch_targets"]),
             "--cli-cells", str(cfg["cli_cells"]), "--jobs", str(cfg["jobs"])]
    if mount.get("markers") is not None:
        parts += ["--markers", str(mount["markers"])]
    if mount.get("layout"):
        parts += ["--layout", mount["layout"]]
    return " ".join(parts)


LEARN_S_TARGET = 1.0  # median in-process learning time over the zoo, seconds (issue 15)
CLI_WALL_TARGET = 2.5  # ``dvs learn`` wall time including start-up, seconds (issue 15)
INFER_MEDIAN_TARGET, INFER_MAX_TARGET, BRANCH_SHARE_TARGET = 0.2, 1.0, 0.95


def zoo_checks(r: dict) -> list[dict]:
    """The issue's must-show claims over a zoo run ``r``: [{"claim", "measured", "holds"}]."""
    out = []
    for s in r["summary"]:
        need = int(np.ceil(0.95 * s["cells"]))
        out.append({"claim": f"{s['family']}, {s['cameras']} cameras: <= {PASS_RATIO}x the floor on >= {need}/"
                             f"{s['cells']} cells, none above {BAD_RATIO}x without status 3",
                    "measured": f"{s['passed']}/{s['cells']} (max {_f(s['ratio_max'])}x), {s['silent_bad']} silent",
                    "holds": s["passed"] >= need and s["silent_bad"] == 0})
    sh = r["shuffled"]
    if sh:
        n, poor = sum(s["datasets"] for s in sh), sum(s["poor_fit"] for s in sh)
        runs, st3 = sum(s["cli_runs"] for s in sh), sum(s["cli_status3"] for s in sh)
        out.append({"claim": "shuffled-joint datasets end with a poor-fit verdict / `dvs learn` status 3 on all",
                    "measured": f"{poor}/{n} in process, {st3}/{runs} `dvs learn` exit 3",
                    "holds": poor == n and st3 == runs})
    good = [s for s in r["summary"]]
    flagged = sum(s["good_flagged_poor"] for s in good)
    out.append({"claim": "no good cell judged a poor fit (in process and `dvs learn`)",
                "measured": f"{flagged} in process, {r['cli']['good_status3']} `dvs learn` exit 3",
                "holds": flagged == 0 and r["cli"]["good_status3"] == 0})
    for s in r["inference"]:
        if not s["targets"]:
            continue
        out.append({"claim": f"{s['family']}: inference with no guess, true-model error median <= "
                             f"{INFER_MEDIAN_TARGET} px and none > {INFER_MAX_TARGET} px",
                    "measured": f"median {_f(s['error_median_px'])} px, max {_f(s['error_max_px'])} px "
                                f"({s['targets']} targets)",
                    "holds": s["error_median_px"] <= INFER_MEDIAN_TARGET and s["error_max_px"] <= INFER_MAX_TARGET})
    tried = sum(s["branch_targets"] for s in r["inference"])
    fl = [s["branch_flagged"] for s in r["inference"] if s["branch_targets"]]
    if tried and None not in fl:
        out.append({"claim": f"targets on another IK branch flagged extrapolated on >= {BRANCH_SHARE_TARGET:.0%}",
                    "measured": f"{sum(fl)}/{tried}", "holds": sum(fl) >= BRANCH_SHARE_TARGET * tried})
    if r.get("learn_s_median") is not None:
        out.append({"claim": f"learning time median <= {LEARN_S_TARGET} s in process over the zoo",
                    "measured": f"{r['learn_s_median']:.2f} s", "holds": r["learn_s_median"] <= LEARN_S_TARGET})
    w = r["cli"].get("wall_s_median")
    if w is not None:
        out.append({"claim": f"`dvs learn` <= {CLI_WALL_TARGET} s wall including start-up",
                    "measured": f"{w:.2f} s (median)", "holds": w <= CLI_WALL_TARGET})
    return out


def zoo_markdown(r: dict) -> str:
    L = ["| family | cameras | cells within 1.05x | ratio median | ratio max | > 1.2x without a poor-fit verdict | "
         "good cells flagged poor | failed | learn s median |", "|---|---|---|---|---|---|---|---|---|"]
    for s in r["summary"]:
        L.append(f"| {s['family']} | {s['cameras']} | {s['passed']}/{s['cells']} | {_f(s['ratio_median'])} | "
                 f"{_f(s['ratio_max'])} | {s['silent_bad']} | {s['good_flagged_poor']} | {s['failed']} | "
                 f"{_f(s['learn_s_median'], '.2f')} |")
    if r["shuffled"]:
        L += ["", "| family | shuffled datasets | poor fit (in process) | verdicts given | dvs learn exit 3 |",
              "|---|---|---|---|---|"]
        for s in r["shuffled"]:
            L.append(f"| {s['family']} | {s['datasets']} | {s['poor_fit']} | {s['verdicts']} | "
                     f"{s['cli_status3']}/{s['cli_runs']} |")
    if r["inference"]:
        L += ["", "| family | targets | true-model error median (px) | max (px) | > 1 px | with 0.4 px noise: "
              "median / max (px) | in-distribution flagged extrapolated | other-branch targets flagged |",
              "|---|---|---|---|---|---|---|---|"]
        for s in r["inference"]:
            share = "n/a" if s["branch_flagged"] is None else f"{s['branch_flagged']}/{s['branch_targets']}"
            inside = s.get("in_distribution_flagged")
            L.append(f"| {s['family']} | {s['targets']} | {_f(s['error_median_px'])} | {_f(s['error_max_px'])} | "
                     f"{s['above_1px']} | {_f(s.get('noisy_error_median_px'))} / {_f(s.get('noisy_error_max_px'))} | "
                     f"{'n/a' if inside is None else inside} | {share} |")
    L += ["", "| claim | measured | holds |", "|---|---|---|"]
    L += [f"| {c['claim']} | {c['measured']} | {'yes' if c['holds'] else '**no**'} |" for c in zoo_checks(r)]
    c = r["cli"]
    L += ["", f"In-process learning time, median over the cells: {_f(r['learn_s_median'], '.2f')} s; `dvs learn` wall "
          f"time including start-up, median: {_f(c['wall_s_median'], '.2f')} s; good cells that `dvs learn` "
          f"exited 3 on: {c['good_status3']}."]
    return "\n".join(L)


def _walls(r: dict, family: str, shuffled: bool) -> str:
    """The `dvs learn` wall seconds of ``family``'s CLI runs in ``r`` (good or shuffled ones), e.g. "1.61, 1.64"."""
    w = [f"{x['wall_s']:.2f}" + ("" if x["exit_status"] == (3 if shuffled else 0) else f" (exit {x['exit_status']})")
         for x in r["cli"]["runs"] if x["family"] == family and x["shuffled"] == shuffled]
    return ", ".join(w) or "-"


def _machine_line(m: dict) -> str:
    return (f"{m.get('cpu', '?')}, {m.get('cpus', '?')} logical CPUs, {m.get('platform', '?')}, torch "
            f"{m.get('torch', '?')}, load average {m.get('load_average', '?')} at the start")


def zoo_section(zoo: dict | None, zoo_timing: dict | None = None) -> list[str]:
    """The results page's section (markdown lines) for a full zoo run and a quiet timing run (either may be None)."""
    L: list[str] = []
    if zoo is not None:
        m = zoo.get("machine", {})
        L += [
            "## Any arm: the zoo of the independent generator (issue 15)",
            "",
            f"Command: `{zoo_command(zoo['config'])} --out docs/zoo.json` - took **{zoo['seconds']:.0f} s** wall "
            f"({zoo['config']['jobs']} worker processes), stored in [zoo.json](zoo.json) with every cell's row.  ",
            f"Machine: {m.get('cpu', '?')}, {m.get('cpus', '?')} logical CPUs, torch {m.get('torch', '?')}, "
            f"numpy {m.get('numpy', '?')}, Python {m.get('python', '?')}.",
            "",
            "Cells come from `durablevs.sim.zoo`, which shares no code with the model (plain numpy DH chain with "
            "prismatic rows, `cv2.projectPoints`); the ratio is the held-out error of the learned model over the "
            "generator's own noise floor on 100 held-out samples (0.4 px). Families: the three datasheet arms, "
            "random 6- and 7-DoF arms, an arm whose axes are all parallel, a SCARA (RRPR) and a gantry (PPP + 1-3 "
            "revolute); cameras 0.6-3 m away; 3 markers, fanned on even seeds and on a cube on odd ones. "
            "Inference: targets from the training distribution, no starting guess, scored by the TRUE cell at the "
            "inferred joints; other-branch targets are the same flange pose on another IK branch, solved from "
            "there and read for `extrapolated`. What the page's claims mean and how they are measured: "
            "`durablevs.experiments.zoo_eval`.",
            "",
            zoo_markdown(zoo),
            "",
        ]
    if zoo_timing is not None:
        L += [
            "### Learning time on a quiet machine",
            "",
            f"Command: `{zoo_command(zoo_timing['config'])} --out docs/zoo_timing.json` (one process, nothing else "
            f"running; stored in [zoo_timing.json](zoo_timing.json)): the run above shares 2 cores between 2 "
            "workers, so its times are not the ones to quote.",
            "",
            "| claim | measured | holds |",
            "|---|---|---|",
            *[f"| {c['claim']} | {c['measured']} | {'yes' if c['holds'] else '**no**'} |"
              for c in zoo_checks(zoo_timing) if "time" in c["claim"] or "wall" in c["claim"]],
            "",
            "| family | cells | learn s median (in process) | max | `dvs learn` wall s (good cells) | "
            "`dvs learn` wall s to exit 3 (shuffled) |",
            "|---|---|---|---|---|---|",
            *[f"| {f} | {len(ts)} | {statistics.median(ts):.2f} | {max(ts):.2f} | {_walls(zoo_timing, f, False)} | "
              f"{_walls(zoo_timing, f, True)} |"
              for f in zoo_timing["config"]["families"]
              for ts in [[r["learn_s"] for r in zoo_timing["rows"] if r["family"] == f]] if ts],
            "",
            f"Machine: {_machine_line(zoo_timing.get('machine', {}))}. Wall times depend on the machine: the "
            "same command on the slower VM of the earlier sessions gave a 1.11 s median in process (the version of "
            "this file in git history before 2026-12-24).",
            "",
        ]
    return L


def main(argv=None) -> int:
    """``python -m durablevs.experiments.zoo_eval ARGS`` is ``dvs zoo-eval ARGS`` (the options live in the CLI)."""
    return dvs_main(["zoo-eval", *(sys.argv[1:] if argv is None else argv)])


def run_from_args(a) -> int:
    """``dvs zoo-eval``: the parsed options ``a`` (see ``durablevs.cli.experiments``) -> exit status."""
    progress_to_stderr(log)
    for flag, v in (("--samples", a.samples), ("--jobs", a.jobs)):
        if v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    for flag, v in (("--cells", a.cells), ("--shuffled", a.shuffled), ("--targets", a.targets),
                    ("--branch-targets", a.branch_targets), ("--cli-cells", a.cli_cells)):
        if v < 0:
            raise DVSError(f"{flag} must be >= 0, found {v}")
    if any(not 1 <= c <= 4 for c in a.cameras):
        raise DVSError(f"--cameras must be in 1..4, found {a.cameras}")
    if not 1 <= a.markers <= 6:
        raise DVSError(f"--markers must be in 1..6, found {a.markers}")
    r = zoo_eval(a.families, tuple(a.cameras), a.cells, a.samples, a.jobs, a.shuffled, a.targets,
                 a.branch_targets, a.cli_cells, {"markers": a.markers, "layout": a.layout})
    if a.out:
        write_json_atomic(a.out, to_jsonable(r))
    if a.json:
        out = {k: v for k, v in r.items() if k not in ("rows", "shuffled_rows")}
        print(json.dumps(to_jsonable(out)))
    else:
        print(zoo_markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
