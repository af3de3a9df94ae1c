"""What a sample design could do at best on the active-eval cells: the samples needed when the design is
chosen with the model known in advance (issue 19, the limit of the active-collection target).

``python -m durablevs.experiments.active_bound [--robots ur5 iiwa7 random6] [--cells 20]
[--out docs/active_bound.json]``.

Per cell (the cells, held-out set, floor and random sequence of ``experiments.active_eval.run_cell``): the
"known" model is the one learned from the cell's 50 random samples (held-out ratio ~1.02); its Jacobians and
the cell's true visibility give, for each T, a T-sample design over ``POOL`` draws of the home box that the
cameras see, optimized as a whole (the design of T - 1 and the best next sample, then exchange sweeps of
``learning.suggest.greedy_select`` picks; T_MIN - 1 random draws to begin with), on the expected-error
criterion over ``DRAWS`` seen draws of the box, the learner's marker and intrinsics priors in the
information (``learning.accuracy.prior_information``). The T samples are rendered
with 0.4 px noise, learned, and measured on the held-out set as the active curve is; needed = the first T
(from ``T_MIN`` up) whose measured ratio <= 1.1. No collection method can know the model before it has
samples: this bounds what the design can do, it is not a method.
"""

from __future__ import annotations

import json
import logging
import sys
import time

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.active_eval import TARGET, learned_point, needed, region_of, seen
from durablevs.experiments.common import machine_info, progress_to_stderr
from durablevs.experiments.zoo_eval import NOISE, TEST_SAMPLES, zoo_cell
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.dataset import Dataset
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.accuracy import (
    covariance_from_information,
    pixel_jacobians,
    prior_information,
    state_from_model,
)
from durablevs.learning.learn import learn
from durablevs.learning.suggest import CHUNK, greedy_select

log = logging.getLogger(__name__)

POOL = 400
DRAWS = 200
T_MIN = 6
T_MAX = 14
SIGMA = NOISE
SWEEPS = 6


def run_cell(robot: str, seed: int) -> dict:
    """One cell: the optimized design's measured ratio for T = T_MIN, ... until it is <= TARGET (or T_MAX)."""
    t0 = time.perf_counter()
    cell = zoo_cell(robot, 2, seed)
    te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE)
    floor = float(error_stats(te.extra["true_pixels"], te.pixels)["mean"])
    seq = cell.dataset(50, 1000 + seed, NOISE)
    model = learn(seq, seed=seed).model
    st = state_from_model(model)
    region = region_of(cell)
    sel = lambda q: np.array([seen(cell, x) for x in q], bool)  # noqa: E731  # the cell's cameras see it
    qw = region.draw(model, st, 4 * DRAWS, np.random.default_rng(1))
    qw = qw[sel(qw)][:DRAWS]
    qc = region.draw(model, st, 4 * POOL, np.random.default_rng(2))
    qc = qc[sel(qc)][:POOL]

    def jac(q: np.ndarray) -> np.ndarray:  # (N, c m 2, p), the rows the cell does not show zero
        J = np.concatenate([pixel_jacobians(st.P, q[s:s + CHUNK]) for s in range(0, len(q), CHUNK)])
        vis = np.isfinite(cell.render(q)[..., 0])
        return (J * vis[..., None, None]).reshape(len(q), -1, J.shape[-1])

    Jw = jac(qw).reshape(-1, st.H.shape[0])
    M = Jw.T @ Jw
    Hp = prior_information(st.P, model.image_size)
    Jc = jac(qc)
    Hc = np.einsum("nrp,nrq->npq", Jc, Jc)  # (N, p, p) each candidate's information

    def cov(idx) -> np.ndarray:
        return covariance_from_information(Hp + Hc[list(idx)].sum(0), st.mask, SIGMA)

    def design(idx: list) -> list:
        """Exchange sweeps from the pool indices idx (each sample in turn replaced by the candidate that adds
        most to the others, ``greedy_select``) until a sweep changes nothing (at most ``SWEEPS``)."""
        T = len(idx)
        best = float(np.trace(cov(idx) @ M))
        for _ in range(SWEEPS):
            changed = False
            for i in range(T):
                rest = idx[:i] + idx[i + 1:]
                j = greedy_select(cov(rest), M, Jc, SIGMA**2, 1)[0][0]
                if j in rest:
                    continue
                new = rest[:i] + [j] + rest[i:]
                v = float(np.trace(cov(new) @ M))
                if v < best * (1.0 - 1e-9):
                    idx, best, changed = new, v, True
            if not changed:
                break
        return idx

    rng = np.random.default_rng(5000 + seed)
    curve: list = []
    idx: list = list(np.random.default_rng(seed).choice(len(qc), T_MIN - 1, replace=False))
    for T in range(T_MIN, T_MAX + 1):
        idx = design(idx + [greedy_select(cov(idx), M, Jc, SIGMA**2, 1)[0][0]])  # the last design and one more
        q = qc[idx]
        ds = Dataset(q, cell.render(q, NOISE, rng), seq.image_size, seq.intrinsics, np.diff(q, axis=0), {},
                     seq.joint_types)
        curve.append(learned_point(ds, te, floor, T, seed))
        if curve[-1]["ratio"] <= TARGET:
            break
    return {"robot": robot, "seed": seed, "floor": floor, "known_model_samples": 50, "bound": curve,
            "needed_bound": needed(curve, T_MAX), "seconds": time.perf_counter() - t0}


def run(robots=("ur5", "iiwa7", "random6"), cells: int = 20, partial: str | None = None) -> dict:
    """The whole bound as one JSON-ready dict; partial: a JSON file rewritten with the rows done so far."""
    rows = []
    for s in range(cells):
        for rb in robots:
            torch.set_num_threads(1)
            rows.append(run_cell(rb, s))
            if partial:
                write_json_atomic(partial, to_jsonable({"rows": rows}))
            log.info(f"{rb} cell {s}: needed with the design known in advance {rows[-1]['needed_bound']} "
                     f"({rows[-1]['seconds']:.0f} s)")
    summ = []
    for rb in robots:
        nb = [r["needed_bound"] for r in rows if r["robot"] == rb]
        summ.append({"robot": rb, "cells": len(nb), "needed_bound_median": float(np.median(nb)),
                     "censored": int(sum(x > T_MAX for x in nb))})
    return {"summary": {"robots": summ, "target_ratio": TARGET},
            "rows": rows,
            "config": {"robots": list(robots), "cells": cells, "pool": POOL, "workspace_draws": DRAWS,
                       "t_min": T_MIN, "t_max": T_MAX, "noise_px": NOISE, "test_samples": TEST_SAMPLES,
                       "known_model": "learned from the cell's 50 random samples (active_eval's sequence)",
                       "design": "exchange-optimized over the pool (expected-error criterion, true visibility, "
                                 "priors)",
                       "command": "python -m durablevs.experiments.active_bound --robots "
                                  f"{' '.join(robots)} --cells {cells}"},
            "machine": machine_info()}


def reference(active: dict, source: str = "") -> dict:
    """The medians of a ``dvs active-eval`` JSON the bound is set against: {"source", "robots": {robot:
    {"needed_random_median", "needed_active_median"}}}."""
    return {"source": source,
            "robots": {s["robot"]: {k: s[k] for k in ("needed_random_median", "needed_active_median")}
                       for s in active["summary"]["robots"] if s.get("active_cells")}}


def section(res: dict, active: dict | None = None) -> str:
    """The markdown section of docs/active_bound.md from the JSON of ``run``, with the random and active
    medians of the same cells from its ``reference`` (``--active``) or from ``active`` (a JSON of
    ``dvs active-eval``)."""
    cfg = res["config"]
    need = dict(res.get("reference", {}).get("robots", {}))  # stored by --active with --out
    if active:
        need.update(reference(active)["robots"])
    lines = ["## Active collection: the bound of a design chosen with the model known", "",
             f"Command: `{cfg['command']}` (the cells, held-out sets and floors of `dvs active-eval`; the model "
             "learned from 50 random samples stands in for the unknown one; for each T a T-sample design over "
             f"{cfg['pool']} seen draws of the home box optimized as a whole, expected-error criterion with the "
             "true visibility and the learner's priors; the samples rendered with 0.4 px noise, learned and "
             f"measured as the active curve is; needed = the first T >= {cfg['t_min']} at <= "
             f"{res['summary']['target_ratio']}x the floor). No method can know the model before its samples: "
             "the row says what the design alone can do.", "",
             "| robot | cells | known-model design (median) | active (median) | random (median) | known / random | "
             "active / random | 0.6 x random |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for s in res["summary"]["robots"]:
        a = need.get(s["robot"])
        if a:
            r = a["needed_random_median"]
            lines.append(f"| {s['robot']} | {s['cells']} | {s['needed_bound_median']:g} | "
                         f"{a['needed_active_median']:g} | {r:g} | {s['needed_bound_median'] / r:.2f} | "
                         f"{a['needed_active_median'] / r:.2f} | {0.6 * r:.1f} |")
        else:
            lines.append(f"| {s['robot']} | {s['cells']} | {s['needed_bound_median']:g} | | | | | |")
    lines.append("")
    return "\n".join(lines)


def add_arguments(p) -> None:
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--out", default=None, help="JSON results (written atomically)")
    p.add_argument("--md", default=None, help="also render the markdown section here")
    p.add_argument("--active", default=None, help="the JSON of dvs active-eval whose random and active medians the "
                   "bound is set against (stored in --out)")
    p.add_argument("--render", default=None, help="re-render --out / --md from this JSON of a run instead of running")


def execute(a) -> int:
    if a.cells < 1:
        raise DVSError(f"--cells must be >= 1, found {a.cells}")
    if a.render:
        with open(a.render) as f:
            res = json.load(f)
    else:
        res = to_jsonable(run(a.robots, a.cells, a.out + ".partial" if a.out else None))
        if a.out:
            write_json_atomic(a.out, res)
    if a.active:  # the random and active medians to set the bound against, kept in the JSON
        with open(a.active) as f:
            res["reference"] = reference(json.load(f), a.active)
        if a.out:
            write_json_atomic(a.out, res)
    if a.md:
        text = section(res)
        atomic_write(a.md, lambda f: f.write(text), "w", ".md")
    if not a.out and not a.md:
        print(res["summary"])
    return 0


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    progress_to_stderr(log)
    return execute(a)


if __name__ == "__main__":
    sys.exit(main())
