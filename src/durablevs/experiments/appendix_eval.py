"""The paper's appendix settings on synthetic cells: one camera, joints from actions, kinematic redundancy.

``python -m durablevs.experiments.appendix_eval [--quick] [--cells 20] [--only sfm deltas redundancy] [--noise PX]
[--json] [--out FILE] [--plot PNG]``; ``--replot FILE... --plot PNG`` redraws the figure from earlier ``--out`` files.

Three experiments (pixel noise 0.4 px everywhere unless ``--noise``; test error = mean pixel error on 100 held-out
random samples of the same cell; floor = the true model's error on them):

* ``sfm``: one camera, 50 training samples (``cell.dataset``), learning started by single-camera structure
  from motion (``durablevs.learning.sfm``). Target: test error <= 1.1 x floor.
* ``deltas``: two cameras, a 100-sample random walk (``durablevs.sim.walk``) with action noise 0.002 rad,
  learned from the actions alone (``durablevs.learning.deltas``). The inferred joints follow the j(0) = 0
  convention; they are compared to the truth up to a constant offset per joint. The target, "inferred
  joints match the truth up to the constant offset within 0.01 rad", is tested literally: the smallest
  worst-case error over all offsets, ``min_c max_t |q_hat(t) - q(t) - c|`` (c = the midrange of the error,
  per joint; ``joint_err_minimax``). Also reported: max and RMS error after removing the mean difference
  ``c_mean`` (``joint_err_max``, ``joint_err_rms``). The test joints are expressed in the learner's
  convention with ``c_mean`` (``q_test + c_mean``); the strict ``q_test - q(0)`` is reported too. Target:
  test error <= 1.2 x floor. "oracle" is the joint error of the same estimator with the *true* model held
  fixed (joints only): the information limit of the data.
* ``redundancy``: a UR5 cell (8 inverse-kinematics branches per image), true model, a random walk of
  ``--track-samples`` samples with unknown start: ``redundancy.track_joints`` with all branches of the first
  image as hypotheses, and with only two (the true one and the nearest other: the two-branch case). A
  sample is tracked correctly when the tracked joints are within 0.05 rad (max over joints) of the truth.
  Baseline: per-image inference (best of 32 random starts), correct when it lands on the true branch.
  ``--track-learned`` adds the deployment case: the model learned from actions (the ``deltas`` setting)
  tracks a new walk, compared with the truth in the learner's convention.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.experiments.common import progress_to_stderr, pyplot
from durablevs.inference.tracking import image_branches, track_joints
from durablevs.io.atomic import atomic_write
from durablevs.io.dataset import Dataset
from durablevs.learning.deltas import action_weight, integrate_actions, stage_d
from durablevs.learning.learn import learn
from durablevs.sim.synthetic import make_synthetic_cell
from durablevs.sim.walk import walk_dataset
from durablevs.solvers import RobustKernel

log = logging.getLogger(__name__)

NOISE = 0.4
TARGETS = {"sfm": 1.1, "deltas": 1.2, "joint_rad": 0.01, "tracked": 0.99}


def _floor(cell, te):
    return error_stats(cell.true_model().predict_np(te.joints), te.pixels)["mean"]


def run_sfm_cell(robot: str, seed: int, samples: int = 50, noise: float = NOISE) -> dict:
    cell = make_synthetic_cell(robot, 1, seed)
    tr = cell.dataset(samples, 1000 + seed, noise)
    te = cell.dataset(100, 2000 + seed, noise)
    t = time.perf_counter()
    try:
        res = learn(tr, seed=seed)
        e = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
    except Exception as ex:  # a failed cell counts as a failure, not a crash of the table
        e = float("inf")
        log.warning(f"  sfm {robot}/{seed}: {ex}")
    secs = time.perf_counter() - t
    fl = _floor(cell, te)
    return {"robot": robot, "seed": seed, "test_error": e, "floor": fl, "ratio": e / fl, "seconds": secs}


def joint_errors(q_hat: np.ndarray, q_true: np.ndarray) -> dict:
    """Joint error up to a constant offset: q_hat, q_true (T, n) -> {"joint_err_minimax": min over constant
    offsets c (n,) of max_t,i |q_hat - q_true - c| (c = per-joint midrange), "joint_err_max" / "joint_err_rms":
    max / RMS after removing the mean difference}."""
    err = q_hat - q_true
    e = err - err.mean(0)
    return {
        "joint_err_minimax": float(((err.max(0) - err.min(0)) / 2).max()),
        "joint_err_max": float(np.abs(e).max()),
        "joint_err_rms": float(np.sqrt((e**2).mean())),
    }


def oracle_joint_error(cell, tr, noise: float = NOISE, action_noise: float = 0.002) -> dict:
    """``joint_errors`` of stage d with the *true* model held fixed: joints only, j(0) started at the truth.
    What the data can tell about the joints."""
    qt = tr.extra["true_joints"]
    ds = Dataset(qt, tr.pixels, tr.image_size, tr.intrinsics)
    q0 = integrate_actions(tr.actions, qt[0])
    _, _, q = stage_d(
        q0,
        tr.actions,
        ds,
        cell.true_model().params(),
        action_weight(noise, action_noise),
        RobustKernel("huber", 3.0),
        50,
        None,
        free_model=False,
    )
    return joint_errors(q, qt)


def run_deltas_cell(
    robot: str,
    seed: int,
    samples: int = 100,
    cameras: int = 2,
    action_noise: float = 0.002,
    oracle: bool = True,
    noise: float = NOISE,
) -> dict:
    cell = make_synthetic_cell(robot, cameras, seed)
    tr = walk_dataset(cell, samples, 3000 + seed, noise, action_noise)
    te = cell.dataset(100, 2000 + seed, noise)
    qt = tr.extra["true_joints"]
    fl = _floor(cell, te)
    t = time.perf_counter()
    row = {"robot": robot, "seed": seed, "cameras": cameras, "samples": samples, "floor": fl}
    try:
        res = learn(tr, seed=seed)
        secs = time.perf_counter() - t
        c = (res.joints - qt).mean(0)
        row.update(
            {
                **joint_errors(res.joints, qt),
                "ratio": error_stats(res.model.predict_np(te.joints + c), te.pixels)["mean"] / fl,
                "ratio_j0": error_stats(res.model.predict_np(te.joints - qt[0]), te.pixels)["mean"] / fl,
                "seconds": secs,
                "structure_held": int(res.model.meta.get("kinematic_structure", {}).get("held", 0)),
            }
        )
    except Exception as ex:
        log.warning(f"  deltas {robot}/{seed}: {ex}")
        row.update(
            {
                "joint_err_max": float("inf"),
                "joint_err_rms": float("inf"),
                "joint_err_minimax": float("inf"),
                "ratio": float("inf"),
                "ratio_j0": float("inf"),
                "seconds": time.perf_counter() - t,
            }
        )
    if oracle:
        row.update({f"oracle_{k}": v for k, v in oracle_joint_error(cell, tr, noise, action_noise).items()})
    return row


def _wrap(q):
    return (q + np.pi) % (2 * np.pi) - np.pi


def run_redundancy_cell(robot: str, seed: int, samples: int = 200, step: float = 0.7, baseline_every: int = 10) -> dict:
    cell = make_synthetic_cell(robot, 2, seed)
    tr = walk_dataset(cell, samples, 5000 + seed, NOISE, 0.002, step=step)
    qt = tr.extra["true_joints"]
    model = cell.true_model()
    t = time.perf_counter()
    B, _ = image_branches(model, tr.pixels[0], 32, seed, pixel_noise=NOISE)
    d = np.abs(_wrap(B - qt[0])).max(1)
    i_true = int(np.argmin(d))
    row = {
        "robot": robot,
        "seed": seed,
        "samples": samples,
        "step": step,
        "branches_first_image": int(len(B)),
        "true_branch_found": bool(d[i_true] < 0.05),
    }
    res = track_joints(model, tr.pixels, tr.actions, None, pixel_noise=NOISE, seed=seed)
    row["tracked_correct"] = float((np.abs(res.joints - qt).max(1) < 0.05).mean())
    row["track_seconds"] = time.perf_counter() - t
    # the two-branch case: the true branch of the first image and the nearest other one
    if len(B) >= 2:
        others = [k for k in np.argsort(d) if k != i_true]
        two = B[[i_true, others[0]]][::-1].copy()  # the wrong one first: order must not matter
        two[1] = qt[0] + _wrap(two[1] - qt[0])  # the true branch, as the unwrapped true value
        res2 = track_joints(model, tr.pixels, tr.actions, two, pixel_noise=NOISE, seed=seed)
        row["tracked_correct_two_branches"] = float((np.abs(res2.joints - qt).max(1) < 0.05).mean())
    # baseline: per-image inference, best of 32 random starts
    idx = np.arange(0, samples, baseline_every)
    ok = []
    for k in idx:
        Bk, _ = image_branches(model, tr.pixels[k], 32, seed + int(k), pixel_noise=NOISE)
        ok.append(np.abs(_wrap(Bk[0] - qt[k])).max() < 0.05)
    row["per_image_correct"] = float(np.mean(ok))
    return row


def run_redundancy_learned(robot: str, seed: int, samples: int = 200, step: float = 0.7, train: int = 100) -> dict:
    """The deployment case: a model learned from actions alone, then tracking a new walk with no encoders.
    Correct = within 0.05 rad of the true joints in the learner's convention (q + c, c from training)."""
    cell = make_synthetic_cell(robot, 2, seed)
    tr = walk_dataset(cell, train, 3000 + seed, NOISE, 0.002)
    res = learn(tr, seed=seed)
    c = (res.joints - tr.extra["true_joints"]).mean(0)
    te = walk_dataset(cell, samples, 5000 + seed, NOISE, 0.002, step=step)
    q = te.extra["true_joints"] + c
    t = time.perf_counter()
    tr_ = track_joints(res.model, te.pixels, te.actions, None, seed=seed)
    return {
        "robot": robot,
        "seed": seed,
        "samples": samples,
        "model": "learned from actions",
        "branches_first_image": int(tr_.branches_at_start),
        "tracked_correct": float((np.abs(tr_.joints - q).max(1) < 0.05).mean()),
        "track_seconds": time.perf_counter() - t,
    }


ROBOT_STYLE = {"ur5": ("#3182bd", "o"), "xarm6": ("#31a354", "s"), "iiwa7": ("#e6550d", "^")}


def _run_label(config: dict, fallback: str) -> str:
    if not config:
        return fallback
    return f"{config['delta_cameras']} camera(s), {config['delta_samples']} samples, {config['noise']} px"


def plot_deltas(runs: list, path: str) -> None:
    """Per cell, the worst joint error up to a constant offset (the 0.01 rad criterion): learned model against
    the oracle (true model, same estimator). ``runs``: [(panel title, rows of run_deltas_cell)]."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(4.4 * len(runs), 4.2), squeeze=False)
    lim = (0.004, 0.013)
    for ax, (title, rows) in zip(axes[0], runs):
        for robot, (colour, marker) in ROBOT_STYLE.items():
            rs = [r for r in rows if r["robot"] == robot and np.isfinite(r["joint_err_minimax"])]
            if not rs:
                continue
            x = [r["oracle_joint_err_minimax"] for r in rs]
            y = [r["joint_err_minimax"] for r in rs]
            ok = sum(v <= TARGETS["joint_rad"] for v in y)
            ax.scatter(x, y, s=22, c=colour, marker=marker, alpha=0.8, label=f"{robot}: {ok}/{len(rs)} within")
        ax.plot(lim, lim, ":", color="grey", lw=0.8, label="learned = oracle")
        ax.axhline(TARGETS["joint_rad"], color="#cb181d", lw=0.8)
        ax.axvline(TARGETS["joint_rad"], color="#cb181d", lw=0.8, ls="--")
        ax.set_xlim(*lim)
        ax.set_ylim(*lim)
        ax.set_xlabel("oracle (true model): worst joint error up to an offset (rad)", fontsize=8)
        ax.set_ylabel("learned from actions (rad)", fontsize=8)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=120), "wb", ".png")
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 cells per robot, a 100-sample track")
    ap.add_argument("--cells", type=int, default=None, help="cells per robot (default 20; --quick 3)")
    ap.add_argument("--robots", nargs="+", default=["ur5", "xarm6", "iiwa7"])
    ap.add_argument(
        "--only", nargs="+", choices=["sfm", "deltas", "redundancy"], default=["sfm", "deltas", "redundancy"]
    )
    ap.add_argument("--delta-samples", type=int, default=100)
    ap.add_argument("--delta-cameras", type=int, default=2, help="1: one camera and no encoders together")
    ap.add_argument(
        "--noise", type=float, default=NOISE, help=f"pixel noise of the sfm and deltas data (default {NOISE} px)"
    )
    ap.add_argument("--track-samples", type=int, default=None, help="default 200 (--quick 100)")
    ap.add_argument("--track-cells", type=int, default=None, help="default 3 (--quick 1)")
    ap.add_argument(
        "--track-learned",
        action="store_true",
        help="also track with a model learned from actions (the no-encoder deployment case)",
    )
    ap.add_argument("--track-step", type=float, default=0.7, help="walk step, x the joint spread (default 0.7)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", help="also write every row and the summary as JSON to this file")
    ap.add_argument("--plot", metavar="PNG", help="figure of the joints-from-actions cells (learner vs oracle)")
    ap.add_argument(
        "--replot",
        nargs="+",
        metavar="JSON",
        help="only draw --plot from earlier --out files, one panel each (no experiment is run)",
    )
    a = ap.parse_args(argv)
    if a.replot:
        if not a.plot:
            raise SystemExit("--replot needs --plot PNG")
        runs = []
        for f in a.replot:
            with open(f) as fh:
                d = json.load(fh)
            runs.append((_run_label(d.get("config", {}), f), d["rows"].get("deltas", [])))
        plot_deltas(runs, a.plot)
        print(f"wrote {a.plot}")
        return 0
    cells = a.cells if a.cells is not None else (3 if a.quick else 20)
    track_T = a.track_samples or (100 if a.quick else 200)
    track_cells = a.track_cells or (1 if a.quick else 3)
    rows = {"sfm": [], "deltas": [], "redundancy": []}
    summary = []
    lines = []

    progress_to_stderr(log)
    progress = log.info
    if "sfm" in a.only:
        lines += [
            f"### One camera, 50 samples, pixel noise {a.noise} px (target: test error <= 1.1 x floor)",
            "",
            "| robot | cells | floor (px) | learned (px) | ratio median | ratio max | cells within 1.1x | learn time "
            "median (s) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for robot in a.robots:
            rs = []
            for s in range(cells):
                r = run_sfm_cell(robot, s, noise=a.noise)
                rs.append(r)
                progress(f"  sfm {robot} cell {s}: ratio {r['ratio']:.3f} ({r['seconds']:.1f} s)")
            rows["sfm"] += rs
            rat = np.array([r["ratio"] for r in rs])
            sm = {
                "experiment": "sfm",
                "robot": robot,
                "cells": len(rs),
                "floor_px": float(np.mean([r["floor"] for r in rs])),
                "test_px": float(np.mean([r["test_error"] for r in rs])),
                "ratio_median": float(np.median(rat)),
                "ratio_max": float(rat.max()),
                "cells_within": int((rat <= TARGETS["sfm"]).sum()),
                "seconds_median": float(np.median([r["seconds"] for r in rs])),
            }
            summary.append(sm)
            lines.append(
                f"| {robot} | {sm['cells']} | {sm['floor_px']:.3f} | {sm['test_px']:.3f} | {sm['ratio_median']:.3f} | "
                f"{sm['ratio_max']:.3f} | {sm['cells_within']}/{sm['cells']} | {sm['seconds_median']:.1f} |"
            )
        lines.append("")
    if "deltas" in a.only:
        lines += [
            f"### Joints from actions ({a.delta_cameras} camera(s), {a.delta_samples}-sample walk, action noise "
            "0.002 rad, "
            f"pixel noise {a.noise} px)",
            "",
            "| robot | cells | joint err up to an offset (minimax): median / worst (rad) | oracle minimax median | "
            "cells joints within 0.01 rad | joint err max, mean offset: median / worst | cells max (mean offset) "
            "<= 0.01 | oracle max (mean offset) median | joint err RMS median (rad) | ratio median | ratio max | "
            "cells within 1.2x | ratio q-q(0) median | learn time median (s) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for robot in a.robots:
            rs = []
            for s in range(cells):
                r = run_deltas_cell(robot, s, a.delta_samples, a.delta_cameras, noise=a.noise)
                rs.append(r)
                progress(
                    f"  deltas {robot} cell {s}: ratio {r['ratio']:.3f} (q-q0 {r['ratio_j0']:.3f}), joints minimax "
                    f"{r['joint_err_minimax']:.4f} (oracle {r.get('oracle_joint_err_minimax', np.nan):.4f}), max "
                    f"{r['joint_err_max']:.4f} rms {r['joint_err_rms']:.4f}, oracle "
                    f"{r.get('oracle_joint_err_max', np.nan):.4f} "
                    f"({r['seconds']:.1f} s)"
                )
            rows["deltas"] += rs
            rat = np.array([r["ratio"] for r in rs])
            jm = np.array([r["joint_err_max"] for r in rs])
            jx = np.array([r["joint_err_minimax"] for r in rs])
            sm = {
                "experiment": "deltas",
                "robot": robot,
                "cells": len(rs),
                "joint_err_max_median": float(np.median(jm)),
                "joint_err_max_worst": float(jm.max()),
                "joint_err_minimax_median": float(np.median(jx)),
                "joint_err_minimax_worst": float(jx.max()),
                "oracle_minimax_median": float(np.median([r["oracle_joint_err_minimax"] for r in rs])),
                "cells_joints_within": int((jx <= TARGETS["joint_rad"]).sum()),
                "cells_joints_max_within": int((jm <= TARGETS["joint_rad"]).sum()),
                "joint_err_rms_median": float(np.median([r["joint_err_rms"] for r in rs])),
                "oracle_max_median": float(np.median([r["oracle_joint_err_max"] for r in rs])),
                "ratio_median": float(np.median(rat)),
                "ratio_max": float(rat.max()),
                "cells_within": int((rat <= TARGETS["deltas"]).sum()),
                "ratio_j0_median": float(np.median([r["ratio_j0"] for r in rs])),
                "seconds_median": float(np.median([r["seconds"] for r in rs])),
            }
            summary.append(sm)
            lines.append(
                f"| {robot} | {sm['cells']} | {sm['joint_err_minimax_median']:.4f} / "
                f"{sm['joint_err_minimax_worst']:.4f} | "
                f"{sm['oracle_minimax_median']:.4f} | **{sm['cells_joints_within']}/{sm['cells']}** | "
                f"{sm['joint_err_max_median']:.4f} / {sm['joint_err_max_worst']:.4f} | "
                f"{sm['cells_joints_max_within']}/{sm['cells']} | {sm['oracle_max_median']:.4f} | "
                f"{sm['joint_err_rms_median']:.4f} | {sm['ratio_median']:.3f} | {sm['ratio_max']:.3f} | "
                f"{sm['cells_within']}/{sm['cells']} | "
                f"{sm['ratio_j0_median']:.3f} | {sm['seconds_median']:.1f} |"
            )
        lines.append("")
    if "redundancy" in a.only:
        lines += [
            f"### Kinematic redundancy (UR5, true model, {track_T}-sample walk of step {a.track_step}, unknown start)",
            "",
            "| cell | branches in first image | tracked correct (all branches) | tracked correct (two branches) | "
            "per-image inference correct | track time (s) |",
            "|---|---|---|---|---|---|",
        ]
        for s in range(track_cells):
            r = run_redundancy_cell("ur5", s, track_T, a.track_step)
            rows["redundancy"].append(r)
            progress(f"  redundancy ur5 cell {s}: {r}")
            lines.append(
                f"| ur5/{s} | {r['branches_first_image']} | {100 * r['tracked_correct']:.1f} % | "
                f"{100 * r.get('tracked_correct_two_branches', float('nan')):.1f} % | "
                f"{100 * r['per_image_correct']:.0f} % | "
                f"{r['track_seconds']:.1f} |"
            )
        if a.track_learned:
            for s in range(track_cells):
                r = run_redundancy_learned("ur5", s, track_T, a.track_step)
                rows["redundancy_learned"] = rows.get("redundancy_learned", []) + [r]
                progress(f"  redundancy (learned model) ur5 cell {s}: {r}")
                lines.append(
                    f"| ur5/{s}, model learned from actions | {r['branches_first_image']} | "
                    f"{100 * r['tracked_correct']:.1f} % | | | {r['track_seconds']:.1f} |"
                )
        rr = rows["redundancy"]
        summary.append(
            {
                "experiment": "redundancy",
                "cells": len(rr),
                "tracked_correct_min": float(min(r["tracked_correct"] for r in rr)),
                "tracked_correct_two_branches_min": float(
                    min(r.get("tracked_correct_two_branches", np.nan) for r in rr)
                ),
                "per_image_correct_mean": float(np.mean([r["per_image_correct"] for r in rr])),
            }
        )
        lines.append("")
    config = {"noise": a.noise, "delta_cameras": a.delta_cameras, "delta_samples": a.delta_samples}
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"summary": summary, "rows": rows, "config": config}, f, indent=1)
    if a.plot and rows["deltas"]:
        plot_deltas([(_run_label(config, ""), rows["deltas"])], a.plot)
    if a.json:
        print(json.dumps({"summary": summary}))
    else:
        print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
