"""dvs bench | reproduce table1 | table2 | learning | results | zoo-eval.

    dvs bench [--json] [--repeats N] [--quick] [--skip ROWS] [--out DIR]
    dvs reproduce table1 [--quick] [--json] [--out DIR] [--sim] [--cells S] [--sizes 50 75 100] [--envs ...]
    dvs reproduce table2 [--quick] [--json] [--out DIR] [--repeats N]      (the same as dvs bench)
    dvs reproduce learning [--quick] [--json] [--out DIR]
    dvs reproduce results [--quick] [--sim] [--out docs] [--parts table1,table2,...]
    dvs zoo-eval [--families ...] [--cameras 2 3] [--cells 20] [--samples 50] [--jobs 2] [--json] [--out FILE]

Progress goes to stderr; ``--json`` prints one JSON object on stdout; ``--out DIR`` also writes
``<name>.json`` and ``<name>.md`` (and figures) there.
"""

from __future__ import annotations

import logging
import os

from durablevs.cli.common import check_out_dir, prepare_out_dir
from durablevs.core.errors import DVSError
from durablevs.experiments.choices import ZOO_FAMILIES

log = logging.getLogger(__name__)

QUICK = {  # the --quick variants: each takes under 2 minutes of CPU (one thread)
    "table1": {"cells": 1, "sizes": [50]},
    "table2": {"repeats": 20, "learn_repeats": 1, "lbfgs_learn_repeats": 1},
    "learning": {"cells": 2, "samples": [50], "robots": ["ur5", "xarm6"], "cameras": [2]},
}
FULL = {
    "table1": {"cells": 5, "sizes": [50, 75, 100]},
    "table2": {"repeats": 100, "learn_repeats": 3, "lbfgs_learn_repeats": 1},
    "learning": {"cells": 5, "samples": [50, 20], "robots": ["ur5", "xarm6", "iiwa7"], "cameras": [2, 3]},
}


def _emit(a, obj: dict, md: str) -> None:
    """The command's answer on stdout: ``obj`` as JSON with ``--json``, else the markdown."""
    from durablevs.cli.common import emit_json
    from durablevs.io.jsonable import to_jsonable

    if a.json:
        emit_json(to_jsonable(obj))
    else:
        print(md)


def _write(out: str | None, name: str, obj: dict, md: str) -> None:
    if out is None:
        return
    from durablevs.io.atomic import write_json_atomic
    from durablevs.io.jsonable import to_jsonable

    write_json_atomic(os.path.join(out, f"{name}.json"), to_jsonable(obj))
    with open(os.path.join(out, f"{name}.md"), "w") as f:
        f.write(md + "\n")


def _one_thread() -> None:
    """The timings and tables are measured on one torch thread, whatever DVS_THREADS says."""
    import torch

    torch.set_num_threads(1)


def _positive(flag: str, v) -> None:
    if v is not None and v < 1:
        raise DVSError(f"{flag} must be >= 1, found {v}")


def register(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="the speed table (paper Table II): every query and its reference, timed",
        description="Time each Table II query one at a time (median after warm-up) on a 6-DoF robot "
        "with 12 features in 2 cameras, and the reference implementations (autograd, "
        "L-BFGS) in the same run.",
    )
    _bench_args(p)
    p.add_argument("--scale", action="store_true", help="the scale rows instead (issue 19: learning at 10^3-10^4 "
                   "samples, 8 cameras x 100 features, 10^6 online observations); see experiments/scale_bench.py")
    p.add_argument("--observations", type=int, default=10**6, help="with --scale: online observations")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser(
        "zoo-eval",
        help="learning, shuffled-joint and inference checks on the independent zoo generator (issue 15)",
        description="For each family x camera count x cell: learn on 50 samples (0.4 px), test error / noise "
        "floor on 100 held-out ones, inference with no guess on targets from the training distribution, "
        "targets moved to another IK branch; shuffled-joint datasets per family; `dvs learn` timed on a few "
        "cells. Progress on stderr.",
    )
    _zoo_args(p)
    p.set_defaults(func=cmd_zoo_eval)

    p = sub.add_parser("reproduce", help="the paper's tables and figures, regenerated")
    rs = p.add_subparsers(dest="what", metavar="WHAT", parser_class=type(p))
    rs.required = True

    q = rs.add_parser("table1", help="data efficiency: test error vs training samples, DVS vs ablations vs NNs")
    q.add_argument(
        "--quick", action="store_true", help=f"{QUICK['table1']['cells']} cell, sizes {QUICK['table1']['sizes']}"
    )
    q.add_argument("--sim", action="store_true", help="also the PyBullet cells (rendered images + ArUco detection)")
    q.add_argument("--cells", type=int, help=f"cells (seeds) per environment (default {FULL['table1']['cells']})")
    q.add_argument("--sizes", type=int, nargs="+", help="training sizes (default 50 75 100)")
    q.add_argument(
        "--envs", nargs="+", help="environments (default the synthetic UR5 and xArm6, + PyBullet with --sim)"
    )
    q.add_argument("--methods", help="comma-separated subset of nn1,nn2,nn3,nn4,nofull,onlyfull,dvs,true")
    q.add_argument("--json", action="store_true")
    q.add_argument("--out", help="folder for table1.json, table1.md and the figure")
    q.set_defaults(func=cmd_table1)

    q = rs.add_parser("table2", help="the speed table (same as dvs bench)")
    _bench_args(q)
    q.set_defaults(func=cmd_bench)

    q = rs.add_parser("learning", help="learned-model test error / noise floor over many synthetic cells")
    q.add_argument("--quick", action="store_true")
    q.add_argument("--cells", type=int)
    q.add_argument("--json", action="store_true")
    q.add_argument("--out")
    q.set_defaults(func=cmd_learning)

    q = rs.add_parser("results", help="run everything and write the results page (docs/results.md + figures)")
    q.add_argument("--quick", action="store_true", help="the quick variant of every part (minutes)")
    q.add_argument("--sim", action="store_true", help="include the PyBullet cells in Table I")
    q.add_argument("--out", default="docs", help="folder of results.md (figures in OUT/figures; default docs)")
    q.add_argument(
        "--parts",
        default=None,
        help="comma-separated parts to (re)run (default: table1,table2,learning,online,servo; with --quick "
        "all but learning); the others are read back from OUT/results.json when there",
    )
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=cmd_results)


def _bench_args(p) -> None:
    p.add_argument("--repeats", type=int, help=f"timed calls per query (default {FULL['table2']['repeats']})")
    p.add_argument("--learn-repeats", type=int, help="timed learning runs (default 3; L-BFGS reference: 1)")
    p.add_argument("--quick", action="store_true", help="20 repeats, one learning run each")
    p.add_argument("--skip", default="", help="comma-separated rows to skip (row keys, 'learn', 'infer', 'startup')")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", help="folder for bench.json and bench.md")


def _zoo_args(p) -> None:
    p.add_argument("--families", nargs="+", default=list(ZOO_FAMILIES),
                   help="zoo families (default: %(default)s; also random3..random7)")
    p.add_argument("--cameras", type=int, nargs="+", default=[2, 3])
    p.add_argument("--cells", type=int, default=20, help="cells per family and camera count")
    p.add_argument("--samples", type=int, default=50, help="training samples per cell")
    p.add_argument("--shuffled", type=int, default=20, help="shuffled-joint datasets per family")
    p.add_argument("--targets", type=int, default=20, help="inference targets per cell")
    p.add_argument("--branch-targets", type=int, default=10, help="targets moved to another IK branch per cell")
    p.add_argument("--cli-cells", type=int, default=2, help="cells (and shuffled sets) per family run through "
                   "`dvs learn` in a subprocess")
    p.add_argument("--markers", type=int, default=3, help="markers per cell, 1-6")
    p.add_argument("--layout", default="fanned", choices=["fanned", "cube", "mixed"],
                   help="marker mount (mixed: cube on odd cell seeds)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--json", action="store_true", help="the summaries as one JSON object on stdout")
    p.add_argument("--out", help="also write the whole result, rows included, to this JSON file (atomically)")


def cmd_zoo_eval(a) -> int:
    from durablevs.experiments.zoo_eval import run_from_args

    if a.out:
        check_out_dir(a.out, "--out")
    return run_from_args(a)


def cmd_bench(a) -> int:
    if getattr(a, "scale", False):
        from durablevs.cli.active import cmd_bench_scale

        return cmd_bench_scale(a)
    from durablevs.experiments.bench import bench, bench_markdown
    from durablevs.experiments.paper import TABLE2

    _one_thread()
    out = prepare_out_dir(a.out)
    cfg = dict(QUICK["table2"] if a.quick else FULL["table2"])
    _positive("--repeats", a.repeats)
    _positive("--learn-repeats", a.learn_repeats)
    if a.repeats:
        cfg["repeats"] = a.repeats
    if a.learn_repeats:
        cfg["learn_repeats"] = a.learn_repeats
    skip = tuple(s.strip() for s in a.skip.split(",") if s.strip())
    bad = [s for s in skip if s not in TABLE2 and s not in ("learn", "infer", "startup")]
    if bad:
        raise DVSError(f"--skip: unknown row(s) {bad}; expected some of {', '.join(TABLE2)}, learn, infer, startup")
    b = bench(
        cfg["repeats"],
        learn_repeats=cfg["learn_repeats"],
        lbfgs_learn_repeats=cfg["lbfgs_learn_repeats"],
        seed=a.seed,
        skip=skip,
    )
    md = bench_markdown(b)
    _write(out, "bench", b, md)
    _emit(a, b, md)
    return 0


def cmd_table1(a) -> int:
    from durablevs.experiments.table1 import (
        METHODS_T1,
        checks_markdown,
        plot_table1,
        pybullet_available,
        table1,
        table1_markdown,
    )

    _one_thread()
    out = prepare_out_dir(a.out)
    cfg = dict(QUICK["table1"] if a.quick else FULL["table1"])
    _positive("--cells", a.cells)
    if a.cells:
        cfg["cells"] = a.cells
    if a.sizes:
        for s in a.sizes:
            if s < 3:
                raise DVSError(f"--sizes must be >= 3 samples, found {s}")
        cfg["sizes"] = a.sizes
    envs = a.envs or ["ur5-synthetic", "xarm6-synthetic"]
    if a.sim and not a.envs:
        if not pybullet_available():
            raise DVSError("--sim needs PyBullet (pip install durablevs[sim])")
        envs += ["ur5-pybullet", "xarm6-pybullet"]
    methods = METHODS_T1 if not a.methods else tuple(m.strip().lower() for m in a.methods.split(",") if m.strip())
    t = table1(envs, cfg["sizes"], cfg["cells"], methods)
    md = table1_markdown(t) + "\n\n" + checks_markdown(t["checks"])
    _write(out, "table1", t, md)
    if out is not None:
        plot_table1(t, os.path.join(out, "table1_error_vs_samples.png"))
    _emit(a, t, md + f"\n\n({t['seconds']:.0f} s)")
    return 0


def cmd_learning(a) -> int:
    from durablevs.experiments.learning_eval import learning, learning_markdown

    _one_thread()
    out = prepare_out_dir(a.out)
    cfg = dict(QUICK["learning"] if a.quick else FULL["learning"])
    _positive("--cells", a.cells)
    if a.cells:
        cfg["cells"] = a.cells
    r = learning(**cfg)
    md = learning_markdown(r)
    _write(out, "learning", r, md)
    _emit(a, r, md)
    return 0


def cmd_results(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.experiments.report import PARTS, results_page
    from durablevs.io.jsonable import to_jsonable

    _one_thread()
    default = "table1,table2,online,servo" if a.quick else ",".join(PARTS)
    parts = [s.strip() for s in (a.parts if a.parts is not None else default).split(",") if s.strip()]
    bad = [s for s in parts if s not in PARTS]
    if bad:
        raise DVSError(f"--parts: unknown part(s) {bad}; expected some of {', '.join(PARTS)}")
    out = prepare_out_dir(a.out)
    res = results_page(out, quick=a.quick, sim=a.sim, parts=parts, quick_cfg=QUICK, full_cfg=FULL)
    if a.json:
        emit_json(to_jsonable({"page": res["page"], "seconds": res["seconds"]}))
    else:
        print(f"wrote {res['page']} ({', '.join(f'{k} {v:.0f} s' for k, v in res['seconds'].items())})")
    return 0
