"""The results page (``dvs reproduce``): runs every part and writes ``docs/results.md`` with its figures."""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time

from durablevs.experiments.bench import bench, bench_markdown, plot_bench
from durablevs.experiments.common import machine_info, probe_text
from durablevs.experiments.eye_in_hand_doc import PAGE as EYE_IN_HAND_PAGE
from durablevs.experiments.eye_in_hand_doc import write_page as write_eye_in_hand_page
from durablevs.experiments.learning_eval import learning, learning_markdown
from durablevs.experiments.paper import TABLE2
from durablevs.experiments.table1 import (
    ENVIRONMENTS,
    LABELS_T1,
    checks_markdown,
    fmt,
    plot_table1,
    pybullet_available,
    table1,
    table1_markdown,
    table1_row,
)
from durablevs.experiments.topics import topic_sections
from durablevs.experiments.zoo_eval import zoo_section
from durablevs.io.atomic import write_json_atomic
from durablevs.io.jsonable import to_jsonable

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------------
# the results page

PARTS = ("table1", "table2", "learning", "online", "servo")
ZOO_FILE = "zoo.json"  # the zoo evaluation's output next to results.json, rendered into the page when present
ZOO_TIMING_FILE = "zoo_timing.json"  # the same, one process on a quiet machine, for the learning-time claims
SUBCOMMAND_RUNS = {  # part -> (command, quick args, full args, figure written into --out)
    "online": (
        "online-eval",
        [["--scenario", "all", "--trials", "1"]],
        [["--scenario", "all", "--trials", "5"]],
        "online_eval.png",
    ),
    "servo": (
        "servo-eval",
        [["--env", "synth-ur5", "--targets", "5", "--quiet"]],
        [["--env", "synth-ur5", "--targets", "50", "--quiet"], ["--env", "synth-xarm6", "--targets", "50", "--quiet"]],
        "servo_error.png",
    ),
}


def _unjson(o):
    if isinstance(o, dict):
        return {k: _unjson(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_unjson(v) for v in o]
    if o == "inf":
        return float("inf")
    if o == "-inf":
        return float("-inf")
    return o


def _run_dvs(args: list, timeout: float) -> tuple[int, str, str]:
    env = dict(os.environ)
    src = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "1")
    try:
        r = subprocess.run(
            [sys.executable, "-m", "durablevs.cli", *args], capture_output=True, text=True, timeout=timeout, env=env
        )
    except subprocess.TimeoutExpired:
        return 124, "", f"timed out after {timeout:.0f} s"
    return r.returncode, r.stdout, r.stderr


def run_subcommand_part(part: str, quick: bool, fig_dir: str, timeout: float = 3600) -> dict:
    """Run ``dvs online-eval`` / ``dvs servo-eval`` as subprocesses; keep their table and figure."""
    cmd, qargs, fargs, fig = SUBCOMMAND_RUNS[part]
    runs = []
    for k, args in enumerate(qargs if quick else fargs):
        tmp = tempfile.mkdtemp(prefix=f"dvs-{part}-")
        full = [cmd, *args, "--out", tmp]
        log.info(f"  running dvs {' '.join(full[:-2])}")
        t0 = time.perf_counter()
        rc, out, err = _run_dvs(full, timeout)
        secs = time.perf_counter() - t0
        run = {"command": "dvs " + " ".join(a for a in full[:-2]), "seconds": secs, "rc": rc, "stdout": out.strip()}
        if rc != 0:
            run["error"] = (err.strip().splitlines() or ["(no message)"])[-1]
        src = os.path.join(tmp, fig)
        if os.path.exists(src):
            name = f"{part}_{k}.png" if len(fargs if not quick else qargs) > 1 else f"{part}.png"
            shutil.copyfile(src, os.path.join(fig_dir, name))
            run["figure"] = name
        shutil.rmtree(tmp, ignore_errors=True)
        runs.append(run)
        log.info(f"  dvs {cmd}: exit {rc} in {secs:.0f} s")
    return {"status": "ok" if all(r["rc"] == 0 for r in runs) else "failed", "runs": runs}


def results_page(
    out: str, *, quick: bool = False, sim: bool = False, parts=PARTS, quick_cfg: dict, full_cfg: dict
) -> dict:
    """(Re)run ``parts``, keep the others from ``out/results.json``, write ``out/results.md`` and its figures."""
    fig_dir = os.path.join(out, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    store_path = os.path.join(out, "results.json")
    store = {}
    if os.path.exists(store_path):
        try:
            with open(store_path) as f:
                store = _unjson(json.load(f))
        except (OSError, json.JSONDecodeError):
            store = {}
    cfgs = quick_cfg if quick else full_cfg
    flag = " --quick" if quick else ""
    seconds = {}
    for part in parts:
        t0, c0 = time.perf_counter(), _cpu_seconds()
        log.info(f"results: {part}{flag}")
        if part == "table1":
            c = cfgs["table1"]
            envs = ["ur5-synthetic", "xarm6-synthetic"] + (
                ["ur5-pybullet", "xarm6-pybullet"] if sim and pybullet_available() else []
            )
            data = table1(envs, c["sizes"], c["cells"])
            command = f"dvs reproduce table1{flag}" + (" --sim" if sim else "")
        elif part == "table2":
            c = cfgs["table2"]
            data = bench(
                c["repeats"],
                learn_repeats=c["learn_repeats"],
                lbfgs_learn_repeats=c["lbfgs_learn_repeats"],
                    )
            command = f"dvs reproduce table2{flag} (= dvs bench{flag})"
        elif part == "learning":
            data = learning(**cfgs["learning"])
            command = f"dvs reproduce learning{flag}"
        else:
            data = run_subcommand_part(part, quick, fig_dir)
            command = " ; ".join(r["command"] for r in data.get("runs", [])) or data.get("command", "")
        seconds[part] = time.perf_counter() - t0
        store[part] = {
            "data": data,
            "seconds": seconds[part],
            "cpu_seconds": _cpu_seconds() - c0,
            "command": command,
            "quick": quick,
            "machine": machine_info(),
            "date": time.strftime("%Y-%m-%d %H:%M"),
        }
        write_json_atomic(store_path, to_jsonable(store))  # after each part: a long run keeps what it has done
    if "table1" in store:
        plot_table1(store["table1"]["data"], os.path.join(fig_dir, "table1_error_vs_samples.png"))
    if "table2" in store:
        plot_bench(store["table2"]["data"], os.path.join(fig_dir, "table2_speed.png"))
    quick_store = None
    qpath = os.path.join(out, "quick", "results.json")
    if not quick and os.path.exists(qpath):
        try:
            with open(qpath) as f:
                quick_store = _unjson(json.load(f))
        except (OSError, json.JSONDecodeError):
            quick_store = None
    zoo, zoo_timing = (read_zoo(os.path.join(out, name)) for name in (ZOO_FILE, ZOO_TIMING_FILE))
    page = os.path.join(out, "results.md")
    with open(page, "w") as f:
        f.write(page_markdown(store, quick_store, zoo, zoo_timing) + topic_sections(out) +
                f"\n## Eye-in-hand and mixed rigs\n\nWrist cameras, world-fixed markers and mixed rigs have a page of "
                f"their own: [{EYE_IN_HAND_PAGE}]({EYE_IN_HAND_PAGE}).\n")
    write_eye_in_hand_page(out)
    return {"page": page, "seconds": seconds}


def read_zoo(path: str) -> dict | None:
    """A ``dvs zoo-eval --out`` file next to results.json (a long run of its own), or None when absent/unreadable."""
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return _unjson(json.load(f))
    except (OSError, json.JSONDecodeError):
        return None


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and its finished children: on a shared machine, the wall time a
    quiet single-threaded run would take (everything here runs on one thread)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _machine_line(m: dict) -> str:
    la = m.get("load_average")
    return (
        f"{m.get('cpu', 'unknown CPU')}, {m.get('cpus')} logical CPUs, load average {la} at the end of the run, "
        f"torch {m.get('torch')} ({m.get('torch_threads')} thread), numpy {m.get('numpy')}, Python {m.get('python')}"
    )


def _header(entry: dict) -> str:
    cpu = entry.get("cpu_seconds")
    return (
        f"Command: `{entry['command']}` - run {entry['date']}, took **{entry['seconds']:.0f} s** wall"
        + (f" ({cpu:.0f} s CPU)" if cpu is not None else "")
        + f", {'quick variant' if entry['quick'] else 'full variant'}.  \nMachine: {_machine_line(entry['machine'])}."
    )


def ablation_notes(t: dict) -> str:
    """Facts about the ablations, computed from the table (so the page never contradicts its numbers)."""
    lines = []
    rows = t["rows"]
    for env in t["config"]["envs"]:
        for N in t["config"]["sizes"]:
            fl = table1_row(rows, env, N, "true")
            if fl is None:
                continue
            parts = []
            for m in ("nofull", "onlyfull", "dvs"):
                r = table1_row(rows, env, N, m)
                if r is None:
                    continue
                rat = [a["test"] / b["test"] for a, b in zip(r["per_cell"], fl["per_cell"])]
                bad = sum(1 for x in rat if not x <= 2.0)
                span = f"{rat[0]:.2f}x" if len(rat) == 1 else f"{min(rat):.2f}-{max(rat):.2f}x"
                parts.append(f"{LABELS_T1[m]} {span} the floor" + (f", **{bad}/{len(rat)} cells > 2x**" if bad else ""))
            lines.append(f"- {env}, {N} samples: " + "; ".join(parts))
    return "\n".join(lines)


def _ratios(t: dict, env: str, N: int, method: str) -> list:
    r, fl = table1_row(t["rows"], env, N, method), table1_row(t["rows"], env, N, "true")
    if r is None or fl is None:
        return []
    return [a["test"] / b["test"] for a, b in zip(r["per_cell"], fl["per_cell"])]


def ablation_summary(t: dict) -> str:
    """What the ablations did, against what the paper says they do; every number computed from the table."""
    sizes, envs = t["config"]["sizes"], t["config"]["envs"]
    out = []
    fails = {N: [x for e in envs for x in _ratios(t, e, N, "onlyfull")] for N in sizes}
    if any(fails.values()):
        counts = ", ".join(
            f"{sum(1 for x in v if not x <= 2.0)}/{len(v)} cells at {N} samples" for N, v in fails.items() if v
        )
        out.append(
            "**DVS-OnlyFull** (full-model learning only, from the default start: triangulated cameras and "
            "structure, all-zero DH table) ends more than 2x above the floor (a local minimum) in "
            + counts
            + ". The paper: it 'sometimes fails to learn accurate models, especially as we reduce the amount of "
            "training data', and can match DVS at 75 or 100 samples."
        )
        lo, hi = min(s for s in fails if fails[s]), max(s for s in fails if fails[s])
        f_lo = sum(1 for x in fails[lo] if not x <= 2.0) / len(fails[lo])
        f_hi = sum(1 for x in fails[hi] if not x <= 2.0) / len(fails[hi])
        if hi > lo and f_hi >= 0.5:
            out.append(
                f"Where we differ: here more data helps DVS-OnlyFull little ({100 * f_lo:.0f} % of cells fail "
                f"at {lo} samples, {100 * f_hi:.0f} % at {hi}), while the paper's OnlyFull reaches DVS's error "
                "on the simulated xArm at 75 and 100 samples. Our OnlyFull runs Levenberg-Marquardt from the "
                "all-zero DH table, where every joint axis is parallel to the first; which local minimum it "
                "reaches depends on the cell more than on the amount of data. The conclusion of the ablation "
                "is the same: without the first two stages, learning is unreliable."
            )
    nf = [x for e in envs for N in sizes for x in _ratios(t, e, N, "nofull")]
    if nf:
        better = total = 0
        for e in envs:
            for N in sizes:
                for a, b in zip(_ratios(t, e, N, "nofull"), _ratios(t, e, N, "dvs")):
                    total += 1
                    better += b < a
        out.append(
            f"**DVS-NoFull** (stages a and b, no full-model stage) is {min(nf):.2f}-{max(nf):.2f}x the floor, "
            "much closer to it than in the paper (where it is 10-17x DVS): our kinematic stage identifies the "
            "joint axes (product of exponentials) from the stage-a poses before refining the DH table, so what "
            "is left without the full stage is mostly the error of the stage-a poses. The full stage still "
            f"lowers the test error in {better} of {total} (environment, size, cell) cases."
        )
    d = [x for e in envs for N in sizes for x in _ratios(t, e, N, "dvs")]
    if d:
        out.append(f"**DVS** is {min(d):.3f}-{max(d):.3f}x the floor over every environment, size and cell.")
    nn = [
        (table1_row(t["rows"], e, N, m) or {}).get("test_px", {}).get("mean")
        for e in envs
        for N in sizes
        for m in ("nn1", "nn2", "nn3", "nn4")
    ]
    nn = [x for x in nn if x is not None]
    if nn:
        out.append(
            f"**Neural baselines**: {min(nn):.1f}-{max(nn):.1f} px mean test error. They are stronger than "
            "the paper's (input/output normalisation, early stopping, restarts) and still far from DVS."
        )
    return "\n\n".join(out)


def at_a_glance(store: dict) -> str:
    """The issue's must-show claims, each with its measured number (or 'not run')."""
    yn = lambda b: "yes" if b else "**no**"  # noqa: E731
    L = ["| claim | measured | holds |", "|---|---|---|"]
    if "table1" in store:
        ch = store["table1"]["data"]["checks"]
        for c in ch:
            L.append(
                f"| DVS within 1.1x the floor at {c['samples']} samples, {c['env']} | "
                f"{fmt(c.get('dvs_over_floor'), 3)}x (worst cell {fmt(c.get('dvs_over_floor_worst_cell'), 3)}x) | "
                f"{yn(c.get('dvs_within_1.1x_floor'))} |"
            )
        for c in ch:
            L.append(
                f"| DVS >= 5x lower than the best neural baseline at {c['samples']} samples, {c['env']} | "
                f"{LABELS_T1.get(c.get('best_nn'), 'n/a')} / DVS = {fmt(c.get('best_nn_over_dvs'), 1)}x | "
                f"{yn(c.get('dvs_5x_better_than_best_nn'))} |"
            )
    if "table2" in store:
        b = store["table2"]["data"]
        q, r = b["queries"].get("learn_50_samples", {}), b["reference"].get("learn_50_samples", {})
        if q.get("median_s") is not None:
            L.append(f"| learn from 50 samples <= 3 s | {q['median_s']:.2f} s | {yn(q['median_s'] <= 3)} |")
            if r.get("median_s") is not None:
                sp = r["median_s"] / q["median_s"]
                L.append(
                    f"| learn from 50 samples >= 20x faster than L-BFGS (same run) | {sp:.1f}x "
                    f"({r['median_s']:.1f} s) | {yn(sp >= 20)} |"
                )
        for row, v in b["vs_paper"].items():
            L.append(
                f"| {TABLE2[row][0]} >= 10x faster than the paper's figure (quoted, other machine) | "
                f"{fmt(v, 1)}x | {yn(v is not None and v >= 10)} |"
            )
    return "\n".join(L)


def run_times(store: dict, quick_store: dict | None) -> str:
    L = ["| part | variant | command | wall (s) | CPU (s) | load average at the end |", "|---|---|---|---|---|---|"]
    for name, st in (("full", store), ("quick", quick_store or {})):
        es = [st[p] for p in PARTS if st.get(p)]
        for part in PARTS:
            e = st.get(part)
            if not e:
                continue
            L.append(
                f"| {part} | {'quick' if e['quick'] else 'full'} | `{e['command']}` | {e['seconds']:.0f} | "
                f"{fmt(e.get('cpu_seconds'), 0)} | {e['machine'].get('load_average')} |"
            )
        if len(es) > 1:
            cpu = sum(e.get("cpu_seconds") or 0.0 for e in es)
            name = "quick" if all(e["quick"] for e in es) else name  # the quick page's own store
            L.append(
                f"| **all** | {name} | `dvs reproduce results{' --quick' if name == 'quick' else ' --sim'}` | "
                f"**{sum(e['seconds'] for e in es):.0f}** | {cpu:.0f} | |"
            )
    return "\n".join(L)


def page_markdown(store: dict, quick_store: dict | None = None, zoo: dict | None = None,
                  zoo_timing: dict | None = None) -> str:
    L = [
        "# Results: the paper's experiments, reproduced",
        "",
        "Generated by `dvs reproduce results` (`--quick` for the quick variants; `--parts table1,...` reruns only some "
        "parts and keeps the others from `docs/results.json`; `--parts ''` only rewrites this page and its figures). "
        "Each section names the command that regenerates it, how long it took and on which machine. Numbers quoted "
        "from the paper come from its own data and machine (a 2.40 GHz Intel i9 laptop): they are printed beside ours "
        "for orientation, not as the same experiment.",
        "",
        "**Timings on this page were measured on a shared 2-core machine** (load average in each section's header): "
        "medians are robust to that, but absolute times will be lower on a quiet machine, and the CPU time of each "
        "part (one thread) is the better estimate of its quiet wall time. Ratios to the references are measured in "
        "the same run, query after query, so they are affected much less.",
        "",
        "## At a glance",
        "",
        at_a_glance(store),
        "",
        "## Run times",
        "",
        run_times(store, quick_store),
        "",
        "The quick variants (`--quick`: Table I with 1 cell and 50 samples, the speed table with 20 repeats and one "
        "learning run each, one-trial online and 5-target servo evaluations) write their own page with "
        "`dvs reproduce results --quick --out docs/quick`.",
        "",
    ]
    if "table1" in store:
        e = store["table1"]
        t = e["data"]
        L += [
            "## Table I: data efficiency",
            "",
            _header(e),
            "",
            f"Each cell (seed): *synthetic*: random cameras and intrinsics (2 cameras, 3 square markers = 12 "
            f"features, {t['config']['noise_px_synthetic']} px pixel noise, markers missing when out of view or "
            "facing away); *pybullet* (`--sim`): the PyBullet cell of `durablevs.sim.pybullet` (rendered "
            "640 x 480 images, ArUco detection, 3 markers = 12 features, 2 cameras, nominal intrinsics a few % "
            "off). Training on the first N of one draw of random joint configurations, testing on "
            f"{t['config']['test_samples']} other samples of the same cell. Error = mean pixel distance over the "
            "observed test features. *true model* = the cell's true geometry on the same test samples (the floor set "
            "by the noise). Neural baselines: `durablevs.baselines.nn` (input/output normalisation, masked MSE, Adam "
            "full batch, early stopping on a 20 % validation split, 4 restarts, best on validation).",
            "",
            table1_markdown(t),
            "",
            "![error vs samples](figures/table1_error_vs_samples.png)",
            "",
            "### The claims, checked",
            "",
            checks_markdown(t["checks"]),
            "",
            "### Ablations, per cell",
            "",
            ablation_notes(t),
            "",
            *(
                [
                    (
                        "PyBullet cells: the *floor* there is the true geometry (analytic projection of the true "
                        "marker "
                        "corners) against the detections, so it contains the detector's systematic corner offsets; a "
                        "learned "
                        "model absorbs part of them into its feature structure and can go below it (ratio < 1)."
                    ),
                    "",
                ]
                if any(ENVIRONMENTS[e][0] == "pybullet" for e in t["config"]["envs"])
                else []
            ),
            ablation_summary(t),
            "",
        ]
    if "table2" in store:
        e = store["table2"]
        b = e["data"]
        L += [
            "## Table II: speed",
            "",
            _header(e),
            "",
            f"One query at a time on a 6-DoF UR5 model with {b['setup']['m']} features in {b['setup']['c']} cameras, "
            f"median over {b['setup']['repeats']} calls after 3 warm-up calls "
            f"({b['setup']['reference_inference_repeats']} "
            "for the L-BFGS inference references; learning: median of the runs). *Ours* is the fastest implementation "
            "in the package for the query (every candidate is in `bench.json` under `variants`, with its gradient "
            "checked against autograd); the *reference* is the paper's way, timed in the same run: the `nn.Module` "
            "with parameters requiring grad and `loss.backward()`, L-BFGS (`torch.optim.LBFGS`, strong Wolfe) for "
            "inference and `learn(method='lbfgs')` for learning. Inference queries start one servo step away "
            "(true joints + N(0, 0.05^2) rad); pose from image needs none (its warm-start timing is listed "
            "below the table)." + probe_text(b.get("setup", {})),
            "",
            bench_markdown(b),
            "",
            "![speed](figures/table2_speed.png)",
            "",
            "### Targets, checked",
            "",
        ]
        L += [_speed_checks(b), ""]
        pr = b["queries"].get("infer_pose_from_image", {})
        if pr.get("median_s") is not None:
            v = {k: x["median_s"] for k, x in pr.get("variants", {}).items()}
            noisy = [x for k, x in v.items() if "noise" in k]
            L += [
                f"- Infer Pose from Image: {pr['median_s'] * 1e3:.3f} ms (paper: 0.5 ms), with no start: a target with"
                " >= 8 features over two cameras starts from a closed-form multi-camera pose "
                "(`durablevs.inference.pose.pose_dlt`: the algebraic error is linear in the 12 entries of [R | t], so"
                " one product of the target's coefficients with a precomputed matrix gives its normal equations; one "
                "12 x 12 packed Cholesky solve, then the nearest rotation). The bench's targets are exact pixels (as "
                "for every row), so that pose is exact, and the solver checks it before it returns (pixel residual < "
                "1e-6 px RMS, from one product of the pose with precomputed homogeneous-pixel coefficients, no "
                "Jacobian; largest pose-matrix error to the truth over the targets: "
                f"{pr.get('max_abs_error_to_truth', float('nan')):.1e}). The L-BFGS reference needs a start and "
                "gets the warm one. Of all rows this one is the closest to its 10x target, and like every "
                "single-query row it moves by about 2x with the machine's speed (see the probe): one run does "
                "not settle it (docs/speed.md lists the spread over repeated runs)."
                + (
                    f" Detected pixels are noisy: with 0.4 px noise the call takes {min(noisy) * 1e3:.3f}-"
                    f"{max(noisy) * 1e3:.3f} ms (Gauss-Newton until a step moves the pixels by < 0.001 px: 2-4 "
                    "steps from the warm start, the faster one there, 2-5 from the closed-form pose), "
                    f"{TABLE2['infer_pose_from_image'][1] / max(noisy):.1f}-"
                    f"{TABLE2['infer_pose_from_image'][1] / min(noisy):.1f}x faster than the paper's figure."
                    if noisy
                    else ""
                ),
                "",
            ]
        for row in ("gradient_full_model", "gradient_kinematics", "gradient_camera_feature"):
            q = b["queries"].get(row, {})
            if "variants" in q:
                v = ", ".join(f"{k}: {x['median_s'] * 1e3:.3f} ms" for k, x in q["variants"].items())
                L.append(f"- {TABLE2[row][0]}, every implementation timed: {v}.")
        L.append("")
    if "learning" in store:
        e = store["learning"]
        L += [
            "## Learning accuracy over many cells",
            "",
            _header(e),
            "",
            "Learned-model test error / true-model test error (the noise floor) on 100 held-out samples, per cell; "
            "`durablevs.experiments.learning_eval`.",
            "",
            learning_markdown(e["data"]),
            "",
        ]
    L += zoo_section(zoo, zoo_timing)
    for part, title in (("online", "Online learning (dvs online-eval)"), ("servo", "Servoing (dvs servo-eval)")):
        if part not in store:
            continue
        e = store[part]
        d = e["data"]
        L += [f"## {title}", ""]
        L += [_header(e), ""]
        for r in d.get("runs", []):
            L.append(
                f"`{r['command']}` (exit {r['rc']}, {r['seconds']:.0f} s)"
                + (f": {r['error']}" if r.get("error") else "")
            )
            L.append("")
            if r.get("stdout"):
                L += ["<details><summary>output</summary>", "", "```", r["stdout"], "```", "", "</details>", ""]
            if r.get("figure"):
                L += [f"![{part}](figures/{r['figure']})", ""]
        if part == "servo":
            L += [
                "The rendered PyBullet cells against the calibrated IBVS baseline (50 targets per cell, 8-12 min "
                "each, so not part of this page's run): [servo.md](servo.md#pybullet-cells-rendered-images-aruco-"
                "detection), `dvs servo-eval --env ur5|xarm6|panda --targets 50 --seed 1`.",
                "",
            ]
    return "\n".join(L).rstrip() + "\n"


def _speed_checks(b: dict) -> str:
    q, r = b["queries"], b["reference"]
    out = []
    ln = q.get("learn_50_samples", {}).get("median_s")
    lr = r.get("learn_50_samples", {}).get("median_s")
    if ln is not None:
        out.append(
            f"- Learn from 50 samples: {ln:.2f} s (target <= 3 s: {'yes' if ln <= 3 else '**no**'}); "
            + (
                f"L-BFGS reference {lr:.1f} s, {lr / ln:.1f}x (target >= 20x: {'yes' if lr / ln >= 20 else '**no**'}); "
                if lr
                else ""
            )
            + f"test error {q['learn_50_samples'].get('test_error_px', float('nan')):.3f} px (ours) vs "
            f"{r.get('learn_50_samples', {}).get('test_error_px', float('nan')):.3f} px (L-BFGS)."
        )
    below = [TABLE2[k][0] for k, v in b["vs_paper"].items() if v is not None and v < 10]
    na = [TABLE2[k][0] for k in TABLE2 if k != "learn_50_samples" and q.get(k, {}).get("median_s") is None]
    out.append(
        "- Every Table II row >= 10x faster than the paper's figure: "
        + (
            "yes"
            if not below and not na
            else ("**no**: " + ", ".join(below) if below else "") + (f" (not timed: {', '.join(na)})" if na else "")
        )
    )
    slow = [TABLE2[k][0] for k, v in b["speedup"].items() if k in TABLE2 and v is not None and v < 1]
    if slow:
        out.append(f"- Slower than the reference of the same run: {', '.join(slow)}")
    return "\n".join(out)
