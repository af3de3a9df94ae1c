"""Do two versions of the learner learn the same models? (The check behind a change that must not change
results, e.g. the chunked normal equations of issue 19.)

``python src/durablevs/experiments/scale_equivalence.py --learn OUT.npz`` learns a few ordinary zoo cells (ur5,
iiwa7, planar, scara; 2-3 cameras; 50 samples at 0.4 px; one with lens distortion, one with 4 wrong detections
of 40 px) with whatever ``durablevs`` is on the path (run it with PYTHONPATH at each version's src) and saves the
learned parameters, outlier masks, lens models and predicted pixel std. ``--compare A.npz B.npz --out J.json``
writes the largest relative parameter difference per cell (|a - b|_max / |a|_max) and whether the lens models
and outlier masks agree.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import durablevs
from durablevs.io.atomic import write_json_atomic
from durablevs.learning.learn import learn
from durablevs.sim.zoo import make_distorted_zoo_cell, make_zoo_cell

CELLS = [("ur5", 2, 0), ("ur5", 3, 1), ("iiwa7", 2, 0), ("iiwa7", 3, 2), ("planar", 2, 0), ("scara", 3, 0),
         ("dist-ur5", 2, 0), ("outl-iiwa7", 2, 1)]
FIELDS = ("T_world_base", "dh", "p_ee", "K", "T_cam_world", "dist")


def learn_cells(path: str) -> None:
    import torch

    torch.set_num_threads(1)
    arrays, meta = {}, {"durablevs": durablevs.__file__}
    for robot, c, s in CELLS:
        name = f"{robot}-{c}-{s}"
        base = robot.split("-")[-1]
        cell = make_distorted_zoo_cell(base, c, s) if robot.startswith("dist-") else make_zoo_cell(base, c, s)
        ds = cell.dataset(50, 1000 + s, 0.4)
        if robot.startswith("outl-"):  # 4 detections moved by 40 px
            px = ds.pixels.copy()
            seen = np.argwhere(np.isfinite(px).all(-1))
            for t, k, j in seen[np.random.default_rng(5).choice(len(seen), 4, replace=False)]:
                px[t, k, j] += 40.0
            ds.pixels = px
        res = learn(ds, seed=0)
        P = res.model.params()
        for f in FIELDS:
            if getattr(P, f) is not None:
                arrays[f"{name}/{f}"] = np.asarray(getattr(P, f))
        arrays[f"{name}/outliers"] = np.asarray(res.outliers)
        meta[name] = {"dist_models": P.dist_models, "joint_types": P.joint_types,
                      "prediction_std_px": res.model.meta["prediction_std_px"]["overall"]}
    np.savez(path, meta=json.dumps(meta), **arrays)


def compare(a_path: str, b_path: str) -> dict:
    a, b = np.load(a_path), np.load(b_path)
    ma, mb = json.loads(str(a["meta"])), json.loads(str(b["meta"]))
    rows = []
    for robot, c, s in CELLS:
        name = f"{robot}-{c}-{s}"
        keys = sorted(k for k in a.files if k.startswith(name + "/") and not k.endswith("/outliers"))
        rel = max(float(np.abs(a[k] - b[k]).max() / max(np.abs(a[k]).max(), 1e-300)) for k in keys)
        rows.append({"cell": name, "max_rel_param_diff": rel,
                     "same_outliers": bool((a[f"{name}/outliers"] == b[f"{name}/outliers"]).all()),
                     "outliers": int(a[f"{name}/outliers"].sum()),
                     "same_lens_models": ma[name]["dist_models"] == mb[name]["dist_models"],
                     "lens_models": ma[name]["dist_models"],
                     "prediction_std_rel_diff": abs(ma[name]["prediction_std_px"] - mb[name]["prediction_std_px"])
                     / ma[name]["prediction_std_px"]})
    return {"rows": rows, "summary": {"max_rel_param_diff": max(r["max_rel_param_diff"] for r in rows),
                                      "all_same_outliers": all(r["same_outliers"] for r in rows),
                                      "all_same_lens_models": all(r["same_lens_models"] for r in rows)},
            "config": {"a": ma["durablevs"], "b": mb["durablevs"], "cells": [list(c) for c in CELLS],
                       "command": "python src/durablevs/experiments/scale_equivalence.py --learn A.npz (PYTHONPATH="
                       "the version before), the same --learn B.npz (after), then --compare A.npz B.npz"}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--learn", default=None, help="learn the cells, save to this .npz")
    p.add_argument("--compare", nargs=2, default=None)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    if a.learn:
        learn_cells(a.learn)
    if a.compare:
        res = compare(*a.compare)
        if a.out:
            write_json_atomic(a.out, res)
        print(json.dumps(res["summary"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
