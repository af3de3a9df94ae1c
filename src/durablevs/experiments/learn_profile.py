"""Learning-time benchmark on zoo cells, with a fingerprint of what was learned, to compare two source trees.

``python -m durablevs.experiments.learn_profile [--cells ur5:2:0,random6:2:0] [--repeats 2] [--profile]``
times ``learning.learn`` (warm process, one torch and one BLAS thread, best of ``repeats`` after one warm-up)
on 50-sample, 0.4 px zoo cells and prints one JSON line per cell: seconds, the held-out ratio (test error /
noise floor on 100 test samples), the distortion models chosen, the outliers excluded and
``meta["predicted"]["ratio"]``.

``--compare OLD_SRC NEW_SRC --rounds 3`` runs this file as a subprocess with ``PYTHONPATH`` set to each tree,
alternately (old, new, old, new, ...), so both see the same machine load, and prints per cell the median
seconds of each tree and whether the fingerprints agree (ratios to 1e-6). The file imports only what every
tree since the zoo generator has (issue 15), so an older checkout can be measured with it too.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see durablevs.cli.main.limit_blas_threads

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from durablevs.core.metrics import error_stats  # noqa: E402
from durablevs.io.atomic import write_json_atomic  # noqa: E402
from durablevs.learning.learn import learn  # noqa: E402
from durablevs.sim.zoo import make_zoo_cell  # noqa: E402

DEFAULT_CELLS = "ur5:2:0,random6:2:0,xarm6:3:1,iiwa7:2:2"


def parse_cells(text: str) -> list[tuple[str, int, int]]:
    """'ur5:2:0,random6:3:1' -> [(family, cameras, seed), ...]."""
    out = []
    for item in text.split(","):
        fam, cams, seed = item.split(":")
        out.append((fam, int(cams), int(seed)))
    return out


def profile_cells(cells: list[tuple[str, int, int]], repeats: int = 2, profile: bool = False) -> list[dict]:
    """Time ``learn`` on each (family, cameras, seed) zoo cell; one dict per cell (see the module docstring)."""
    torch.set_num_threads(1)
    rows = []
    for fam, cams, seed in cells:
        cell = make_zoo_cell(fam, cams, seed)
        tr, te = cell.dataset(50, 1000 + seed, 0.4), cell.dataset(100, 2000 + seed, 0.4)
        learn(tr, seed=seed)  # warm-up
        times = []
        res = None
        for r in range(max(1, repeats)):
            pr = None
            if profile and r == repeats - 1:
                import cProfile

                pr = cProfile.Profile()
                pr.enable()
            t0 = time.perf_counter()
            res = learn(tr, seed=seed)
            times.append(time.perf_counter() - t0)
            if pr is not None:
                import pstats

                pr.disable()
                pstats.Stats(pr, stream=sys.stderr).sort_stats("cumulative").print_stats(40)
        assert res is not None and te.pixels is not None and te.joints is not None
        meta = res.model.meta
        ratio = (error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
                 / error_stats(te.extra["true_pixels"], te.pixels)["mean"])
        rows.append({"cell": f"{fam}:{cams}:{seed}", "seconds": float(min(times)), "ratio": float(ratio),
                     "distortion": (meta.get("distortion") or {}).get("models"),
                     "outliers": (meta.get("outliers") or {}).get("excluded"),
                     "predicted_ratio": (meta.get("predicted") or {}).get("ratio"),
                     "stages": [s["stage"] for s in meta.get("stages", [])]})
    return rows


def compare(old_src: str, new_src: str, cells: str, rounds: int = 3, repeats: int = 2) -> dict:
    """Alternate subprocess runs of this file on two source trees; per cell the median seconds of each and
    whether their fingerprints agree."""
    runs: dict = {"old": [], "new": []}
    for _ in range(rounds):
        for name, src in (("old", old_src), ("new", new_src)):
            env = {**os.environ, "PYTHONPATH": src, "OPENBLAS_NUM_THREADS": "1"}
            out = subprocess.run([sys.executable, os.path.abspath(__file__), "--cells", cells, "--repeats",
                                  str(repeats)], env=env, capture_output=True, text=True, check=True).stdout
            runs[name].append([json.loads(line) for line in out.splitlines() if line.startswith("{")])
    report: dict = {"old_src": old_src, "new_src": new_src, "rounds": rounds, "cells": []}
    for i, row in enumerate(runs["new"][0]):
        o, n = runs["old"][0][i], row
        same = (abs(o["ratio"] - n["ratio"]) < 1e-6 and o["distortion"] == n["distortion"]
                and o["outliers"] == n["outliers"]
                and abs((o["predicted_ratio"] or 0) - (n["predicted_ratio"] or 0)) < 1e-6)
        report["cells"].append({"cell": row["cell"],
                                "old_s": float(np.median([r[i]["seconds"] for r in runs["old"]])),
                                "new_s": float(np.median([r[i]["seconds"] for r in runs["new"]])),
                                "old_ratio": o["ratio"], "new_ratio": n["ratio"],
                                "old_predicted": o["predicted_ratio"], "new_predicted": n["predicted_ratio"],
                                "distortion": n["distortion"], "outliers": n["outliers"], "same": same})
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="learn_profile", description=__doc__.split("\n")[0])
    p.add_argument("--cells", default=DEFAULT_CELLS, help="family:cameras:seed,... (default %(default)s)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--profile", action="store_true", help="cProfile the last repeat (to stderr)")
    p.add_argument("--compare", nargs=2, metavar=("OLD_SRC", "NEW_SRC"))
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", help="write the --compare report here (JSON)")
    a = p.parse_args(argv)
    if a.compare:
        rep = compare(a.compare[0], a.compare[1], a.cells, a.rounds, a.repeats)
        if a.out:
            write_json_atomic(a.out, rep)
        print(json.dumps(rep, indent=1))
        return 0
    for row in profile_cells(parse_cells(a.cells), a.repeats, a.profile):
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
