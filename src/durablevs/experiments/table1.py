"""Table I: data efficiency of every method over several cells per environment (``dvs reproduce table1``)."""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from durablevs.baselines.nn import learn_nn
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.common import pyplot
from durablevs.experiments.paper import PAPER_TABLE1
from durablevs.io.dataset import Dataset
from durablevs.io.jsonable import from_jsonable_number
from durablevs.learning.learn import learn
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.client import project_points
from durablevs.sim.pybullet.collection import collect_dataset
from durablevs.sim.synthetic import make_synthetic_cell

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------
# Table I: data efficiency

METHODS_T1 = ("nn1", "nn2", "nn3", "nn4", "nofull", "onlyfull", "dvs", "true")
LABELS_T1 = {
    "nn1": "NN1",
    "nn2": "NN2",
    "nn3": "NN3",
    "nn4": "NN4",
    "nofull": "DVS-NoFull",
    "onlyfull": "DVS-OnlyFull",
    "dvs": "DVS",
    "true": "true model (floor)",
}
# environment -> (kind, robot, the paper's environment whose numbers are quoted beside it)
ENVIRONMENTS = {
    "ur5-synthetic": ("synthetic", "ur5", "UR5 (sim)"),
    "xarm6-synthetic": ("synthetic", "xarm6", "Xarm (sim)"),
    "ur5-pybullet": ("pybullet", "ur5", "UR5 (sim)"),
    "xarm6-pybullet": ("pybullet", "xarm6", "Xarm (sim)"),
}
NOISE_PX = 0.4  # synthetic cells: pixel noise sigma (the PyBullet cells have the detector's own noise)
TEST_SAMPLES = 100


def pybullet_available() -> bool:
    """True when PyBullet (the ``sim`` extra) is installed, so the PyBullet cells can run here."""
    try:
        import pybullet  # noqa: F401
    except ImportError:
        return False
    return True


def _cell_data(env: str, seed: int, n_train: int):
    """One cell of an environment: (train Dataset with n_train samples, test Dataset, floor error function).

    The floor is the pixel error of the true geometry on the test samples: for synthetic cells the true
    model; for PyBullet cells the analytic projection of the true marker corners against the detections."""
    kind, robot, _ = ENVIRONMENTS[env]
    if kind == "synthetic":
        cell = make_synthetic_cell(robot, 2, seed)  # 3 markers = 12 features, 2 cameras
        tr = cell.dataset(n_train, 1000 + seed, NOISE_PX)
        te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE_PX)
        floor = error_stats(cell.true_model().predict_np(te.joints), te.pixels)
        return tr, te, floor
    t0 = time.perf_counter()
    with PyBulletCell(robot, n_cameras=2, seed=seed) as cell:
        d_tr = collect_dataset(cell, n_train, seed=1000 * seed + 1)
        d_te = collect_dataset(cell, TEST_SAMPLES, seed=1000 * seed + 2)
    log.info(
        f"  collected {env} cell {seed}: {n_train} + {TEST_SAMPLES} rendered samples in "
        f"{time.perf_counter() - t0:.1f} s"
    )

    def ds(d):
        return Dataset(d["joints"], d["pixels"], d["image_size"], d["intrinsics"], None, {})

    truth = np.stack(
        [
            project_points(d_te["true_intrinsics"], d_te["true_T_cam_world"], p)[0]
            for p in d_te["true_p_world"]
        ]
    )
    return ds(d_tr), ds(d_te), error_stats(truth, d_te["pixels"])


def run_method(method: str, tr, te, seed: int) -> dict:
    """Learn with one Table I method on ``tr`` and evaluate on ``te``: {"test", "seconds", "train"}."""
    t0 = time.perf_counter()
    try:
        if method.startswith("nn"):
            model, info = learn_nn(tr, method, seed=seed)
            train = info["train_error"]["mean"]
        else:
            res = learn(tr, method=method, seed=seed)
            model, train = res.model, res.train_error["mean"]
        secs = time.perf_counter() - t0
        test = error_stats(model.predict_np(te.joints), te.pixels)
        e = test["mean"] if test["behind_camera"] == 0 else float("inf")
    except DVSError as ex:  # a failed fit counts as a failure of the method, not a crash of the table
        log.info(f"    {method}: failed ({ex})")
        return {"test": float("inf"), "seconds": time.perf_counter() - t0, "train": float("nan"), "error": str(ex)}
    return {"test": float(e), "seconds": secs, "train": float(train)}


def _summary(values: list) -> dict:
    v = np.asarray(values, dtype=np.float64)
    fin = v[np.isfinite(v)]
    out = {
        "mean": float(v.mean()) if len(fin) == len(v) else float("inf"),
        "cells": len(v),
        "failed": int(len(v) - len(fin)),
    }
    if len(fin):
        out.update(
            {
                "median": float(np.median(fin)),
                "std": float(fin.std(ddof=1)) if len(fin) > 1 else 0.0,
                "min": float(fin.min()),
                "max": float(fin.max()),
            }
        )
    return out


def table1(envs=("ur5-synthetic", "xarm6-synthetic"), sizes=(50, 75, 100), cells: int = 3, methods=METHODS_T1) -> dict:
    """Run Table I. Returns {"config", "rows": [{env, samples, method, summary, per_cell}], "seconds"}.

    Per cell (seed s) the training sets are nested (the first N of one 100-sample draw) so that the curves
    over N compare like with like; the 100 test samples are a separate draw of the same cell."""
    t_all = time.perf_counter()
    unknown = [e for e in envs if e not in ENVIRONMENTS]
    if unknown:
        raise DVSError(f"unknown environment(s) {unknown}; expected some of {', '.join(ENVIRONMENTS)}")
    bad = [m for m in methods if m not in METHODS_T1]
    if bad:
        raise DVSError(f"unknown method(s) {bad}; expected some of {', '.join(METHODS_T1)}")
    sizes = sorted(int(s) for s in sizes)
    per: dict = {}  # (env, N, method) -> list of per-cell dicts
    for env in envs:
        for s in range(cells):
            full_tr, te, floor = _cell_data(env, s, max(sizes))
            for N in sizes:
                tr = full_tr.subset(np.arange(N))
                for method in methods:
                    if method == "true":
                        r = {"test": floor["mean"], "seconds": 0.0, "train": float("nan")}
                    else:
                        r = run_method(method, tr, te, s)
                    r["cell"] = s
                    per.setdefault((env, N, method), []).append(r)
                    log.info(f"  {env} cell {s} N={N} {method}: test {r['test']:.3f} px ({r['seconds']:.1f} s)")
    rows = []
    for (env, N, method), rs in per.items():
        rows.append(
            {
                "env": env,
                "samples": N,
                "method": method,
                "test_px": _summary([r["test"] for r in rs]),
                "seconds_median": float(np.median([r["seconds"] for r in rs])),
                "per_cell": rs,
            }
        )
    return {
        "config": {
            "envs": list(envs),
            "sizes": sizes,
            "cells": cells,
            "methods": list(methods),
            "test_samples": TEST_SAMPLES,
            "noise_px_synthetic": NOISE_PX,
            "cameras": 2,
            "features": 12,
        },
        "rows": rows,
        "checks": table1_checks(rows),
        "seconds": time.perf_counter() - t_all,
    }


def table1_row(rows, env, N, method):
    for r in rows:
        if r["env"] == env and r["samples"] == N and r["method"] == method:
            return r
    return None


def table1_checks(rows: list) -> list:
    """The claims the issue asks to show, per environment at its smallest training size:
    DVS within 1.1x the floor, and >= 5x lower than the best neural baseline."""
    out = []
    envs = sorted({r["env"] for r in rows}, key=list(ENVIRONMENTS).index)
    for env in envs:
        N = min(r["samples"] for r in rows if r["env"] == env)
        d, fl = table1_row(rows, env, N, "dvs"), table1_row(rows, env, N, "true")
        nns = [table1_row(rows, env, N, m) for m in ("nn1", "nn2", "nn3", "nn4")]
        nns = [r for r in nns if r is not None]
        c = {"env": env, "samples": N}
        if d is not None and fl is not None:
            c["dvs_over_floor"] = d["test_px"]["mean"] / fl["test_px"]["mean"]
            c["dvs_within_1.1x_floor"] = bool(c["dvs_over_floor"] <= 1.1)
            # per cell too: the mean can hide one bad cell
            pc = [a["test"] / b["test"] for a, b in zip(d["per_cell"], fl["per_cell"])]
            c["dvs_over_floor_worst_cell"] = float(max(pc))
        if d is not None and nns:
            best = min(nns, key=lambda r: r["test_px"]["mean"])
            c["best_nn"] = best["method"]
            c["best_nn_over_dvs"] = best["test_px"]["mean"] / d["test_px"]["mean"]
            c["dvs_5x_better_than_best_nn"] = bool(c["best_nn_over_dvs"] >= 5)
        out.append(c)
    return out


def fmt(x, p=2):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "fail"
    return f"{x:.{p}f}"


def table1_markdown(t: dict) -> str:
    """One block per environment: rows = training sizes, columns = methods, "ours mean +- std (paper)"."""
    rows = t["rows"]
    methods = [m for m in METHODS_T1 if m in t["config"]["methods"]]
    out = []
    for env in t["config"]["envs"]:
        paper_env = ENVIRONMENTS[env][2]
        out.append(f"**{env}** ({t['config']['cells']} cells; in parentheses: the paper's {paper_env}, quoted)\n")
        out.append("| samples | " + " | ".join(LABELS_T1[m] for m in methods) + " |")
        out.append("|---|" + "---|" * len(methods))
        for N in t["config"]["sizes"]:
            cells_ = []
            for m in methods:
                r = table1_row(rows, env, N, m)
                if r is None:
                    cells_.append("")
                    continue
                s = r["test_px"]
                txt = fmt(s["mean"])
                if s.get("std") is not None and s["cells"] > 1 and math.isfinite(s["mean"]):
                    txt += f" ± {fmt(s['std'])}"
                if s.get("failed"):
                    txt += f" ({s['failed']} failed)"
                q = PAPER_TABLE1.get(paper_env, {}).get(N, {}).get(m)
                if q is not None:
                    txt += f" ({q:.2f})"
                cells_.append(txt)
            out.append(f"| {N} | " + " | ".join(cells_) + " |")
        out.append("")
    out.append(
        "Mean test error (px) over the cells ± standard deviation across cells; parentheses: the paper's "
        "Table I (quoted, its own data and cells)."
    )
    return "\n".join(out)


def checks_markdown(checks: list) -> str:
    lines = [
        "| environment | samples | DVS / floor (mean) | worst cell | within 1.1x | best NN | best NN / DVS | >= 5x |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in checks:
        yn = lambda b: "yes" if b else "**no**"  # noqa: E731
        lines.append(
            f"| {c['env']} | {c['samples']} | {fmt(c.get('dvs_over_floor'), 3)} | "
            f"{fmt(c.get('dvs_over_floor_worst_cell'), 3)} | {yn(c.get('dvs_within_1.1x_floor'))} | "
            f"{LABELS_T1.get(c.get('best_nn'), 'n/a')} | {fmt(c.get('best_nn_over_dvs'), 1)} | "
            f"{yn(c.get('dvs_5x_better_than_best_nn'))} |"
        )
    return "\n".join(lines)


COLOURS = {
    "nn1": "#9ecae1",
    "nn2": "#6baed6",
    "nn3": "#3182bd",
    "nn4": "#08519c",
    "nofull": "#fdae6b",
    "onlyfull": "#e6550d",
    "dvs": "#31a354",
    "true": "black",
}


def plot_table1(t: dict, path: str) -> None:
    """Test error vs training samples, one panel per environment, log scale; the paper's values as hollow marks."""
    plt = pyplot()
    from matplotlib.lines import Line2D

    envs = t["config"]["envs"]
    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.8), squeeze=False)
    for ax, env in zip(axes[0], envs):
        paper_env = ENVIRONMENTS[env][2]
        for m in t["config"]["methods"]:
            rs = sorted([r for r in t["rows"] if r["env"] == env and r["method"] == m], key=lambda r: r["samples"])
            if not rs:
                continue
            x = [r["samples"] for r in rs]
            y = [from_jsonable_number(r["test_px"]["mean"]) for r in rs]
            y = [v if math.isfinite(v) else np.nan for v in y]
            ls = "--" if m == "true" else "-"
            ax.plot(x, y, ls, marker="o", ms=4, color=COLOURS[m], label=LABELS_T1[m])
            pq = [PAPER_TABLE1.get(paper_env, {}).get(N, {}).get(m) for N in x]
            if any(v is not None for v in pq):
                ax.plot(
                    x,
                    [np.nan if v is None else v for v in pq],
                    ":",
                    marker="o",
                    ms=5,
                    mfc="none",
                    color=COLOURS[m],
                    lw=0.8,
                )
        ax.set_yscale("log")
        ax.set_xlabel("training samples")
        ax.set_ylabel("mean test error (px)")
        ax.set_title(f"{env}  (hollow, dotted: paper's {paper_env}, quoted)", fontsize=9)
        ax.set_xticks(t["config"]["sizes"])
        ax.grid(alpha=0.3, which="both")
    handles, labels = axes[0][0].get_legend_handles_labels()
    handles.append(Line2D([], [], ls=":", marker="o", mfc="none", color="grey", lw=0.8))
    labels.append("paper (quoted)")
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
