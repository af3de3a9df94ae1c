"""``dvs task-eval``: grasping and peg insertion by servoing in a PyBullet cell, ours and the baselines.

    dvs task-eval --task grasp|insert --trials N --seed S [--bump] [--clearance MM] [--no-baselines]
                  [--model M.json] [--out F.json] [--json]

Prints ``{"task", "trials", "successes", "baseline_successes", "open_loop_successes", "final_error_mm":
{"median", "p95"}, ...}`` (``durablevs.experiments.task_eval``). ``dvs demo --task grasp|insert`` (one trial,
filmstrip PNG and GIF) is ``run_demo`` here, hooked into ``dvs demo``.
"""

from __future__ import annotations

import os

from durablevs.core.errors import DVSError


def register(sub) -> None:
    p = sub.add_parser("task-eval", help="grasp / insert trials in a PyBullet cell: ours and the baselines")
    p.add_argument("--task", required=True, choices=["grasp", "insert"])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bump", action="store_true", help="move camera 0 by 3 deg / 5 cm before each trial")
    p.add_argument("--clearance", type=float, default=1.0, help="insert: diametral clearance of the hole, mm")
    p.add_argument("--no-baselines", action="store_true", help="only ours")
    p.add_argument("--samples", type=int, default=40, help="samples of the flange learned first")
    p.add_argument("--model", default=None, help="reuse (or write, when missing) the learned model with groups")
    p.add_argument("--out", default=None, help="also write the full result (per trial) as JSON")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_task_eval)


def cmd_task_eval(a) -> int:
    from durablevs.cli.common import check_out_dir, emit_json
    from durablevs.experiments.task_eval import task_eval
    from durablevs.io.atomic import write_json_atomic
    from durablevs.io.jsonable import json_default

    if a.trials < 1:
        raise DVSError(f"--trials must be >= 1, found {a.trials}")
    if a.samples < 20:
        raise DVSError(f"--samples must be >= 20, found {a.samples}")
    if not 0 < a.clearance < 10:
        raise DVSError(f"--clearance must be in (0, 10) mm, found {a.clearance}")
    if a.out:
        check_out_dir(a.out)
    if a.model:
        check_out_dir(a.model, "--model")

    def progress(k, n, ok):
        import logging

        logging.getLogger("durablevs").info(f"trial {k}/{n}: " + ", ".join(f"{m} {'ok' if v else 'FAIL'}"
                                                                          for m, v in ok.items()))

    r = task_eval(a.task, a.trials, a.seed, a.bump, a.clearance * 1e-3, not a.no_baselines, progress, a.model,
                  a.samples)
    if a.out:
        import json

        write_json_atomic(a.out, json.loads(json.dumps(r, default=json_default)))
    summary = {k: v for k, v in r.items() if k != "per_trial"}
    if a.json:
        emit_json(summary)
    else:
        print(f"{r['task']}: ours {r['successes']}/{r['trials']}, calibrated {r['baseline_successes']}, "
              f"open loop {r['open_loop_successes']}; final error median {r['final_error_mm']['median']:.1f} mm, "
              f"p95 {r['final_error_mm']['p95']:.1f} mm ({r['seconds']:.0f} s)")
    return 0


def run_demo(a) -> int:
    """``dvs demo --task grasp|insert``: one trial of ours, a filmstrip PNG and an animated GIF in --out."""
    from durablevs.cli.common import emit_json
    from durablevs.experiments.task_eval import demo_trial

    os.makedirs(a.out, exist_ok=True)
    r = demo_trial(a.task, a.out, seed=a.seed)
    if a.json:
        emit_json(r)
    else:
        print(f"{a.task}: {'success' if r['success'] else 'failed'}; filmstrip {r['filmstrip']}, GIF {r['gif']}")
    return 0
