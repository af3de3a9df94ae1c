"""dvs outlier-eval: wrong detections and camera dropout (issue 16, items 3-4).

    dvs outlier-eval [--families ur5 iiwa7 random6] [--cells 20] [--samples 50] [--plain-cells 5] [--shuffled 2]
                     [--servo-targets 50] [--jobs 2] [--keep-servo] [--keep-learning] [--json] [--out FILE.json]
    dvs outlier-eval --online [--families ...] [--cells 6] [--stream 40] [--jobs 1] [--json] [--out FILE.json]

``--online``: the online learner on corrupted streams instead (``experiments.outlier_online``).

``--out`` writes FILE.json and FILE.md (``experiments.outlier_eval.section``) atomically. Progress on stderr.
"""

from __future__ import annotations

from durablevs.cli.common import check_out_dir


def register(sub) -> None:
    p = sub.add_parser(
        "outlier-eval",
        help="learning on zoo cells with wrong detections injected, and servoing with a camera gone dark",
        description="Per zoo cell: corrupt the training set (sim.corrupt), learn with and without outlier "
        "exclusion, score the held-out error against the clean floor and the excluded mask against the "
        "injected one; then servo with one camera dark for 5 steps. Progress on stderr.",
    )
    p.add_argument("--families", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20, help="cells per family")
    p.add_argument("--samples", type=int, default=50, help="training samples per cell")
    p.add_argument("--plain-cells", type=int, default=5, help="cells per family also learned by the plain learner")
    p.add_argument("--shuffled", type=int, default=2, help="shuffled-joint corrupted sets per family")
    p.add_argument("--servo-targets", type=int, default=50, help="servo targets (0: no servo part)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes")
    p.add_argument("--keep-servo", action="store_true", help="take the servo part from the existing --out file")
    p.add_argument("--servo-json", help="with --keep-servo: the file to take the servo part from (default --out)")
    p.add_argument("--keep-learning", action="store_true",
                   help="take the learning part from the existing --out file")
    p.add_argument("--online", action="store_true",
                   help="instead: learn from clean samples, then stream corrupted samples of the unchanged cell and "
                   "of a cell whose camera is bumped half way through the online learner (experiments.outlier_online)")
    p.add_argument("--stream", type=int, default=40, help="with --online: samples per stream")
    p.add_argument("--json", action="store_true", help="the result (rows left out) as one JSON object on stdout")
    p.add_argument("--out", help="write the whole result to this JSON file and its markdown beside it")
    p.set_defaults(func=cmd_outlier_eval)


def cmd_outlier_eval(a) -> int:
    if a.out:
        check_out_dir(a.out, "--out")
    if a.online:
        from durablevs.experiments.outlier_online import run_from_args as online
        return online(a)
    from durablevs.experiments.outlier_eval import run_from_args

    return run_from_args(a)
