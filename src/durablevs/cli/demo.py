"""``dvs demo``: collect in simulation, learn, servo, and write figures. Minutes on a laptop CPU.

    dvs demo [--env xarm6] [--cameras 2] [--samples 50] [--test-samples 20] [--targets 3] [--seed 0]
             [--out dvs-demo] [--synthetic] [--json]
    dvs demo --hand-camera [--env xarm6|panda] [--samples 50] [--test-samples 20] [--targets 3] [--out dvs-demo]

With PyBullet (``pip install durablevs[sim]``) the cell is rendered and the markers are detected with
OpenCV's ArUco detector; without it (or with ``--synthetic``) the demo runs on a synthetic cell.
``--hand-camera``: a wrist camera on the flange looking at a marker board (``durablevs.experiments.wrist_demo``).
"""

from __future__ import annotations

import logging
import os
import time

from durablevs.core.errors import DVSError

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("demo", help="collect, learn and servo in simulation, with plots")
    p.add_argument("--env", default="xarm6", help="ur5, xarm6 or panda (PyBullet); synthetic: ur5, xarm6, iiwa7")
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--test-samples", type=int, default=20)
    p.add_argument("--targets", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="dvs-demo", help="folder for the data, model and figures")
    p.add_argument("--synthetic", action="store_true", help="use a synthetic (non-rendered) cell")
    p.add_argument("--json", action="store_true")
    p.add_argument("--robot", default=None, help="franka-sim: the Franka protocol end to end against franky-sim")
    p.add_argument("--task", choices=["grasp", "insert"], default=None,
                   help="one manipulation trial instead (filmstrip PNG and GIF in --out; see dvs task-eval)")
    p.add_argument("--hand-camera", action="store_true",
                   help="a wrist camera on the flange looking at a marker board on the table (PyBullet): collect, "
                        "learn, servo to target views; hand_camera.png in --out")
    p.set_defaults(func=cmd_demo)


class _Stage:
    """Progress lines with the seconds since the demo started, through this module's logger."""

    def __init__(self):
        self.t0 = time.perf_counter()

    def __call__(self, msg):
        log.info(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}")


def _have_pybullet() -> bool:
    try:
        import pybullet  # noqa: F401

        return True
    except ImportError:
        return False


def cmd_demo(a) -> int:
    from durablevs.cli.common import emit_json

    if a.robot is not None:
        from durablevs.cli.robot import run_demo as run_robot_demo

        return run_robot_demo(a)
    if a.task:
        from durablevs.cli.tasks import run_demo as run_task_demo

        return run_task_demo(a)
    if a.hand_camera:
        return _hand_camera_demo(a)

    for flag, v, lo in (
        ("--samples", a.samples, 10),
        ("--test-samples", a.test_samples, 1),
        ("--targets", a.targets, 0),
        ("--cameras", a.cameras, 2),
    ):
        if v < lo:
            raise DVSError(f"{flag} must be >= {lo}, found {v}")
    _require_matplotlib()
    os.makedirs(a.out, exist_ok=True)
    stage = _Stage()
    use_pb = not a.synthetic and _have_pybullet()
    if not use_pb and not a.synthetic:
        stage("PyBullet is not installed (pip install 'durablevs[sim]'): running on a synthetic cell")
    summary = _run(a, stage, use_pb)
    summary["out"] = os.path.abspath(a.out)
    _list_files(stage, summary)
    if a.json:
        emit_json(summary)
    else:
        t = summary["test_error"]
        print(
            f"test error: learned {t['learned_mean']:.3f} px, true geometry {t['true_geometry_mean']:.3f} px; "
            f"servo: {summary['servo']['converged']}/{summary['servo']['targets']} targets reached, "
            f"median final error {summary['servo']['median_final_px']:.3f} px; figures in {summary['out']}"
        )
    return 0


def _require_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise DVSError("dvs demo draws figures with matplotlib: pip install 'durablevs[sim]'") from None


def _list_files(stage, summary: dict) -> None:
    """The demo's closing lines: the folder and every file written there."""
    stage(f"done. Files in {summary['out']}:")
    for f in summary["files"]:
        log.info(f"  {os.path.join(summary['out'], f)}")


def _hand_camera_demo(a) -> int:
    from durablevs.cli.common import emit_json
    from durablevs.experiments.wrist_demo import check_args, run_demo

    check_args(a)
    if a.synthetic or not _have_pybullet():
        raise DVSError("dvs demo --hand-camera renders a PyBullet cell: pip install 'durablevs[sim]' (no --synthetic)")
    _require_matplotlib()
    stage = _Stage()
    summary = run_demo(a, stage)
    summary["out"] = os.path.abspath(a.out)
    summary["seconds"] = time.perf_counter() - stage.t0
    _list_files(stage, summary)
    if a.json:
        emit_json(summary)
    else:
        t = summary["test_error"]
        learned = f"learned {t['learned_mean']:.3f} px" if "learned_mean" in t else "no learned model"
        sv = summary.get("servo")
        servo_txt = (f"servo: {sv['converged']}/{sv['targets']} target views reached, median final error "
                     f"{sv['median_final_px']:.3f} px" if sv else "no servo")
        print(f"hand camera: test error {learned}, true geometry {t['true_geometry_mean']:.3f} px; {servo_txt}; "
              f"figures in {summary['out']}")
    return 0


def _run(a, log, use_pb: bool) -> dict:
    import numpy as np

    from durablevs.control import DVSInference, ServoConfig, servo
    from durablevs.core.metrics import held_out_errors
    from durablevs.io.dataset import Dataset, save_npz
    from durablevs.io.model_file import save_model
    from durablevs.learning.learn import learn

    files = []
    if use_pb:
        from durablevs.sim.pybullet.cell import make_pybullet_cell
        from durablevs.sim.pybullet.collection import collect_dataset, overlay

        env = {"iiwa7": "panda"}.get(a.env, a.env)
        log(f"building the PyBullet cell: {env}, {a.cameras} cameras, 3 ArUco markers")
        cell = make_pybullet_cell(env, n_cameras=a.cameras, seed=a.seed)
        from durablevs.hardware.collection import progress_printer

        prog = progress_printer("  collect")
        log(f"collecting {a.samples} training samples (random actions, rendered images, ArUco detection)")
        tr = collect_dataset(cell, a.samples, seed=a.seed, progress=prog)
        log(f"collecting {a.test_samples} held-out samples")
        te = collect_dataset(cell, a.test_samples, seed=a.seed + 1000, progress=prog)
        train = Dataset(tr["joints"], tr["pixels"], tr["image_size"], tr["intrinsics"])
        test_q, test_px, test_true = te["joints"], te["pixels"], te["true_pixels"]
        test_true_all = np.stack([cell.true_pixels(q, mask=False) for q in test_q])  # unmasked: every detection
        limits = cell.joint_limits
        home = cell.home
        # figure 1: detections on the first training frame
        cell.command_joints(tr["joints"][0])
        obs = cell.observe()
        import cv2

        cv2.imwrite(os.path.join(a.out, "detections.png"), overlay(cell.last_images, obs, cell.true_pixels()))
        files.append("detections.png")
        true_corners = cell.marker_corners_world(tr["joints"][0]) if hasattr(cell, "marker_corners_world") else None
        true_T_ee = cell.T_world_ee()
    else:
        from durablevs.sim.servo_cell import ProjectedRobotCell
        from durablevs.sim.zoo import make_zoo_cell

        robot = {"panda": "iiwa7"}.get(a.env, a.env)
        log(f"synthetic cell: {robot}, {a.cameras} cameras, 0.4 px detection noise (sim.zoo: numpy DH chain + "
            "cv2.projectPoints)")
        zc = make_zoo_cell(robot, a.cameras, a.seed)
        train = zc.dataset(a.samples, a.seed, 0.4)
        tds = zc.dataset(a.test_samples, a.seed + 1000, 0.4)
        test_q, test_px, test_true = tds.joints, tds.pixels, tds.extra["true_pixels"]
        test_true_all = test_true  # the zoo's pixels are seen or not alike in the detections and the truth
        limits, home = zc.arm.limits, zc.arm.home
        cell = ProjectedRobotCell(zc.render, q0=home, limits=limits, noise=0.4, seed=a.seed)
        synthetic_targets = zc.sample_joints(a.targets, np.random.default_rng(a.seed + 7))
        true_corners, true_T_ee = None, None
    save_npz(
        os.path.join(a.out, "train.npz"),
        joints=train.joints,
        pixels=train.pixels,
        image_size=train.image_size,
        intrinsics=train.intrinsics,
    )
    files.append("train.npz")
    log(f"learning from {train.T} samples ({100 * train.observed.mean():.0f}% of the features observed)")
    res = learn(train)
    model = res.model
    save_model(model, os.path.join(a.out, "model.json"))
    files.append("model.json")
    pred = model.predict_np(test_q)
    err = held_out_errors(pred, test_px, test_true_all, test_true)  # both on the same detections
    log(f"held-out error: learned model {err['learned_mean']:.3f} px, true geometry {err['true_geometry_mean']:.3f} px "
        "(mean, same detections)")

    # servo to random reachable targets. A rendered target is one detection of the target pose; a synthetic one
    # is the noise-free pixels of a pose from the training distribution, and convergence is judged on the true
    # pixels at the end (the observed error cannot go below the 0.4 px observation noise: about 0.5 px mean)
    rng = np.random.default_rng(a.seed + 7)
    results = []
    for k in range(a.targets):
        target = None
        if not use_pb:
            cell.command_joints(synthetic_targets[k])
            target = cell.true_pixels()
        for _ in range(50 if use_pb else 0):
            qt = home + rng.uniform(-1, 1, len(home)) * 0.3
            qt = np.clip(qt, limits[:, 0], limits[:, 1])
            cell.command_joints(qt)
            obs_t = cell.observe()
            if np.isfinite(obs_t).all(-1).sum() >= 8:
                target = obs_t
                break
        if target is None:
            continue
        cell.command_joints(home)
        truth = None if use_pb else cell.true_pixels
        r = servo(cell, target, DVSInference(model, limits=limits), ServoConfig(tol_px=0.1, max_steps=20),
                  truth=truth)
        results.append(r)
        true_part = "" if use_pb else f" (true pixels: {r.final_true_error:.3f} px)"
        log(
            f"servo to target {k + 1}/{a.targets}: {r.errors[0]:.1f} px -> {r.final_error:.3f} px{true_part} in "
            f"{r.steps} steps ({r.reason})"
        )
    files += _figures(a.out, model, res, pred, test_px, test_true, results, true_corners, true_T_ee)
    finals = np.array([r.final_error if use_pb else r.final_true_error for r in results]) if results else \
        np.array([np.nan])
    return {
        "env": a.env if use_pb else f"synth-{a.env}",
        "rendered": use_pb,
        "learn_seconds": res.seconds,
        "command": f"dvs demo --env {a.env} --cameras {a.cameras} --samples {a.samples} --test-samples "
                   f"{a.test_samples} --targets {a.targets} --seed {a.seed}{' --synthetic' if a.synthetic else ''} "
                   "--json --out DIR",
        "test_error": err,
        "servo": {
            "targets": len(results),
            "converged": int(sum(f <= 0.5 for f in finals)),
            "judged_on": "detected pixels" if use_pb else "true pixels",
            "median_final_px": float(np.nanmedian(finals)),
            "steps": [r.steps for r in results],
        },
        "files": files,
    }


def _figures(out, model, res, pred, test_px, test_true, results, true_corners, true_T_ee) -> list:
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(os.path.join(out, name), dpi=110)
        plt.close(fig)
        files.append(name)

    # learned feature structure, in the learned end-effector frame
    fig = plt.figure(figsize=(5.5, 5))
    ax = fig.add_subplot(111, projection="3d")
    P = model.features.p_ee.detach().numpy()
    for k in range(P.shape[0] // 4):
        sq = P[4 * k : 4 * k + 4]
        loop = np.vstack([sq, sq[:1]])
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], "-", color=f"C{k}", label=f"marker {k}")
        ax.scatter(sq[:, 0], sq[:, 1], sq[:, 2], color=f"C{k}", s=12)
    lo, hi = P.min(0), P.max(0)
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2 * 1.1
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title("learned feature structure (ee frame, model units)")
    ax.legend(loc="upper left", fontsize=8)
    save(fig, "structure.png")
    # held-out error distribution
    obs = np.isfinite(test_px).all(-1)
    e_ours = np.linalg.norm(pred - test_px, axis=-1)[obs]
    both = obs & np.isfinite(test_true).all(-1)
    e_true = np.linalg.norm(test_true - test_px, axis=-1)[both]
    fig, ax = plt.subplots(figsize=(6, 4))
    hi = float(np.nanpercentile(np.concatenate([e_ours, e_true]), 99.5)) if e_ours.size else 1.0
    bins = np.linspace(0, hi, 40)
    ax.hist(
        e_true[np.isfinite(e_true)], bins=bins, alpha=0.6, label=f"true geometry (mean {np.nanmean(e_true):.3f} px)"
    )
    ax.hist(
        e_ours[np.isfinite(e_ours)], bins=bins, alpha=0.6, label=f"learned model (mean {np.nanmean(e_ours):.3f} px)"
    )
    ax.set_xlabel("pixel error on held-out samples (px)")
    ax.set_ylabel("features")
    ax.set_title("test error: learned model vs the true geometry")
    ax.legend()
    save(fig, "test_error.png")
    # servo error per step
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, r in enumerate(results):
        ax.semilogy(np.arange(len(r.errors)), np.maximum(r.errors, 1e-3), "o-", ms=3, label=f"target {i + 1}")
    ax.set_xlabel("servo step")
    ax.set_ylabel("mean pixel error (px)")
    ax.set_title("closed-loop servoing with the learned model")
    ax.grid(True, which="both", alpha=0.3)
    if results:
        ax.legend()
    save(fig, "servo.png")
    # learning progress per stage
    fig, ax = plt.subplots(figsize=(6, 3.2))
    names = [s["stage"].split(" ")[0] for s in res.stages]
    ax.bar(names, [s["seconds"] for s in res.stages])
    ax.set_ylabel("seconds")
    ax.set_title(f"learning time per stage (total {res.seconds:.1f} s)")
    save(fig, "learning.png")
    return files
