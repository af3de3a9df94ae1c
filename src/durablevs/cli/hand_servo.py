"""``dvs hand-servo-eval``: servoing a wrist camera back to where it saw the board (issue 20).

    dvs hand-servo-eval [--robots ur5 iiwa7 random6] [--targets 50] [--cells 5] [--learned] [--json] [--out F.json]

Per robot: joints inferred from the hand camera's target views with the true model (re-projected by the cell),
then servoing from home to each view with ours (``dvs``, the true model) and calibrated eye-in-hand IBVS
(``ibvs-hand``); see ``durablevs.experiments.hand_servo_eval``. ``--out`` writes the JSON result (atomically),
``--md`` its markdown section.
"""

from __future__ import annotations

from durablevs.cli.common import check_out_dir
from durablevs.core.errors import DVSError

ROBOTS = ("ur5", "iiwa7", "random6")


def register(sub) -> None:
    p = sub.add_parser(
        "hand-servo-eval",
        help="wrist camera: joints from target views, servoing to them, ours vs eye-in-hand IBVS",
        description="Infer joints from hand-camera target views and servo back to them on synthetic wrist-camera "
        "cells (sim.zoo_hand), with the true model and calibrated eye-in-hand IBVS.",
    )
    p.add_argument("--robots", nargs="+", default=list(ROBOTS), help="zoo families (default ur5 iiwa7 random6)")
    p.add_argument("--targets", type=int, default=50, help="target views per robot (default 50)")
    p.add_argument("--cells", type=int, default=5, help="cells per robot the targets are spread over (default 5)")
    p.add_argument("--rig", default="hand", choices=("hand", "mixed"), help="zoo_hand rig (default hand)")
    p.add_argument("--seed", type=int, default=0, help="first cell seed")
    p.add_argument("--noise", type=float, default=0.4, help="detector noise on every view, px (default 0.4)")
    p.add_argument("--converged-px", type=float, default=0.5,
                   help="converged: final true error at most this, px (default 0.5)")
    p.add_argument("--max-steps", type=int, default=60, help="most commands per run (default 60)")
    p.add_argument("--patience", type=int, default=15,
                   help="stop after this many observations without 1%% progress (default 15: a large base rotation "
                   "first moves the board away in the image)")
    p.add_argument("--learned", action="store_true",
                   help="also learn a model per cell (dvs learn on --samples samples) and servo with it (dvs-learned)")
    p.add_argument("--samples", type=int, default=50, help="training samples per cell with --learned (default 50)")
    p.add_argument("--out", default=None, help="write the JSON result here (e.g. docs/eye_in_hand_servo.json)")
    p.add_argument("--md", default=None, help="write the markdown section here")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_hand_servo_eval, uses_torch=True)


def cmd_hand_servo_eval(a) -> int:
    from durablevs.cli.common import emit_json, quiet_progress
    from durablevs.control.loop import ServoConfig
    from durablevs.experiments.hand_servo_eval import hand_servo_eval, section
    from durablevs.io.atomic import atomic_write, write_json_atomic
    from durablevs.io.jsonable import to_jsonable

    for flag, v in (("--targets", a.targets), ("--cells", a.cells), ("--max-steps", a.max_steps),
                    ("--samples", a.samples), ("--patience", a.patience)):
        if v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    if a.noise < 0 or a.converged_px <= 0:
        raise DVSError("--noise must be >= 0 and --converged-px > 0")
    for path, flag in ((a.out, "--out"), (a.md, "--md")):
        if path is not None:
            check_out_dir(path, flag)
    quiet_progress(a.quiet)
    cfg = ServoConfig(max_steps=a.max_steps, patience=a.patience)
    res = hand_servo_eval(a.robots, a.targets, cells=a.cells, seed=a.seed, noise=a.noise,
                          converged_px=a.converged_px, config=cfg, rig=a.rig, learned=a.learned, samples=a.samples)
    res["command"] = ("dvs hand-servo-eval --robots " + " ".join(a.robots) + f" --targets {a.targets} --cells "
                      f"{a.cells} --rig {a.rig} --seed {a.seed} --noise {a.noise} --max-steps {a.max_steps} --patience "
                      f"{a.patience}"
                      + (f" --learned --samples {a.samples}" if a.learned else ""))
    res = to_jsonable(res)
    md = section(res)
    if a.out is not None:
        write_json_atomic(a.out, res)
    if a.md is not None:
        atomic_write(a.md, lambda f: f.write(md), mode="w")
    if a.json:
        emit_json(res)
    else:
        print(md)
    return 0
