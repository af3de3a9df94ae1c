"""dvs suggest | active-eval: next-best samples from a model's predicted accuracy, and its evaluation.

    dvs suggest MODEL.json --pool N --k K --out NEXT.npz [--seed S] [--limits LO:HI,...]
                [--home Q1,...,Qn --spread S] [--horizon H] [--json]
    dvs active-eval [--robots ur5 iiwa7 random6] [--cells 20] [--first 0] [--parts predicted active]
                    [--fits both|warm|fresh]
                    [--out docs/active.json] [--md docs/active.md] [--render A.json ...]
"""

from __future__ import annotations

from durablevs.cli.common import check_out_dir
from durablevs.core.errors import DVSError


def register(sub) -> None:
    p = sub.add_parser("suggest", help="the next samples (joints) that most reduce a model's predicted error")
    p.add_argument("model")
    p.add_argument("--pool", type=int, default=500, help="safe candidates to choose from (default 500)")
    p.add_argument("--k", type=int, default=5, help="number of samples to suggest (default 5)")
    p.add_argument("--out", required=True, help="NEXT.npz with 'joints' (K, n)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--limits", default=None,
                   help="joint limits, n pairs LO:HI separated by commas (radians / metres)")
    p.add_argument("--home", default=None, help="with --spread: where the model will be used, n joint values "
                   "separated by commas; candidates and the criterion's workspace are then uniform in home +- "
                   "spread (default: around the training joints)")
    p.add_argument("--spread", default=None, help="with --home: half-width, one value or n separated by commas")
    p.add_argument("--horizon", type=int, default=1, help="plan the next max(K, H) samples together (greedy, then "
                   "exchange) and suggest the K most valuable of them (default 1: greedy picks)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_suggest)

    p = sub.add_parser("active-eval", help="predicted vs measured held-out error; active vs random collection")
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--first", type=int, default=0, help="first cell seed")
    p.add_argument("--parts", nargs="+", default=["predicted", "active"], choices=["predicted", "active"],
                   help="predicted: predicted vs measured error at 20 and 50 samples; active: samples to 1.1x the "
                   "floor, random vs active (default both)")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--fits", default="both", choices=["both", "warm", "fresh"], help="how an active round after "
                   "the first learns: both (warm from the previous round's model and afresh, the better fit kept), "
                   "warm (afresh when the warm fit does not explain the data), fresh (default both)")
    p.add_argument("--out", default=None, help="JSON results (written atomically; rows so far in OUT.partial)")
    p.add_argument("--md", default=None, help="also render the markdown section (and its PNG figure) here")
    p.add_argument("--render", nargs="+", default=None, help="re-render --out / --md from these JSONs (a run's "
                   "output or an interrupted run's .partial file; several: their rows joined per cell)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_active_eval)


def parse_limits(text: str | None, n: int):
    """'lo:hi,lo:hi,...' (n pairs) -> (n, 2) array, None for None; DVSError naming --limits otherwise."""
    import numpy as np

    if text is None:
        return None
    try:
        pairs = [tuple(float(v) for v in part.split(":")) for part in text.split(",")]
    except ValueError:
        raise DVSError(f"--limits must be {n} pairs LO:HI separated by commas, found {text!r}") from None
    if len(pairs) != n or any(len(pr) != 2 or pr[0] > pr[1] for pr in pairs):
        raise DVSError(f"--limits must be {n} pairs LO:HI (LO <= HI) separated by commas, found {text!r}")
    return np.array(pairs)


def parse_region(home: str | None, spread: str | None, n: int, limits):
    """--home / --spread -> learning.suggest.Region (None when neither is given); DVSError naming the flag."""
    if home is None and spread is None:
        return None
    if home is None or spread is None:
        raise DVSError("--home and --spread go together")
    import numpy as np

    from durablevs.learning.suggest import Region

    try:
        h = np.array([float(v) for v in home.split(",")])
        s = np.array([float(v) for v in spread.split(",")])
    except ValueError:
        raise DVSError(f"--home and --spread must be numbers separated by commas, found {home!r}, {spread!r}") \
            from None
    if h.shape != (n,) or s.shape not in ((1,), (n,)) or (s < 0).any():
        raise DVSError(f"--home must be {n} values and --spread 1 or {n} values >= 0, found {len(h)} and {len(s)}")
    return Region(h, s, limits)


def cmd_suggest(a) -> int:
    if a.pool < 1 or a.k < 1 or a.horizon < 1:
        raise DVSError(f"--pool, --k and --horizon must be >= 1, found {a.pool}, {a.k} and {a.horizon}")
    check_out_dir(a.out)
    from durablevs.cli.common import emit_json
    from durablevs.io.dataset import save_npz
    from durablevs.io.model_file import load_model
    from durablevs.learning.suggest import suggest

    model = load_model(a.model)
    limits = parse_limits(a.limits, model.n)
    sug = suggest(model, a.k, a.pool, a.seed, limits=limits,
                  region=parse_region(a.home, a.spread, model.n, limits), horizon=a.horizon)
    save_npz(a.out, joints=sug.joints)
    out = {"out": a.out, **sug.to_dict(), "joints": sug.joints.tolist()}
    if a.json:
        emit_json(out)
    else:
        print(f"wrote {a.out}: {sug.reason}")
    return 0


def cmd_active_eval(a) -> int:
    if a.cells < 1:
        raise DVSError(f"--cells must be >= 1, found {a.cells}")
    for path in (a.out, a.md):
        if path:
            check_out_dir(path)
    from durablevs.cli.common import emit_json
    from durablevs.experiments.active_eval import execute, run, write_outputs

    if a.render:
        return int(execute(a))
    res = run(a.robots, a.cells, jobs=a.jobs, partial=a.out + ".partial" if a.out else None, parts=a.parts,
              first=a.first, fits=a.fits)
    write_outputs(res, a.out, a.md)
    if a.json:
        emit_json(res["summary"])
    else:
        for row in res["summary"]["robots"]:
            print(row)
    return 0


def cmd_bench_scale(a) -> int:
    """``dvs bench --scale [--json] [--out DIR] [--observations N]`` (DIR gets scale.json and scale.md)."""
    import os

    if a.observations < 0:
        raise DVSError(f"--observations must be >= 0, found {a.observations}")
    if a.out and not os.path.isdir(a.out):
        raise DVSError(f"--out {a.out}: no such folder")
    from durablevs.cli.common import emit_json
    from durablevs.experiments.scale_bench import scale_bench, section
    from durablevs.io.atomic import atomic_write, write_json_atomic
    from durablevs.io.jsonable import to_jsonable

    res = to_jsonable(scale_bench(observations=a.observations, seed=a.seed))
    md = section(res)
    if a.out:
        write_json_atomic(os.path.join(a.out, "scale.json"), res)
        atomic_write(os.path.join(a.out, "scale.md"), lambda f: f.write(md), "w", ".md")
    if a.json:
        emit_json(res)
    else:
        print(md)
    return 0
