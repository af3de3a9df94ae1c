"""Real cells: ``dvs collect --robot``, ``dvs servo`` and ``dvs demo --robot franka-sim``.

    dvs collect --robot franka://HOST|ur://HOST|xarm://HOST|franka-sim --camera opencv:0[,opencv:2]|sim
                --samples 50 --out F.npz [--markers K | --marker-ids 0-3] [--spread RAD] [--yes]
                [--speed S] [--max-step RAD] [--workspace x0,x1,y0,y1,z0,z1] [--settle S] [--json]
    dvs servo --robot ... --camera ... --model M.json --target T.npz [--index K] [--tol PX] [--max-steps N]
              [--no-online] [--yes] [--json]
    dvs demo --robot franka-sim [--samples 50] [--test-samples 20] [--targets 3] [--json]

``franka-sim`` starts franky-sim on loopback and drives it through franky like a real arm; its cameras are
``--camera sim``: the PyBullet Panda posed at the joints the robot reports, rendered and detected. Every motion
goes through ``durablevs.hardware.safety.SafeRobot`` (joint limits, max step, speed scale, workspace box, settle
time, a confirmation before the first motion unless ``--yes``). The robot is stopped and every connection (and
the simulator) closed on success, on error and on Ctrl-C.
"""

from __future__ import annotations

import contextlib

from durablevs.core.errors import DVSError

SIM_ROBOT = "franka-sim"


def add_robot_options(p, collect: bool = True) -> None:
    """The options shared by ``dvs collect --robot`` and ``dvs servo`` (``collect``: the collect parser, which
    already has --samples, --seed, --spread, --markers, --cameras, --quiet and --json)."""
    p.add_argument("--robot", default=None,
                   help="franka://HOST, ur://HOST, xarm://HOST, or franka-sim (franky-sim on loopback)")
    p.add_argument("--camera", default=None,
                   help="opencv:DEVICE[,opencv:DEVICE] (cv2.VideoCapture index or path), or sim with franka-sim")
    p.add_argument("--marker-ids", default=None, help="ArUco ids on the robot, e.g. 0-3 or 0,2,5 (default 0..K-1)")
    p.add_argument("--yes", action="store_true", help="do not ask before the first motion")
    p.add_argument("--speed", type=float, default=None, help="speed scale in (0, 1] (default 0.2; franka-sim 0.8)")
    p.add_argument("--max-step", type=float, default=0.3, help="largest move of any joint per command, rad")
    p.add_argument("--workspace", default=None, help="flange box xmin,xmax,ymin,ymax,zmin,zmax in metres (base)")
    p.add_argument("--settle", type=float, default=0.5, help="seconds waited after each motion (default 0.5)")
    p.add_argument("--xarm-joints", type=int, default=6, help="xarm://: number of joints, 5, 6 or 7 (default 6)")
    if collect:
        p.add_argument("--camera-mount", default=None, metavar="LETTERS",
                       help="with --robot: one letter per --camera, W fixed in the world (default) or H on the hand "
                       "(a wrist camera), e.g. H or HW")
        p.add_argument("--world-markers", default=None, metavar="IDS",
                       help="with --robot: the --marker-ids fixed in the world (a board on the table), e.g. 10-17; "
                       "the others ride on the end effector")
    if not collect:
        p.add_argument("--cameras", type=int, default=2, help="franka-sim: number of simulated cameras")
        p.add_argument("--markers", type=int, default=3, help="number of markers K when --marker-ids is not given")
        p.add_argument("--seed", type=int, default=0, help="franka-sim: the seed of the simulated cameras")


def register(sub) -> None:
    p = sub.add_parser("servo", help="closed-loop servoing on a real cell (or franka-sim) with the online controller",
                       description="Servo a real robot until the markers reach target pixels.")
    add_robot_options(p, collect=False)
    p.add_argument("--model", required=True, help="model file (.json) from dvs learn")
    p.add_argument("--target", required=True, help=".npz with 'pixels' (c, m, 2) or (T, c, m, 2)")
    p.add_argument("--index", type=int, default=0, help="which target of a (T, c, m, 2) file (default 0)")
    p.add_argument("--tol", type=float, default=0.1, help="stop at this mean pixel error (default 0.1)")
    p.add_argument("--max-steps", type=int, default=40, help="most commands sent (default 40)")
    p.add_argument("--no-online", action="store_true", help="the inference law alone, without the online learner")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=cmd_servo)


def check_robot_args(a) -> None:
    """One-line DVSErrors for the robot options (before anything connects)."""
    if not a.robot:
        raise DVSError(f"--robot is required: franka://HOST, ur://HOST, xarm://HOST or {SIM_ROBOT}")
    if not a.camera:
        raise DVSError("--camera is required: opencv:0[,opencv:2] (or sim with --robot franka-sim)")
    if (a.robot == SIM_ROBOT) != (a.camera == "sim"):
        raise DVSError(f"--camera sim goes with --robot {SIM_ROBOT} and only with it")
    if a.robot != SIM_ROBOT:
        from durablevs.hardware.connect import parse_camera_spec, parse_robot_url

        parse_robot_url(a.robot)
        parse_camera_spec(a.camera)
    if a.speed is not None and not 0 < a.speed <= 1:
        raise DVSError(f"--speed must be in (0, 1], found {a.speed}")
    if not 0 < a.max_step <= 3.2:
        raise DVSError(f"--max-step must be in (0, 3.2] radians, found {a.max_step}")
    if not 0 <= a.settle <= 30:
        raise DVSError(f"--settle must be in [0, 30] seconds, found {a.settle}")
    if a.workspace is not None:
        from durablevs.hardware.safety import parse_workspace

        parse_workspace(a.workspace)


def collect_mounts(a) -> tuple[str | None, str | None]:
    """(camera_mount, feature_mount) of ``dvs collect --robot`` from --camera-mount and --world-markers (checked
    before anything connects); None for the defaults."""
    from durablevs.core.mounts import parse_camera_mount, parse_feature_mount

    cm, fm = None, None
    if getattr(a, "camera_mount", None):
        if a.robot == SIM_ROBOT:
            raise DVSError(f"--camera-mount: {SIM_ROBOT} renders fixed cameras only")
        from durablevs.hardware.connect import parse_camera_spec

        cm = parse_camera_mount(a.camera_mount, len(parse_camera_spec(a.camera)), "--camera-mount")
    if getattr(a, "world_markers", None):
        from durablevs.vision.markers import parse_ids

        ids = marker_ids(a)
        world = {int(i) for i in parse_ids(a.world_markers)}
        if world - set(ids):
            raise DVSError(f"--world-markers {a.world_markers}: ids {sorted(world - set(ids))} are not in "
                           f"--marker-ids {ids}")
        fm = parse_feature_mount("".join(("W" if i in world else "E") * 4 for i in ids), 4 * len(ids),
                                 "--world-markers")
    return cm, fm


def marker_ids(a) -> list[int]:
    if a.marker_ids:
        from durablevs.vision.markers import parse_ids

        return [int(i) for i in parse_ids(a.marker_ids)]
    if not 1 <= a.markers <= 50:
        raise DVSError(f"--markers must be between 1 and 50, found {a.markers}")
    return list(range(int(a.markers)))


@contextlib.contextmanager
def open_cell(a):
    """(SafeRobot, camera rig, info dict) for the parsed options; everything stopped and closed on exit."""
    from durablevs.hardware.safety import SafeRobot, SafetyLimits, ask_on_terminal, parse_workspace

    box = None if a.workspace is None else parse_workspace(a.workspace)
    speed = a.speed if a.speed is not None else (0.8 if a.robot == SIM_ROBOT else 0.2)
    limits = SafetyLimits(max_step=a.max_step, speed_scale=speed, workspace=box, settle_s=a.settle)
    confirm = None if a.yes else ask_on_terminal
    with contextlib.ExitStack() as stack:
        info: dict = {}
        if a.robot == SIM_ROBOT:
            from durablevs.hardware.franka import FrankaDriver
            from durablevs.sim.franky_sim import FrankySim, TwinRig
            from durablevs.sim.pybullet.cell import make_pybullet_cell

            sim = stack.enter_context(FrankySim())
            driver = FrankaDriver(str(sim.host), realtime=False)
            info.update(host=sim.host, simulator=sim)
        else:
            from durablevs.hardware.connect import open_driver

            opts = {"n_joints": a.xarm_joints} if a.robot.startswith("xarm://") else {}
            driver = open_driver(a.robot, **opts)
        robot = SafeRobot(driver, limits, confirm=confirm)
        stack.callback(robot.close)
        if a.robot == SIM_ROBOT:
            pb = make_pybullet_cell("panda", n_cameras=a.cameras, seed=a.seed, n_markers=len(marker_ids(a)))
            cameras: object = TwinRig(robot, pb)
            info.update(image_size=pb.image_size.copy(), intrinsics=pb.nominal_intrinsics.copy())
        else:
            from durablevs.hardware.connect import open_cameras

            cameras = open_cameras(a.camera, marker_ids(a))
        stack.callback(cameras.close)
        try:
            yield robot, cameras, info
        except KeyboardInterrupt:
            robot.stop()
            raise


def run_collect(a) -> int:
    """``dvs collect --robot ...``."""
    import os

    from durablevs.cli.common import check_out_dir

    check_robot_args(a)
    if a.samples < 2:
        raise DVSError(f"--samples must be >= 2, found {a.samples}")
    cmount, fmount = collect_mounts(a)
    check_out_dir(a.out)
    if os.path.isdir(a.out):
        raise DVSError(f"--out {a.out} is a folder; expected a file name such as data.npz")
    import numpy as np

    from durablevs.cli.common import emit_json
    from durablevs.hardware.collection import progress_printer
    from durablevs.hardware.robot_collect import collect_at_rest
    from durablevs.io.dataset import save_npz

    spread = 0.2 if a.spread is None else a.spread
    with open_cell(a) as (robot, cameras, info):
        progress = None if a.quiet else progress_printer(f"collect {a.robot}")
        arrays = collect_at_rest(robot, cameras, a.samples, spread=spread, seed=a.seed, progress=progress)
        images = getattr(cameras, "last_images", None)
        if "image_size" not in info and images:
            info["image_size"] = np.array([[im.shape[1], im.shape[0]] for im in images], dtype=np.float64)
        readback = robot.readback_error
    out = {k: arrays[k] for k in ("joints", "pixels", "actions", "timestamps")}
    for k in ("image_size", "intrinsics"):
        if k in info:
            out[k] = info[k]
    out["marker_ids"] = np.asarray(marker_ids(a), dtype=np.float64)
    for key, mount in (("camera_mount", cmount), ("feature_mount", fmount)):
        if mount is not None:
            out[key] = np.array(mount)
    save_npz(a.out, **out)
    obs = np.isfinite(arrays["pixels"]).all(-1)
    summary = {"out": a.out, "robot": a.robot, "samples": int(obs.shape[0]), "cameras": int(obs.shape[1]),
               "features": int(obs.shape[2]), "joints": int(arrays["joints"].shape[1]),
               "observed_fraction": float(obs.mean()), "redrawn": int(arrays["redrawn"]),
               "readback_max_rad": float(readback)}
    if a.json:
        emit_json(summary)
    else:
        print(f"wrote {a.out}: {summary['samples']} samples at rest, {summary['cameras']} cameras, "
              f"{summary['features']} features, {summary['observed_fraction']:.0%} observed")
    return 0


def cmd_servo(a) -> int:
    """``dvs servo``: exit 0 when the target was reached, 1 when the loop stopped short (max steps, stalled, lost)."""
    import os

    check_robot_args(a)
    for flag, path in (("--model", a.model), ("--target", a.target)):
        if not os.path.isfile(path):
            raise DVSError(f"{flag} {path}: no such file")
    if a.tol <= 0 or a.max_steps < 1:
        raise DVSError(f"--tol must be > 0 and --max-steps >= 1, found {a.tol} and {a.max_steps}")
    import numpy as np

    from durablevs.cli.common import emit_json
    from durablevs.control.laws import DVSInference
    from durablevs.control.loop import ServoConfig, servo
    from durablevs.hardware.interfaces import Cell
    from durablevs.io.model_file import load_model
    from durablevs.online.controller import OnlineController
    from durablevs.online.learner import OnlineLearner

    model = load_model(a.model)
    with np.load(a.target) as z:
        if "pixels" not in z:
            raise DVSError(f"--target {a.target}: no 'pixels' key (expected (c, m, 2) or (T, c, m, 2))")
        tgt = np.asarray(z["pixels"], dtype=np.float64)
    if tgt.ndim == 4:
        if not 0 <= a.index < tgt.shape[0]:
            raise DVSError(f"--index must be in [0, {tgt.shape[0] - 1}], found {a.index}")
        tgt = tgt[a.index]
    if tgt.ndim != 3 or tgt.shape[-1] != 2:
        raise DVSError(f"--target pixels must have shape (c, m, 2) or (T, c, m, 2), found {tgt.shape}")
    if tgt.shape[:2] != (model.c, model.m):
        raise DVSError(f"--target has {tgt.shape[0]} cameras x {tgt.shape[1]} features, the model "
                       f"{model.c} x {model.m}")
    with open_cell(a) as (robot, cameras, _info):
        if robot.n_joints != model.n:
            raise DVSError(f"the robot has {robot.n_joints} joints, the model {model.n}")
        limits = robot.joint_limits
        law = (DVSInference(model, limits=limits) if a.no_online else
               OnlineController(OnlineLearner(model), lambda m: DVSInference(m, limits=limits)))
        cfg = ServoConfig(tol_px=a.tol, max_steps=a.max_steps, max_joint_step=0.9 * a.max_step, limits=limits)
        try:
            r = servo(Cell(robot, cameras), tgt, law, cfg)
        finally:
            robot.stop()
    events = [e.kind for e in getattr(law, "events", [])]
    summary = {"converged": bool(r.converged), "reason": r.reason, "steps": int(r.steps),
               "initial_px": float(r.errors[0]), "final_px": float(r.final_error), "events": events,
               "online": not a.no_online}
    if a.json:
        emit_json(summary)
    else:
        print(f"servo: {r.errors[0]:.2f} px -> {r.final_error:.3f} px in {r.steps} steps ({r.reason})"
              + (f"; model changes: {', '.join(events)}" if events else ""))
    return 0 if r.converged else 1


def run_demo(a) -> int:
    """``dvs demo --robot franka-sim``: exit 0 when every check of the issue holds, 1 otherwise."""
    if a.robot != SIM_ROBOT:
        raise DVSError(f"dvs demo --robot supports {SIM_ROBOT} only (a real arm: dvs collect / dvs servo --robot)")
    import logging

    from durablevs.cli.common import emit_json
    from durablevs.experiments.franka_sim_demo import run_demo as franka_demo

    log = logging.getLogger("durablevs.cli.demo")
    d = franka_demo(samples=a.samples, test_samples=a.test_samples, targets=a.targets, cameras=a.cameras,
                    seed=a.seed, stage=log.info, progress=not a.json)
    if a.json:
        emit_json(d)
    else:
        t, s = d["test_error"], d["servo"]
        print(f"franka-sim over franky: read-back {1e3 * d['readback']['max_rad']:.2f} mrad worst; test error "
              f"{t['learned_mean']:.3f} px vs true {t['true_geometry_mean']:.3f} px; {s['within_tol']}/{s['targets']}"
              f" targets within 0.5 px; simulator gone: {d['simulator_gone']}; checks passed: {d['passed']}")
    return 0 if d["passed"] else 1
