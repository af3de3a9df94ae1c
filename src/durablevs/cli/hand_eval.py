"""dvs hand-eval: eye-in-hand and mixed-rig learning on the ``sim.zoo_hand`` cells (issue 20).

    dvs hand-eval [--rigs hand mixed] [--robots ur5 iiwa7 random6] [--cells 20] [--samples 50] [--json] [--out FILE]
"""

from __future__ import annotations

from durablevs.cli.common import check_out_dir


def register(sub) -> None:
    p = sub.add_parser(
        "hand-eval",
        help="learning on eye-in-hand and mixed rigs of the zoo_hand generator (issue 20)",
        description="For each rig x robot x cell: learn on 50 samples (0.4 px), test error / noise floor on 100 "
        "held-out ones, the fit verdict, the hand camera's motion against the truth. Progress on stderr.",
    )
    p.add_argument("--rigs", nargs="+", default=["hand", "mixed"], choices=["hand", "mixed"])
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--json", action="store_true", help="the summary as JSON on stdout (else the markdown table)")
    p.add_argument("--out", help="write the whole result, rows included, to this JSON file (atomically)")
    p.set_defaults(func=cmd_hand_eval)


def cmd_hand_eval(a) -> int:
    from durablevs.experiments.hand_eval import run_from_args

    if a.out:
        check_out_dir(a.out, "--out")
    return run_from_args(a)
