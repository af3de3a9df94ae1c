"""``dvs bench --scale``: the cost of learning at large sample counts and large cells, and of a long online run.

Index letters: T samples, c cameras, m features.

Rows (each in its own spawned process, so that its peak memory is its own; one torch thread):

* ``learn_T``: ``learn`` on a zoo cell (ur5, 2 cameras, 3 markers = 12 features, 0.4 px) with T = 10^3,
  3 x 10^3, 10^4 samples: seconds, seconds per sample, peak resident memory (``resource.getrusage``
  ru_maxrss, the whole process: interpreter and torch included) and its growth during learning, the held-out
  ratio (as ``dvs zoo-eval``: mean error / floor on 100 held-out samples).
* ``big_cell``: 8 cameras x 100 features (25 markers on five fanned rings) x 500 samples, a ur5 built from
  ``sim.zoo`` parts (the zoo generator stops at 4 cameras / 6 markers): seconds, peak memory, ratio
  (target <= 1.05).
* ``online``: ``OnlineLearner`` fed ``observations`` samples of the unchanged 2-camera cell: resident memory
  every 10 % (flat = bounded), ``observe`` median / p99 ms.

Timings on a shared CPU are disturbed by other work; the JSON says what ran and where, and which figure the
learning-time targets (60 s at 10^4, a spread of time per sample <= 1.5x) are judged on: ``summary.time_claim``
(``--claim``, default CPU seconds of the learning process; JSONs without it were judged on wall seconds). Each
learn row records its rounds' fits and their stages (an outlier refit is warm, ``learning.refine``, unless it
does not explain the data). ``--run --merge docs/scale.json --out docs/scale.json`` runs the rows asked and
joins them into the stored JSON in one command.
"""

from __future__ import annotations

import json
import logging
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.learn import learn
from durablevs.online.learner import OnlineLearner
from durablevs.sim.zoo import ZooCell, chain_fk, look_at_camera, make_arm, make_zoo_cell, marker_mount

log = logging.getLogger(__name__)

SAMPLES = (1000, 3000, 10000)
NOISE = 0.4


def rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux ru_maxrss is in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Current resident memory, MB (``/proc/self/statm``; the peak where that is unavailable)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2**20
    except OSError:
        return rss_mb()


def ratio(model, cell, seed: int) -> float:
    te = cell.dataset(100, 2000 + seed, NOISE)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    return float(error_stats(model.predict_np(te.joints), te.pixels)["mean"] / floor)


def big_cell(seed: int = 0, cameras: int = 8, rings: int = 5) -> ZooCell:
    """A ur5 with ``rings`` x 5 markers (fanned rings of different radius / height) and ``cameras`` cameras on
    a ring around the workspace, 1280 x 720, f = 900 px."""
    arm = make_arm("ur5", seed)
    rng = np.random.default_rng(30_000 + seed)
    corners, normals = [], []
    for _ in range(rings):
        p, nrm = marker_mount(5, "fanned", 0.03, rng)
        corners.append(p)
        normals.append(nrm)
    p_flange, normals_flange = np.concatenate(corners), np.concatenate(normals)
    T_world_base = np.eye(4)
    q = np.clip(arm.home + rng.uniform(-1, 1, (200, arm.n)) * arm.spread, arm.limits[:, 0], arm.limits[:, 1])
    T = T_world_base @ chain_fk(arm.dh, arm.types, q)
    centre = T[:, :3, 3].mean(0)
    radius = float(np.percentile(np.linalg.norm(T[:, :3, 3] - centre, axis=1), 95)) + 0.1
    W, H = 1280.0, 720.0
    f = 900.0
    dist = f * radius / (0.85 * H / 2)
    Ks, Ts = [], []
    for k in range(cameras):
        az = 2 * np.pi * k / cameras
        el = np.radians(25 + 20 * (k % 2))
        eye = centre + dist * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        Ts.append(look_at_camera(eye, centre))
        Ks.append([f, f, W / 2, H / 2])
    K = np.array(Ks)
    return ZooCell(arm, T_world_base, p_flange, normals_flange, K, K * (1 + rng.normal(0, 0.01, K.shape)),
                   np.zeros((cameras, 5)), np.array(Ts), np.tile([W, H], (cameras, 1)),
                   info={"seed": seed, "layout": f"{rings} fanned rings"})


def learn_row(T: int, seed: int = 0, cell_kind: str = "zoo") -> dict:
    cell = make_zoo_cell("ur5", 2, seed) if cell_kind == "zoo" else big_cell(seed)
    ds = cell.dataset(T, 1000 + seed, NOISE)
    assert ds.pixels is not None
    before = rss_mb()
    t, cpu = time.perf_counter(), time.process_time()
    rounds: list = []
    res = learn(ds, seed=seed, rounds=rounds)
    secs, cpu = time.perf_counter() - t, time.process_time() - cpu
    out_meta = res.model.meta.get("outliers") or {}
    # each round's fit (round 0: the screening fit; an outlier refit: warm or the whole learner) and its stages
    fits = [{"round": i, "warm": bool((r.model.meta.get("refit") or {}).get("warm")), "seconds": r.seconds,
             "stages": [{k: st.get(k) for k in ("stage", "iterations", "seconds")} for st in r.stages]}
            for i, r in enumerate(rounds)]
    return {"row": "learn" if cell_kind == "zoo" else "big_cell", "samples": T, "cameras": cell.c,
            "features": cell.m, "seconds": secs, "seconds_per_sample": secs / T,
            "cpu_seconds": cpu, "cpu_seconds_per_sample": cpu / T, "peak_rss_mb": rss_mb(),
            "rss_before_mb": before, "ratio": ratio(res.model, cell, seed),
            "explains": None if res.fit is None else bool(res.fit.explains),
            # an outlier round refits warm (stage c from the previous model) or, when that does not explain the
            # data, the whole learner from its start
            "outlier_rounds": out_meta.get("rounds"), "outliers_excluded": out_meta.get("excluded"),
            "warm_refits": out_meta.get("warm"), "fits": fits,
            "observed_coordinates": int(2 * np.isfinite(ds.pixels).all(-1).sum())}


def online_row(observations: int = 10**6, seed: int = 0, chunk: int = 10_000, max_seconds: float = 0.0) -> dict:
    """``max_seconds`` > 0: stop after the chunk that passes this wall time (``observations`` then says how many
    were fed, ``requested`` how many were asked for)."""
    cell = make_zoo_cell("ur5", 2, seed)
    res = learn(cell.dataset(50, 1000 + seed, NOISE), seed=seed)
    ol = OnlineLearner(res.model)
    rng = np.random.default_rng(7 + seed)
    # written now, so that their pages are resident from the start (np.empty's pages join the resident memory as
    # they are first written: 17 MB of growth over 10^6 observations that is the bench's, not the learner's)
    times = np.full(observations, np.nan)
    cpu = np.full(observations, np.nan)
    normal = np.ones(observations, bool)  # the learner's state was "normal" before and after the observation
    mem: list = []
    events = 0
    t = 0
    start = time.perf_counter()
    while t < observations:
        k = min(chunk, observations - t)
        q = cell.sample_joints(k, rng)
        px = cell.render(q, NOISE, rng)
        for i in range(k):
            before = ol.state == "normal"
            t0, c0 = time.perf_counter(), time.process_time()
            ev = ol.observe(q[i], px[i])
            times[t + i], cpu[t + i] = time.perf_counter() - t0, time.process_time() - c0
            normal[t + i] = before and ol.state == "normal"
            events += ev is not None
        t += k
        if t % max(observations // 10, 1) < chunk or t == observations:
            mem.append([t, current_rss_mb()])
        if max_seconds and time.perf_counter() - start > max_seconds and t < observations:
            mem.append([t, current_rss_mb()])
            break
    requested, observations = observations, t
    times, cpu, normal = times[:t], cpu[:t], normal[:t]
    quiet = times[normal]  # nothing changes in this cell; "suspect" spans are the false alarms' attributions
    return {"row": "online", "observations": observations, "requested": requested,
            "seconds_per_observation": (time.perf_counter() - start) / max(observations, 1), "events": events,
            "alarms": len(ol.alarms), "normal_observations": int(normal.sum()),
            "observe_ms_median": float(np.median(quiet) * 1e3), "observe_ms_p99": float(np.percentile(quiet, 99) * 1e3),
            "observe_ms_median_all": float(np.median(times) * 1e3), "observe_ms_mean_all": float(times.mean() * 1e3),
            "observe_cpu_ms_median": float(np.median(cpu[normal]) * 1e3),
            "observe_cpu_ms_mean": float(cpu.mean() * 1e3),
            "rss_mb": mem, "rss_growth_mb_after_10pct": float(mem[-1][1] - mem[0][1]) if mem else None}


def _task(kind: str, args: tuple) -> dict:
    import torch

    torch.set_num_threads(1)
    if kind == "online":
        return online_row(*args)
    return learn_row(*args)


CLAIM = "cpu"  # the learning-time figure the targets judge by default (``--claim``): CPU seconds of the learning
# process (the machine is shared; its wall time counts the others' work), or "wall"
CLAIMS = {"cpu": "CPU seconds of the learning process (time.process_time; one torch thread)",
          "wall": "wall seconds (time.perf_counter)"}


def _summary(rows: list, claim: str | None = None) -> dict:
    """The bench's summary over ``rows``. ``claim``: the learning-time figure the 60 s and 1.5x targets judge,
    "cpu" or "wall" (None: wall, unnamed, as the JSONs before ``time_claim`` were judged)."""
    lr = [r for r in rows if r.get("row") == "learn" and "seconds" in r]
    lr = [r for r in lr if r["samples"] in SAMPLES] or lr  # the spread of the target's T when they ran
    per = [r["seconds_per_sample"] for r in lr]
    cpu = [r["cpu_seconds_per_sample"] for r in lr if "cpu_seconds_per_sample" in r]
    claimed = {}
    if claim is not None:
        spread = cpu if claim == "cpu" else per
        key = "cpu_seconds" if claim == "cpu" else "seconds"
        claimed = {"time_claim": claim, "time_claim_is": CLAIMS[claim],
                   "claim_time_per_sample_spread": float(max(spread) / min(spread))
                   if spread and len(spread) == len(lr) else None,
                   "claim_learn_10k_seconds": next((r.get(key) for r in lr if r["samples"] == 10000), None)}
    return {
        **claimed,
        "time_per_sample_spread": float(max(per) / min(per)) if per else None,
        "cpu_time_per_sample_spread": float(max(cpu) / min(cpu)) if cpu else None,
        "learn_10k_seconds": next((r["seconds"] for r in lr if r["samples"] == 10000), None),
        "learn_10k_cpu_seconds": next((r["cpu_seconds"] for r in lr if r["samples"] == 10000), None),
        "learn_10k_peak_rss_mb": next((r["peak_rss_mb"] for r in lr if r["samples"] == 10000), None),
        "big_cell_ratio": next((r["ratio"] for r in rows if r.get("row") == "big_cell" and "ratio" in r), None),
        "big_cell_samples": next((r["samples"] for r in rows if r.get("row") == "big_cell" and "ratio" in r), None),
        "online_observations": next((r["observations"] for r in rows if r.get("row") == "online"
                                     and "observe_ms_median" in r), None),
        "online_observe_ms_median": next((r["observe_ms_median"] for r in rows if r.get("row") == "online"
                                          and "observe_ms_median" in r), None),
        "online_rss_growth_mb": next((r["rss_growth_mb_after_10pct"] for r in rows if r.get("row") == "online"
                                      and "observe_ms_median" in r), None),
        "targets": {"time_per_sample_spread": 1.5, "learn_10k_seconds": 60, "learn_10k_peak_rss_mb": 2048,
                    "big_cell_ratio": 1.05, "online_observe_ms_median": 1.0},
    }


def scale_bench(samples=SAMPLES, big_samples: int = 500, observations: int = 10**6, seed: int = 0,
                command: str | None = None, out: str | None = None, online_seconds: float = 0.0,
                claim: str = CLAIM) -> dict:
    """All rows (see the module docstring), one process each, one after another: the learn rows, the online
    row, the big cell. ``out``: the JSON so far is written there after every row (``complete`` False until
    the last). ``claim``: the learning-time figure the targets judge ("cpu" or "wall", ``CLAIMS``)."""
    if claim not in CLAIMS:
        raise ValueError(f"claim: expected one of {', '.join(CLAIMS)}, found {claim!r}")
    tasks: list[tuple[str, tuple]] = [("learn", (T, seed, "zoo")) for T in samples]
    if observations:
        tasks.append(("online", (observations, seed, 10_000, online_seconds)))
    if big_samples:
        tasks.append(("learn", (big_samples, seed, "big")))
    command = command or ("python -m durablevs.experiments.scale_bench --samples "
                          f"{' '.join(map(str, samples))} --big-samples {big_samples} --observations {observations}")
    config = {"samples": list(samples), "big_samples": big_samples, "observations": observations, "seed": seed,
              "online_seconds": online_seconds, "claim": claim,
              "command": command, "defaults": f"dvs bench --scale: --samples {' '.join(map(str, SAMPLES))} "
              "--big-samples 500 --observations 1000000"}
    rows: list = []

    def result(complete: bool) -> dict:
        return {"summary": _summary(rows, claim), "rows": rows, "machine": machine_info(), "config": config,
                "complete": complete}

    for i, (kind, args) in enumerate(tasks):
        t0 = time.perf_counter()
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as ex:
            try:
                row = ex.submit(_task, kind, args).result()
            except Exception as e:  # a row that breaks (memory) is a result
                row = {"row": kind, "args": list(args), "error": f"{type(e).__name__}: {e}"[:300]}
        row["row_wall_seconds"] = time.perf_counter() - t0
        row["command"] = command
        row["load_average_after"] = machine_info().get("load_average")
        log.info(f"scale: {row}")
        rows.append(row)
        if out and i < len(tasks) - 1:
            write_json_atomic(out, to_jsonable(result(False)))
    return result(True)


FLAT_MB = 50.0  # "memory flat": resident memory grows by at most this after the first 10 % of the online run


def _per_fit(learn: dict) -> str:
    """"; CPU ms per sample per whole fit: T a, ..." where the rows know their outlier rounds, else "" (a warm
    refit, ``warm_refits``, is not a whole fit: it is not counted)."""
    parts = [f"{T} {1e3 * r['cpu_seconds_per_sample'] / (r['outlier_rounds'] - (r.get('warm_refits') or 0) + 1):.2f}"
             for T, r in sorted(learn.items())
             if r.get("outlier_rounds") is not None and "cpu_seconds_per_sample" in r]
    return f"; CPU ms per sample and whole fit (full outlier refits counted): {', '.join(parts)}" if parts else ""


def targets(res: dict) -> list[tuple[str, str, bool]]:
    """(target, measured, met) of each "Must show" line of the scale item, from a bench JSON (older JSONs
    without some summary keys: those are "not measured", a miss)."""
    s, rows = res["summary"], res["rows"]
    na = "not measured"
    learn = {r["samples"]: r for r in rows if r.get("row") == "learn" and "seconds" in r}
    out = []
    have = sorted(learn)
    spread, cspread = s.get("time_per_sample_spread"), s.get("cpu_time_per_sample_spread")
    claim = s.get("time_claim") or "wall"  # JSONs before time_claim were judged on wall time
    judged = s.get("claim_time_per_sample_spread") if "time_claim" in s else spread
    full = all(T in learn for T in SAMPLES)
    figures = f"wall {spread:.2f}" if spread is not None else ""
    figures += "" if cspread is None else f"{', ' if figures else ''}CPU {cspread:.2f}"
    out.append(("learning time per sample, max / min over T = " + ", ".join(map(str, SAMPLES))
                + f" ({claim} time, the claim; <= 1.5)",
                na if judged is None else f"{judged:.2f} over T = {', '.join(map(str, have))} ({figures})"
                + _per_fit(learn),
                judged is not None and full and judged <= 1.5))
    r = learn.get(10000)
    secs = None if r is None else (r.get("cpu_seconds") if claim == "cpu" else r["seconds"])
    out.append((f"10^4 samples: learning <= 60 s ({claim} time, the claim)",
                na if r is None else f"{r['seconds']:.1f} s wall"
                + (f", {r['cpu_seconds']:.1f} s CPU" if "cpu_seconds" in r else ""),
                secs is not None and secs <= 60))
    out.append(("10^4 samples: peak memory <= 2048 MB", na if r is None else f"{r['peak_rss_mb']:.0f} MB",
                r is not None and r["peak_rss_mb"] <= 2048))
    big = next((b for b in rows if b.get("row") == "big_cell" and "ratio" in b), None)
    out.append(("8 cameras x 100 features x 500 samples: held-out error <= 1.05 x the floor",
                na if big is None else f"{big['ratio']:.3f} at {big['samples']} samples",
                big is not None and big["samples"] >= 500 and big["ratio"] <= 1.05))
    on = next((o for o in rows if o.get("row") == "online" and "observe_ms_median" in o), None)
    if on is None:
        out += [("online, 10^6 observations: memory flat", na, False),
                ("online: observe median <= 1 ms while nothing is suspected", na, False)]
        return out
    mem = on.get("rss_mb") or []
    growth = on.get("rss_growth_mb_after_10pct")
    n = on["observations"]
    out.append((f"online, 10^6 observations: memory flat (grows <= {FLAT_MB:.0f} MB after the first 10 %)",
                f"{n} observations: RSS {mem[0][1]:.0f} -> {mem[-1][1]:.0f} MB" if mem else f"{n} observations",
                n >= 10**6 and growth is not None and growth <= FLAT_MB))
    med = on["observe_ms_median"]
    quiet = on.get("normal_observations")
    out.append(("online: observe median <= 1 ms while nothing is suspected",
                f"{med:.3f} ms wall" + ("" if quiet is None else f" over the {quiet} observations in the normal state")
                + (f" ({on['observe_cpu_ms_median']:.3f} ms CPU)" if "observe_cpu_ms_median" in on else ""),
                med <= 1.0))
    return out


def section(res: dict) -> str:
    """Markdown of the scale bench JSON: its rows, then each target of the issue with its measured value."""
    mach = res.get("machine") or {}
    where = ", ".join(f"{k} {mach[k]}" for k in ("cpu", "cpus", "load_average") if k in mach)
    lines = ["## Scale", "", f"Command: `{res['config']['command']}` (one process per row, one torch thread; "
             f"timings on a shared CPU{': ' + where if where else ''}).", "",
             "| row | samples / observations | cameras x features | seconds | "
             "s per sample (CPU s per sample) | peak RSS MB | ratio to floor |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["rows"]:
        if r.get("row") in ("learn", "big_cell") and "seconds" in r:
            cpu = 1e3 * (r.get("cpu_seconds_per_sample") or float("nan"))
            lines.append(f"| {r['row']} | {r['samples']} | {r['cameras']} x {r['features']} | {r['seconds']:.1f} | "
                         f"{1e3 * r['seconds_per_sample']:.1f} ms ({cpu:.1f} ms) | "
                         f"{r['peak_rss_mb']:.0f} | {r['ratio']:.3f} |")
        elif r.get("row") == "online" and "observe_ms_median" in r:
            asked = r.get("requested", r["observations"])
            n = f"{r['observations']}" + (f" (of {asked} asked)" if asked != r["observations"] else "")
            lines.append(f"| online | {n} | 2 x 12 | observe median {r['observe_ms_median']:.3f} ms, "
                         f"p99 {r['observe_ms_p99']:.3f} ms | | RSS {r['rss_mb'][0][1]:.0f} -> {r['rss_mb'][-1][1]:.0f}"
                         " | |")
        else:
            lines.append(f"| {r.get('row')} | failed: {r.get('error', '')} | | | | | |")
    per_fit = [f"T = {r['samples']}: {r['outlier_rounds']} ({r['outliers_excluded']} of "
               f"{r['observed_coordinates'] // 2} observations excluded"
               + (f"; {r['warm_refits']} refit warm" if r.get("warm_refits") is not None else "") + ")"
               for r in res["rows"]
               if r.get("row") in ("learn", "big_cell") and r.get("outlier_rounds") is not None]
    if per_fit:
        lines += ["", "Outlier rounds (a refit is warm, stage c from the previous round's model, unless that does "
                  "not explain the data; JSONs before the warm refits refit the whole learner): "
                  + "; ".join(per_fit) + "."]
    iters = [f"T = {r['samples']}: " + ", ".join(f"{st['stage'].split(' ')[0]} {st['iterations']}"
                                                 for st in r["fits"][0]["stages"] if st.get("iterations") is not None)
             for r in res["rows"] if r.get("row") in ("learn", "big_cell") and r.get("fits")]
    if iters:
        lines += ["", "LM iterations of each stage of the screening fit (round 0): " + "; ".join(iters) + "."]
    claim = res["summary"].get("time_claim")
    lines += ["", "Learning-time targets judged on "
              + (f"{CLAIMS[claim]}, the figure the JSON names as the claim (`summary.time_claim`)"
                 if claim in CLAIMS else "wall seconds (the JSON names no claim)") + "."]
    lines += ["", "Against the targets of issue 19 (misses in bold):", "", "| target | measured | met |",
              "| --- | --- | --- |"]
    for what, measured, ok in targets(res):
        lines.append(f"| {what} | {measured} | {'yes' if ok else '**no**'} |")
    lines.append("")
    return "\n".join(lines)


def _row_key(r: dict) -> tuple:
    return (r.get("row"), r.get("samples", r.get("observations")))


def _produces(cfg: dict, r: dict) -> bool:
    """Would the bench command of config ``cfg`` write row ``r``? (kind and size)."""
    kind, size = _row_key(r)
    if kind == "learn":
        return size in cfg.get("samples", [])
    if kind == "big_cell":
        return cfg.get("big_samples") == size
    return kind == "online" and bool(cfg.get("observations"))


def _parts_of(p: dict) -> tuple[list[dict], list[tuple[int, dict]]]:
    """A bench JSON -> (the configs of its commands, [(command index, row)] in its row order): a merged JSON's
    rows go back to the part that wrote them (the row's ``command``, else the last part that writes a row of its
    kind and size: the merge's rule)."""
    cfg = p["config"]
    subs = cfg.get("parts")
    if not subs:
        return [cfg], [(0, {**r, "command": r.get("command", cfg["command"])}) for r in p["rows"]]
    out = []
    for r in p["rows"]:
        i = next((k for k in reversed(range(len(subs))) if r.get("command") == subs[k]["command"]), None)
        if i is None:
            i = next((k for k in reversed(range(len(subs))) if _produces(subs[k], r)), len(subs) - 1)
        out.append((i, {**r, "command": subs[i]["command"]}))
    return list(subs), out


def merge(paths: list[str], results: list[dict] | None = None) -> dict:
    """Bench JSONs of separate commands (e.g. the learn rows and the online row run side by side; a merged JSON
    counts as its parts) and ``results`` (bench results in memory, after the files) -> one result: their rows in
    order, where two parts have the same row (kind and size) the later part's, in the earlier one's place; the
    summary over the rows kept; each row's ``command``; ``config["command"]`` the commands whose rows are kept,
    ``config["parts"]`` every part's config (``rows_kept``: how many of its rows are kept), ``config["replaced"]``
    the rows a later part replaced (indices into ``parts``); the claim (``time_claim``) of the last part that
    names one."""
    loaded = []
    for path in paths:
        with open(path) as f:
            loaded.append(json.load(f))
    whole = loaded + list(results or [])
    parts: list[dict] = []
    kept: dict = {}
    replaced = []
    for p in whole:
        subs, rows_p = _parts_of(p)
        base = len(parts)
        parts += subs
        for k, r in rows_p:
            key = _row_key(r)
            if key in kept:
                replaced.append({"row": key[0], "size": key[1], "part": kept[key][0], "by_part": base + k})
            kept[key] = (base + k, r)
    rows = [r for _, r in kept.values()]
    used = sorted({i for i, _ in kept.values()})
    cfgs = [parts[i] for i in used]
    claim = next((c["claim"] for c in reversed([p["config"] for p in whole]) if c.get("claim")), None)
    every = [{**{k: v for k, v in c.items() if k not in ("parts", "replaced", "rows_kept")},
              "rows_kept": sum(1 for i, _ in kept.values() if i == k)} for k, c in enumerate(parts)]
    config = {**cfgs[-1], "command": "; ".join(c["command"] for c in cfgs), "parts": every,
              "samples": sorted({T for c in cfgs for T in c.get("samples", [])}),
              "big_samples": max(c.get("big_samples", 0) for c in cfgs),
              "observations": max(c.get("observations", 0) for c in cfgs), "replaced": replaced, "claim": claim}
    return {"summary": _summary(rows, claim), "rows": rows, "machine": whole[-1]["machine"],
            "machines": [p["machine"] for p in whole], "config": config,
            "complete": all(p.get("complete", True) for p in whole)}


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, nargs="*", default=list(SAMPLES))
    p.add_argument("--big-samples", type=int, default=500)
    p.add_argument("--observations", type=int, default=10**6)
    p.add_argument("--online-seconds", type=float, default=0.0,
                   help="stop the online row after this wall time (0: feed all --observations)")
    p.add_argument("--out", default=None)
    p.add_argument("--md", default=None, help="also the markdown section (``section``) here")
    p.add_argument("--render", default=None, help="only re-render --md from this JSON")
    p.add_argument("--merge", nargs="+", default=None,
                   help="join these bench JSONs (rows run by separate commands; a row in two: the later file's) "
                   "into --out, and --md; with --run also the rows this command runs, last")
    p.add_argument("--run", action="store_true",
                   help="with --merge: run the rows asked first (one command: e.g. the learn rows joined into "
                   "docs/scale.json with --merge docs/scale.json --out docs/scale.json)")
    p.add_argument("--claim", choices=sorted(CLAIMS), default=CLAIM,
                   help="the learning-time figure the 60 s and 1.5x targets judge (default %(default)s)")
    a = p.parse_args(argv)
    progress_to_stderr(log)
    argv_ = sys.argv[1:] if argv is None else list(argv)
    if a.render:
        with open(a.render) as f:
            res = json.load(f)
    elif a.merge and not a.run:
        res = merge(a.merge)
    else:
        # the command that wrote the rows (without the merge's own options: it names what ran)
        own, skip = [], False
        for x in argv_:
            if x in ("--merge", "--out", "--md"):
                skip = True
                continue
            if skip and not x.startswith("--"):
                continue
            skip = False
            if x != "--run":
                own.append(x)
        cmd = "python -m durablevs.experiments.scale_bench " + " ".join(own)
        progress = None if a.merge else a.out
        res = to_jsonable(scale_bench(a.samples, a.big_samples, a.observations, command=cmd, out=progress,
                                      online_seconds=a.online_seconds, claim=a.claim))
        if a.merge:
            res = merge(a.merge, [res])
            res["config"]["merge_command"] = "python -m durablevs.experiments.scale_bench " + " ".join(argv_)
    if a.out and not a.render:
        write_json_atomic(a.out, res)
    if a.md:
        atomic_write(a.md, lambda f: f.write(section(res)), "w", ".md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
