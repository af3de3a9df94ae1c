"""``dvs infer`` and ``dvs servo-eval``.

    dvs infer MODEL.json TARGETS.npz --out JOINTS.npz [--n-starts S] [--json]
    dvs servo-eval --env E --targets K [--seed S] [--json] [--out DIR]

TARGETS holds ``pixels`` (T, c, m, 2) (NaN = don't care), optionally ``joints`` (T, n) starting guesses and
``limits`` (n, 2) joint limits; JOINTS gets ``joints`` (T, n), ``residual`` (T,) (RMS pixel distance of the
model's pixels at those joints from the targets over the given features) and ``extrapolated`` (T,) (the joints
lie outside the training joints' support recorded in the model; all False, with a note, for models without one).
Without guesses the answer is, among the solutions that explain a target, the one nearest the training joints.

servo-eval environments: ``synth-ur5``, ``synth-xarm6``, ``synth-iiwa7`` (synthetic cell, model learned from
50 samples with 0.4 px noise, observations noise-free at test time unless --test-noise) and the PyBullet cells
``ur5``, ``xarm6``, ``panda`` (50 samples collected with rendered images and ArUco detection, learned). K random
reachable targets (the observed feature pixels at random joint configurations); every method servos from
home to each: ``dvs`` (the paper's inference law), ``dvs-gradient`` (damped least squares on the learned image
Jacobian) and ``ibvs`` (calibrated eye-to-hand IBVS as ViSP runs it, with realistic calibration error).
"""

from __future__ import annotations

import time

from durablevs.cli.common import check_out_dir
from durablevs.core.errors import DVSError
from durablevs.experiments.choices import METHODS, PYBULLET_ENVS, SYNTH_ENVS


def register(sub) -> None:
    p = sub.add_parser(
        "infer",
        help="joints whose predicted pixels match target pixels",
        description="Infer joints from target pixels with a learned model (NaN = don't care).",
    )
    p.add_argument("model", help="model file (.json) from dvs learn")
    p.add_argument(
        "targets",
        help=".npz with 'pixels' (T, c, m, 2); optional 'joints' (T, n) guesses, 'limits' (n, 2), "
        "'actions' (T-1, n): a sequence, tracked (see --per-image)",
    )
    p.add_argument("--out", required=True, help="output .npz with 'joints' (T, n) and 'residual' (T,)")
    p.add_argument("--n-starts", type=int, default=16, help="random starts per target without guesses (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    p.add_argument(
        "--per-image",
        action="store_true",
        help="with 'actions' in TARGETS: solve every image alone instead of tracking the sequence",
    )
    p.add_argument(
        "--action-noise",
        type=float,
        default=0.002,
        metavar="RAD",
        help="tracking: the controller's execution error per joint and action (default 0.002)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_infer)

    p = sub.add_parser(
        "servo-eval",
        help="closed-loop servoing to random targets: ours and the calibrated baseline",
        description="Servo to K random reachable targets from home with every method; report "
        "final pixel error, convergence and steps, and plot error vs step.",
    )
    p.add_argument(
        "--env", required=True, help=f"{', '.join(SYNTH_ENVS)} (synthetic) or {', '.join(PYBULLET_ENVS)} (PyBullet)"
    )
    p.add_argument("--targets", type=int, default=50, help="number of random targets K (default 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=50, help="training samples (default 50)")
    p.add_argument("--train-noise", type=float, default=0.4, help="synthetic: pixel noise of the training samples")
    p.add_argument("--test-noise", type=float, default=0.0, help="synthetic: pixel noise while servoing (default 0)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--tol", type=float, default=0.05, help="stop when the mean pixel error is below (px, default 0.05)")
    p.add_argument("--max-steps", type=int, default=40)
    p.add_argument("--patience", type=int, default=6, help="stop after this many observations without progress")
    p.add_argument(
        "--converged-px",
        type=float,
        default=0.5,
        help="a run counts as converged when its final error is at most this (px, default 0.5)",
    )
    p.add_argument("--max-joint-step", type=float, default=0.25, help="radians per command (default 0.25)")
    p.add_argument("--calib-focal", type=float, default=0.01, help="baseline: relative focal length error (0.01)")
    p.add_argument("--calib-trans", type=float, default=0.005, help="baseline: camera position error, metres (0.005)")
    p.add_argument("--calib-rot", type=float, default=0.5, help="baseline: camera orientation error, degrees (0.5)")
    p.add_argument("--model", default=None, help="use this model file instead of learning one")
    p.add_argument("--out", default=None, help="folder for servo_error.png, results.json (and model.json)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_servo_eval)


# ---------------------------------------------------------------------------------------------------
# dvs infer


def cmd_infer(a) -> int:
    import numpy as np

    from durablevs.cli.common import emit_json
    from durablevs.inference.joints import infer_joints
    from durablevs.io.dataset import load_dataset, save_npz
    from durablevs.io.model_file import load_model

    check_out_dir(a.out)
    if a.n_starts < 1:
        raise DVSError(f"--n-starts must be >= 1, found {a.n_starts}")
    model = load_model(a.model)
    if not hasattr(model, "params"):
        raise DVSError(
            f"{a.model}: inference needs a durablevs (structured) model; this one is kind {type(model).__name__}"
        )
    ds = load_dataset(a.targets, require_pixels=True, require_joints=False)
    if ds.pixels.shape[1:3] != (model.c, model.m):
        raise DVSError(
            f"{a.targets}: key 'pixels' must have shape (T, {model.c}, {model.m}, 2) for this model, "
            f"found {ds.pixels.shape}"
        )
    if ds.joints is not None and ds.joints.shape[1] != model.n:
        raise DVSError(
            f"{a.targets}: key 'joints' must have shape (T, {model.n}) for this model, found {ds.joints.shape}"
        )
    limits = ds.extra.get("limits")
    if limits is not None and limits.shape != (model.n, 2):
        raise DVSError(f"{a.targets}: key 'limits' must have shape ({model.n}, 2), found {limits.shape}")
    track = ds.actions is not None and not a.per_image
    t0 = time.perf_counter()
    if track:  # no encoders: the IK branch the commanded actions agree with (redundancy.track_joints)
        from durablevs.inference.tracking import track_joints

        if ds.actions.shape != (ds.pixels.shape[0] - 1, model.n):
            raise DVSError(
                f"{a.targets}: key 'actions' must have shape (T-1, n) = ({ds.pixels.shape[0] - 1}, "
                f"{model.n}) for this model, found {ds.actions.shape}"
            )
        q0 = None if ds.joints is None else ds.joints[0]
        tr = track_joints(model, ds.pixels, ds.actions, q0, action_noise=a.action_noise, seed=a.seed)
        seen = np.isfinite(ds.pixels).all(-1).any((1, 2))
        q, res = tr.joints, np.where(seen, tr.pixel_rms * np.sqrt(2.0), np.nan)  # RMS point distance, as below
    else:
        sol = infer_joints(model, ds.pixels, ds.joints, limits=limits, n_starts=a.n_starts, seed=a.seed)
        q, res = sol.q, sol.rms_px
    secs = time.perf_counter() - t0
    from durablevs.core.support import model_support
    from durablevs.inference.joints import support_check

    extrapolated, support_d2, note = support_check(model_support(model), q)
    save_npz(a.out, joints=q, residual=res, extrapolated=extrapolated)
    fin = res[np.isfinite(res)]
    summary = {
        "out": a.out,
        "targets": int(q.shape[0]),
        "warm_start": ds.joints is not None,
        "seconds": secs,
        "mode": "tracked" if track else "per-image",
        "residual_px": {
            "median": float(np.median(fin)) if fin.size else float("nan"),
            "p95": float(np.percentile(fin, 95)) if fin.size else float("nan"),
            "max": float(fin.max()) if fin.size else float("nan"),
        },
        "no_features": int((~np.isfinite(res)).sum()),
        "extrapolated": [bool(x) for x in extrapolated],  # per target: outside the training joints' support
        "support_distance": [None if not np.isfinite(x) else float(x) for x in support_d2],  # squared Mahalanobis
        "extrapolated_count": int(extrapolated.sum()),
        "note": note,
    }
    if a.json:
        emit_json(summary)
    else:
        r = summary["residual_px"]
        print(
            f"wrote {a.out}: {q.shape[0]} targets{' (tracked with the actions)' if track else ''}, residual median "
            f"{r['median']:.3f} px, p95 {r['p95']:.3f} px ({secs * 1e3:.1f} ms); "
            + (f"note: {note}" if note else f"{int(extrapolated.sum())} extrapolated (outside the training joints)")
        )
    return 0


# ---------------------------------------------------------------------------------------------------
# dvs servo-eval (the runner: durablevs.experiments.servo_eval)


def cmd_servo_eval(a) -> int:
    from durablevs.cli.common import emit_json, prepare_out_dir, quiet_progress
    from durablevs.control import ServoConfig
    from durablevs.experiments.servo_eval import format_table, parse_methods, servo_eval

    if a.env not in SYNTH_ENVS and a.env not in PYBULLET_ENVS:
        raise DVSError(f"--env must be one of {', '.join(list(SYNTH_ENVS) + list(PYBULLET_ENVS))}, found {a.env!r}")
    for flag, v in (("--targets", a.targets), ("--samples", a.samples), ("--max-steps", a.max_steps)):
        if v < 1:
            raise DVSError(f"{flag} must be >= 1, found {v}")
    if a.tol < 0 or a.max_joint_step <= 0:
        raise DVSError("--tol must be >= 0 and --max-joint-step > 0")
    if a.train_noise < 0 or a.test_noise < 0:
        raise DVSError("--train-noise and --test-noise must be >= 0")
    prepare_out_dir(a.out)
    if a.patience < 1 or a.converged_px <= 0:
        raise DVSError("--patience must be >= 1 and --converged-px > 0")
    cfg = ServoConfig(tol_px=a.tol, max_steps=a.max_steps, max_joint_step=a.max_joint_step, patience=a.patience)
    quiet_progress(a.quiet)
    result = servo_eval(
        a.env,
        a.targets,
        seed=a.seed,
        samples=a.samples,
        train_noise=a.train_noise,
        test_noise=a.test_noise,
        methods=parse_methods(a.methods),
        config=cfg,
        calib_error=(a.calib_focal, a.calib_trans, a.calib_rot),
        model_path=a.model,
        out_dir=a.out,
        converged_px=a.converged_px,
    )
    if a.json:
        emit_json(result)
    else:
        print(format_table(result))
    return 0
