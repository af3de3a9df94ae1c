"""``dvs collect``: a dataset from a simulated robot cell with rendered images and ArUco detection.

    dvs collect --env ur5|xarm6|panda [--urdf FILE --ee-link LINK] --samples T --cameras C --seed S
                --out F.npz [--images DIR] [--markers K] [--json]
    dvs collect --env xarm6|panda --hand-camera [--fixed-cameras K] [--board-markers N] --samples T
                --out F.npz [--images DIR]

The file holds the dataset keys of ``durablevs.io.dataset`` (``joints``, ``pixels``, ``image_size``, nominal
``intrinsics``, ``actions``) and, for evaluation, ``true_pixels``, ``true_p_world``, ``true_intrinsics``,
``true_T_cam_world`` and ``marker_ids``. It is written only when collection succeeded (atomically).

``--hand-camera``: camera 0 rides on the flange and looks at a board of ArUco markers on the table
(``durablevs.sim.pybullet.wrist``); ``--fixed-cameras K`` adds K fixed cameras and ``--markers`` markers on the
flange (a mixed rig). The file then also holds ``camera_mount``, ``feature_mount`` and the true hand-eye
transform and board (``true_T_ee_cam``, ``true_p_ee``, ``board_corners_world``, ``true_T_world_ee``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import partial

from durablevs.cli.common import check_out_dir
from durablevs.cli.robot import add_robot_options
from durablevs.core.errors import DVSError


def register(sub) -> None:
    p = sub.add_parser(
        "collect",
        help="data from a simulated robot (PyBullet) with rendered images and marker detection",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--env", default=None, help="ur5, xarm6 or panda (default ur5 unless --urdf is given)")
    p.add_argument("--urdf", default=None, help="any fixed-base robot URDF instead of --env")
    p.add_argument("--ee-link", default=None, help="with --urdf: the link that carries the markers")
    p.add_argument("--samples", type=int, default=50, help="number of samples T (default 50)")
    p.add_argument("--cameras", type=int, default=2, help="number of cameras C (default 2)")
    p.add_argument(
        "--markers", type=int, default=3, help="number of ArUco markers K, 1..5 (default 3; m = 4K features)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the joint actions and nominal intrinsics")
    p.add_argument(
        "--spread", type=float, default=None, help="half-width (rad) of the random joint actions (default per robot)"
    )
    p.add_argument("--width", type=int, default=640, help="image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height (default 480)")
    p.add_argument("--fov", type=float, default=45.0, help="vertical field of view, degrees (default 45)")
    p.add_argument(
        "--distortion",
        default=None,
        metavar="K1,K2,P1,P2,K3",
        help="render every camera through this OpenCV lens distortion (renders are warped with cv2.remap); the "
        "dataset stores it as 'true_distortion' only, so learning finds the lens itself",
    )
    p.add_argument("--out", required=True, help="output dataset .npz")
    p.add_argument("--images", default=None, help="folder for one PNG per sample and camera, and overlay.png")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_robot_options(p)  # --robot URL --camera SPEC ...: a real cell (durablevs.cli.robot)
    p.add_argument("--active", action="store_true",
                   help="active collection: a few random samples, then learn / suggest (dvs suggest) until the "
                        "predicted held-out error is within --tol of the noise floor or --samples are spent")
    p.add_argument("--tol", type=float, default=0.10, help="with --active: the stopping rule's tolerance")
    p.add_argument("--hand-camera", action="store_true",
                   help="a wrist camera on the flange looking at a marker board on the table (camera 0); --cameras "
                        "is then not used (see --fixed-cameras)")
    p.add_argument("--fixed-cameras", type=int, default=0,
                   help="with --hand-camera: fixed cameras as well, watching --markers markers on the flange "
                        "(default 0: the hand camera only)")
    p.add_argument("--board-markers", type=int, default=6, help="with --hand-camera: markers on the board (4-8, "
                                                                  "default 6)")
    p.add_argument("--initial", type=int, default=6,
                   help="with --active: samples to start from (spread over the box around home)")
    p.set_defaults(func=run)
    register_wrist_eval(sub)


def register_wrist_eval(sub) -> None:
    p = sub.add_parser("wrist-eval", help="wrist-camera PyBullet cells: detection noise, coverage, learned / true "
                                          "geometry (durablevs.experiments.wrist_eval)")
    p.add_argument("--envs", nargs="+", default=["xarm6", "panda"], help="robots (default xarm6 panda)")
    p.add_argument("--fixed-cameras", type=int, default=0, help="fixed cameras beside the hand camera (default 0)")
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--test-samples", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--no-learn", action="store_true", help="only the data (detection noise, coverage)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--out", default=None, help="write the result JSON here (atomically)")
    p.set_defaults(func=run_wrist_eval)


def run_wrist_eval(a) -> int:
    from durablevs.sim.pybullet.robots import ROBOTS

    bad = [e for e in a.envs if e not in ROBOTS]
    if bad:
        raise DVSError(f"--envs must be among {', '.join(ROBOTS)}, found {', '.join(bad)}")
    if a.samples < 10 or a.test_samples < 1 or not 0 <= a.fixed_cameras <= 8:
        raise DVSError(f"need --samples >= 10, --test-samples >= 1 and --fixed-cameras 0..8, found {a.samples}, "
                       f"{a.test_samples}, {a.fixed_cameras}")
    if a.out is not None:
        check_out_dir(a.out)
    from durablevs.cli.common import emit_json
    from durablevs.experiments.wrist_eval import run as run_eval
    from durablevs.experiments.wrist_eval import section
    from durablevs.io.atomic import write_json_atomic
    from durablevs.io.jsonable import to_jsonable

    res = run_eval(a.envs, a.seeds, a.samples, a.test_samples, a.fixed_cameras, not a.no_learn,
                   a.out if a.out is not None else "FILE")
    if a.out is not None:
        write_json_atomic(a.out, to_jsonable(res))
    if a.json:
        emit_json(to_jsonable(res))
    else:
        print(section(res))
    return 0


def _check(args) -> None:
    from durablevs.sim.pybullet.robots import ROBOTS

    if args.camera_mount is not None or args.world_markers is not None:
        raise DVSError("--camera-mount / --world-markers describe a real cell: they go with --robot URL --camera SPEC")
    if args.urdf is None:
        env = args.env or "ur5"
        if env not in ROBOTS:
            raise DVSError(
                f"--env must be one of {', '.join(ROBOTS)} (or use --urdf FILE --ee-link LINK), found '{env}'"
            )
        if args.ee_link is not None:
            raise DVSError("--ee-link goes with --urdf; the built-in robots know their end-effector link")
    else:
        if args.env is not None:
            raise DVSError("give either --env or --urdf, not both")
        if not args.ee_link:
            raise DVSError("--urdf needs --ee-link LINK (the link that carries the markers)")
        if not os.path.isfile(args.urdf):
            raise DVSError(f"--urdf {args.urdf}: no such file")
    if args.samples < 1:
        raise DVSError(f"--samples must be >= 1, found {args.samples}")
    if args.hand_camera:
        if args.urdf is not None or args.active:
            raise DVSError("--hand-camera works with --env ur5|xarm6|panda and a plain collection (no --urdf, "
                           "no --active)")
        if not 0 <= args.fixed_cameras <= 8:
            raise DVSError(f"--fixed-cameras must be between 0 and 8, found {args.fixed_cameras}")
        if not 1 <= args.board_markers <= 16:
            raise DVSError(f"--board-markers must be between 1 and 16, found {args.board_markers}")
    elif args.fixed_cameras or args.board_markers != 6:
        raise DVSError("--fixed-cameras and --board-markers go with --hand-camera")
    if args.active and not (1 <= args.initial <= args.samples and args.tol >= 0):
        raise DVSError(f"--active needs 1 <= --initial <= --samples and --tol >= 0, found {args.initial}, {args.tol}")
    if not 1 <= args.cameras <= 16:
        raise DVSError(f"--cameras must be between 1 and 16, found {args.cameras}")
    if not 1 <= args.markers <= 5:
        raise DVSError(f"--markers must be between 1 and 5 (faces of the marker cube), found {args.markers}")
    if args.spread is not None and not 0 < args.spread <= 3.2:
        raise DVSError(f"--spread must be in (0, 3.2] radians, found {args.spread}")
    if not (16 <= args.width <= 4096 and 16 <= args.height <= 4096):
        raise DVSError(f"--width/--height must be between 16 and 4096 px, found {args.width}x{args.height}")
    if not 5.0 <= args.fov <= 150.0:
        raise DVSError(f"--fov must be between 5 and 150 degrees, found {args.fov}")
    check_out_dir(args.out)
    if os.path.isdir(args.out):
        raise DVSError(f"--out {args.out} is a folder; expected a file name such as data.npz")
    if args.images is not None and os.path.exists(args.images) and not os.path.isdir(args.images):
        raise DVSError(f"--images {args.images} exists and is not a folder")


def _distortion(text):
    """--distortion 'k1,k2,p1,p2,k3' -> [5 floats] (or 8), None when not given; DVSError otherwise."""
    if text is None:
        return None
    try:
        d = [float(x) for x in text.split(",")]
    except ValueError:
        raise DVSError(f"--distortion must be numbers k1,k2,p1,p2,k3, found {text!r}") from None
    if len(d) not in (5, 8):
        raise DVSError(f"--distortion must be 5 numbers k1,k2,p1,p2,k3 (or 8: rational), found {len(d)}")
    return d


def run(args) -> int:
    if args.robot is not None or args.camera is not None:
        from durablevs.cli.robot import run_collect

        return run_collect(args)
    _check(args)
    import numpy as np

    from durablevs.cli.common import emit_json
    from durablevs.hardware.collection import progress_printer
    from durablevs.io.dataset import save_npz
    from durablevs.sim.pybullet.cell import PyBulletCell
    from durablevs.sim.pybullet.collection import collect_dataset

    env = args.env or ("urdf" if args.urdf else "ur5")
    kw = dict(
        n_cameras=args.cameras,
        n_markers=args.markers,
        seed=args.seed,
        image_size=(args.width, args.height),
        fov_deg=args.fov,
        distortion=_distortion(args.distortion),
    )
    if args.hand_camera:
        from durablevs.sim.pybullet.wrist import WristCameraCell, collect_wrist_dataset

        kw.pop("n_cameras")
        kw.pop("n_markers")
        kw["ee_markers"] = args.markers if args.fixed_cameras else 0
        cell: PyBulletCell = WristCameraCell(env, fixed_cameras=args.fixed_cameras,
                                             board_markers=args.board_markers, **kw)
    elif args.urdf:
        cell = PyBulletCell(urdf=args.urdf, ee_link=args.ee_link, **kw)
    else:
        cell = PyBulletCell(env, **kw)
    with cell:
        progress = None if args.quiet else progress_printer(f"collect {env}")
        collect_fn: Callable[..., dict] = collect_dataset
        if args.hand_camera:
            collect_fn = collect_wrist_dataset
        elif args.active:  # learn / suggest rounds (issue 19)
            from durablevs.sim.pybullet.active import collect_active_arrays

            collect_fn = partial(collect_active_arrays, initial=args.initial, tol=args.tol)
        arrays = collect_fn(
            cell, args.samples, seed=args.seed, spread=args.spread, images_dir=args.images, progress=progress
        )
    save_npz(args.out, **arrays)
    obs = np.isfinite(arrays["pixels"]).all(-1)
    vis = np.isfinite(arrays["true_pixels"]).all(-1)
    summary = {
        "out": args.out,
        "env": env,
        "samples": int(obs.shape[0]),
        "cameras": int(obs.shape[1]),
        "features": int(obs.shape[2]),
        "joints": int(arrays["joints"].shape[1]),
        "observed_fraction": float(obs.mean()),
        "detection_rate_in_view": float((obs & vis).sum() / max(vis.sum(), 1)),
        "redrawn": int(arrays["redrawn"]),
    }
    if args.hand_camera:
        summary["camera_mount"] = str(arrays["camera_mount"])
        summary["feature_mount"] = str(arrays["feature_mount"])
        board = obs[:, 0, 4 * (args.markers if args.fixed_cameras else 0):].reshape(obs.shape[0], -1, 4).all(-1)
        summary["board_markers_seen_min"] = int(board.sum(1).min())
    if args.json:
        emit_json(summary)
    else:
        print(
            f"wrote {args.out}: {summary['samples']} samples, {summary['cameras']} cameras, {summary['features']} "
            f"features, {summary['observed_fraction']:.0%} observed"
        )
    return 0
