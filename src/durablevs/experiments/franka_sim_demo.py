"""``dvs demo --robot franka-sim``: the real Franka protocol end to end against franky-sim on loopback.

Index letters: T samples, n = 7 joints, c cameras, m features.

franky-sim (a MuJoCo FR3 behind the libfranka network protocol) runs as a child process
(``durablevs.sim.franky_sim.FrankySim``); franky connects to it as to a real arm, through
``durablevs.hardware.franka.FrankaDriver`` behind ``durablevs.hardware.safety.SafeRobot``. Every motion goes over
the protocol; after each one the joints are read back from the robot, and the PyBullet Panda cell
(``durablevs.sim.pybullet``) is posed at *those* joints to render the cameras and detect the markers
(``TwinCell``). The demo collects training and held-out samples, learns a model, servos to random targets
through franky, and stops the simulator whatever happens. ``section(json) -> str`` renders the stored result
(``docs/franka_sim.json``) for ``docs/hardware.md``::

    dvs demo --robot franka-sim --json > docs/franka_sim.json
    dvs demo --env panda --json --out DIR > docs/panda_demo.json   # the same cell without franky
    python -m durablevs.experiments.franka_sim_demo docs/franka_sim.json docs/hardware.md docs/panda_demo.json

The pass marks (``CHECKS``) are the issue's: joints read back within 1e-3 rad of the commanded ones, a
held-out error at most 1.1 times the true geometry's, every target reached within 0.5 px, the simulator
process gone afterwards.
"""

from __future__ import annotations

import json
import logging
import socket
import sys
import time
from importlib import metadata

import numpy as np

from durablevs.control.laws import DVSInference
from durablevs.control.loop import ServoConfig, servo
from durablevs.core.metrics import held_out_errors
from durablevs.experiments.common import fill_block, machine_info
from durablevs.hardware.collection import progress_printer
from durablevs.hardware.franka import FrankaDriver
from durablevs.hardware.safety import SafeRobot, SafetyLimits
from durablevs.io.dataset import Dataset
from durablevs.learning.learn import learn
from durablevs.online.controller import OnlineController
from durablevs.online.learner import OnlineLearner
from durablevs.sim.franky_sim import FrankySim
from durablevs.sim.pybullet.cell import make_pybullet_cell
from durablevs.sim.pybullet.collection import collect_dataset

log = logging.getLogger(__name__)

READBACK_TOL_RAD = 1e-3
ERROR_RATIO_MAX = 1.1
TARGET_TOL_PX = 0.5
CHECKS = ("readback", "test_error_ratio", "targets", "simulator_gone")


class TwinCell:
    """franky moves the arm, PyBullet renders it: a ``Cell`` for ``collect_dataset`` and ``servo``.

    robot: a ``SafeRobot`` over the ``FrankaDriver``. pb: a PyBullet Panda cell. ``command_joints`` moves the
    robot (split into safe steps), reads the joints back and poses the PyBullet arm at them (``read_joints``
    returns those joints: the ones the images are rendered at, as encoders and images taken together at rest
    on a real cell; franky-sim's arm keeps creeping by a fraction of a milliradian); every other
    attribute (``observe``, ``true_pixels``, ``home``, ...) is the PyBullet cell's. ``readback`` collects
    |joints read - joints commanded| (n,) of each command.
    """

    def __init__(self, robot: SafeRobot, pb):
        self.robot = robot
        self.pb = pb
        self.readback: list[np.ndarray] = []
        lim = np.asarray(pb.joint_limits, dtype=np.float64)
        self.joint_limits = np.stack([np.maximum(lim[:, 0], robot.joint_limits[:, 0]),
                                      np.minimum(lim[:, 1], robot.joint_limits[:, 1])], axis=1)
        self.q_read = self.robot.read_joints()
        self.pb.command_joints(self.q_read)

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    def read_joints(self) -> np.ndarray:
        """The joints read from the robot after the last motion: those the images are rendered at."""
        return self.q_read.copy()

    def command_joints(self, q) -> None:
        q = np.asarray(q, dtype=np.float64).reshape(self.n_joints)
        self.robot.move_to(q)
        self.q_read = self.robot.read_joints()
        self.readback.append(np.abs(self.q_read - q))
        self.pb.command_joints(self.q_read)

    def __getattr__(self, name):
        return getattr(self.pb, name)


def port_closed(host: str, port: int = 1337) -> bool:
    """True when nothing accepts TCP connections on host:port (the libfranka command port)."""
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return False
    except OSError:
        return True


def versions() -> dict:
    out: dict[str, str | None] = {}
    for name in ("franky-control", "franky-sim"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def run_demo(samples: int = 50, test_samples: int = 20, targets: int = 3, cameras: int = 2, seed: int = 0,
             speed: float = 1.0, settle_s: float = 0.2, max_step: float = 0.8, rest_tol: float = 5e-5,
             rest_dt: float = 0.1, rest_readings: int = 4, online: bool = True, progress: bool = True,
             stage=log.info) -> dict:
    """Start franky-sim, collect, learn, servo through franky; the summary dict (``CHECKS`` in ``checks``).

    speed: the safety speed scale (franky's relative dynamics factor). settle_s: wait after each motion.
    max_step: radians per joint per command. rest_tol, rest_dt, rest_readings: at rest when rest_readings
    readings rest_dt seconds apart lie within rest_tol radians (``SafetyLimits``): four readings over 0.3 s, so
    that franky-sim's wrist limit cycle, whose centre can wander for a second or two after a motion and turn
    round (see ``durablevs.hardware.franka``), is read once it has settled. Each command's read-back is
    corrected (``FrankaDriver.settle_corrections``). online: servo with the online controller around the
    inference law. The simulator is stopped before this returns or raises.
    """
    t0 = time.perf_counter()
    sim = FrankySim()
    sim_pid = None
    host = None
    try:
        sim.start()
        host, sim_pid = sim.host, sim.pid
        assert host is not None  # start() raised otherwise
        stage(f"franky-sim up on {host} (pid {sim_pid}) after {time.perf_counter() - t0:.1f} s")
        driver = FrankaDriver(host, realtime=False)
        robot = SafeRobot(driver, SafetyLimits(max_step=max_step, speed_scale=speed, settle_s=settle_s,
                                               rest_tol=rest_tol, rest_dt=rest_dt, rest_readings=rest_readings))
        try:
            summary = demo_body(robot, samples, test_samples, targets, cameras, seed, online, progress, stage)
        finally:
            robot.stop()
            driver.close()
            del robot, driver
    finally:
        sim.close()
    gone = sim.gone and (host is None or port_closed(host))
    summary.update({"robot": "franka-sim", "host": host, "versions": versions(), "simulator_gone": bool(gone),
                    "seconds": time.perf_counter() - t0, "machine": machine_info()})
    summary["config"] = {"command": demo_command(samples, test_samples, targets, cameras, seed), "seed": seed,
                         "online": online}
    summary["checks"] = {
        "readback": summary["readback"]["max_rad"] <= READBACK_TOL_RAD,
        "test_error_ratio": summary["test_error"]["ratio"] <= ERROR_RATIO_MAX,
        "targets": summary["servo"]["within_tol"] == targets and summary["servo"]["targets"] == targets,
        "simulator_gone": bool(gone),
    }
    summary["passed"] = all(summary["checks"].values())
    return summary


def demo_command(samples: int, test_samples: int, targets: int, cameras: int, seed: int) -> str:
    """The ``dvs demo --robot franka-sim`` command line of these settings (defaults left out)."""
    cmd = "dvs demo --robot franka-sim"
    for flag, v, default in (("--samples", samples, 50), ("--test-samples", test_samples, 20),
                             ("--targets", targets, 3), ("--cameras", cameras, 2), ("--seed", seed, 0)):
        if v != default:
            cmd += f" {flag} {v}"
    return cmd + " --json"


def demo_body(robot: SafeRobot, samples, test_samples, targets, cameras, seed, online, progress, stage) -> dict:
    """Collect, learn and servo on a connected robot (the part of ``run_demo`` inside the simulator's lifetime)."""
    q_start = robot.read_joints()
    pb = make_pybullet_cell("panda", n_cameras=cameras, seed=seed)
    with pb:
        cell = TwinCell(robot, pb)
        prog = progress_printer("  collect") if progress else None
        stage(f"read joints {np.round(q_start, 3).tolist()}; collecting {samples} training samples through franky")
        tr = collect_dataset(cell, samples, seed=seed, progress=prog)
        stage(f"collecting {test_samples} held-out samples")
        te = collect_dataset(cell, test_samples, seed=seed + 1000, progress=prog)
        train = Dataset(tr["joints"], tr["pixels"], tr["image_size"], tr["intrinsics"])
        stage(f"learning from {train.T} samples")
        res = learn(train)
        model = res.model
        true_all = np.stack([pb.true_pixels(q, mask=False) for q in te["joints"]])
        err = held_out_errors(model.predict_np(te["joints"]), te["pixels"], true_all, te["true_pixels"])
        stage(f"held-out error on the same {err['features']} detections: learned {err['learned_mean']:.3f} px, true "
              f"geometry {err['true_geometry_mean']:.3f} px")
        limits = cell.joint_limits
        rng = np.random.default_rng(seed + 7)
        cfg = ServoConfig(tol_px=0.1, max_steps=20, max_joint_step=0.9 * robot.limits.max_step)
        finals, steps, reasons = [], [], []
        for k in range(targets):
            target = None
            for _ in range(50):
                qt = np.clip(pb.home + rng.uniform(-1, 1, 7) * 0.3, limits[:, 0], limits[:, 1])
                cell.command_joints(qt)
                obs = cell.observe()
                if np.isfinite(obs).all(-1).sum() >= 8:
                    target = obs
                    break
            if target is None:
                continue
            cell.command_joints(pb.home)
            law = (OnlineController(OnlineLearner(model), lambda m: DVSInference(m, limits=limits)) if online
                   else DVSInference(model, limits=limits))
            r = servo(cell, target, law, cfg)
            finals.append(float(r.final_error))
            steps.append(int(r.steps))
            reasons.append(r.reason)
            stage(f"servo to target {k + 1}/{targets}: {r.errors[0]:.1f} px -> {r.final_error:.3f} px in {r.steps} "
                  f"steps ({r.reason})")
        rb = np.array(cell.readback)
    return {
        "samples": int(train.T),
        "test_samples": int(te["joints"].shape[0]),
        "cameras": int(cameras),
        "safety": {"max_step_rad": robot.limits.max_step, "speed_scale": robot.limits.speed_scale,
                   "settle_s": robot.limits.settle_s, "rest_tol_rad": robot.limits.rest_tol,
                   "rest_dt_s": robot.limits.rest_dt, "rest_readings": robot.limits.rest_readings,
                   "read_window_s": getattr(robot.driver, "read_window_s", None), "corrections": robot.corrections,
                   "correct_tol_rad": robot.limits.correct_tol, "correct_max_rad": robot.limits.correct_max,
                   "correct_backoff_rad": robot.limits.correct_backoff},
        "readback": {
            "commands": int(robot.commands),
            "asked": int(rb.shape[0]),
            "corrections": int(robot.corrected),
            "max_rad": float(rb.max()),
            "median_rad": float(np.median(rb.max(1))),
            "p95_rad": float(np.percentile(rb.max(1), 95)),
            "max_rad_per_joint": rb.max(0).tolist(),
            "within_tol_fraction": float((rb.max(1) <= READBACK_TOL_RAD).mean()),
        },
        "learn_seconds": float(res.seconds),
        "test_error": err,
        "servo": {"targets": len(finals), "within_tol": int(sum(f <= TARGET_TOL_PX for f in finals)),
                  "final_px": finals, "steps": steps, "reasons": reasons, "online": bool(online)},
    }


def section(d: dict, baseline: dict | None = None, reruns: tuple = ()) -> str:
    """Markdown of a stored ``dvs demo --robot franka-sim --json`` result (``docs/franka_sim.json``); with
    ``baseline``, a stored ``dvs demo --env panda --json`` (the same PyBullet cell without franky) for comparison;
    ``reruns``: further results of the same command, one line each (the spread between runs)."""
    rb, te, sv = d["readback"], d["test_error"], d["servo"]
    ok = d["checks"]
    mark = {True: "yes", False: "**no**"}
    per_joint = ", ".join(f"{1e3 * x:.2f}" for x in rb["max_rad_per_joint"])
    lines = [
        f"Measured with `{d['config']['command']}` (stored in `docs/franka_sim.json`; franky-control "
        f"{d['versions'].get('franky-control')}, franky-sim {d['versions'].get('franky-sim')}, {d['samples']} "
        f"training and {d['test_samples']} held-out samples, {d['cameras']} cameras, {d['seconds']:.0f} s wall "
        f"on a shared CPU, load average {d['machine'].get('load_average', ['?'])[0]}).",
        "",
        "| check | target | measured | met |",
        "| --- | --- | --- | --- |",
        f"| joints read back vs the joints asked for, worst of {rb['asked']} asked positions ({rb['commands']} "
        f"commands, {rb['corrections']} of them read-back corrections) | <= {1e3 * READBACK_TOL_RAD:.1f} mrad | "
        f"{1e3 * rb['max_rad']:.2f} mrad (median {1e3 * rb['median_rad']:.2f}, p95 {1e3 * rb['p95_rad']:.2f}; "
        f"{100 * rb['within_tol_fraction']:.0f}% within) | {mark[ok['readback']]} |",
        f"| held-out error on the same {te['features']} detections, learned / true geometry | <= {ERROR_RATIO_MAX} | "
        f"{te['learned_mean']:.3f} / {te['true_geometry_mean']:.3f} px = {te['ratio']:.3f} | "
        f"{mark[ok['test_error_ratio']]} |",
        f"| targets reached within {TARGET_TOL_PX} px | 3/3 | {sv['within_tol']}/{sv['targets']} (final "
        f"{', '.join(f'{x:.3f}' for x in sv['final_px'])} px; steps {sv['steps']}) | {mark[ok['targets']]} |",
        f"| simulator process gone afterwards | yes | {'yes' if d['simulator_gone'] else 'no'} | "
        f"{mark[ok['simulator_gone']]} |",
        "",
        f"Worst read-back error per joint (mrad): {per_joint}.",
        "",
        f"Held-out error on the {te['visible_features']} detections whose marker the cell calls visible: learned "
        f"{te['learned_visible_mean']:.3f} / true {te['true_geometry_visible_mean']:.3f} px = "
        f"{te['visible_ratio']:.3f}. The figure reported before this change, every detection for the learned "
        f"model over the visible ones only for the true geometry, is {te['unpaired_ratio']:.3f}.",
    ]
    for k, r in enumerate(reruns, 2):
        t, v = r["test_error"], r["servo"]
        lines += ["", f"Run {k} of the same command: read-back worst {1e3 * r['readback']['max_rad']:.2f} mrad "
                  f"({r['readback']['corrections']} corrections over {r['readback']['asked']} asked positions); "
                  f"learned / true {t['ratio']:.3f}; {v['within_tol']}/{v['targets']} targets; simulator gone: "
                  f"{'yes' if r['simulator_gone'] else 'no'}; {r['seconds']:.0f} s; all checks: "
                  f"{'yes' if r['passed'] else 'no'}."]
    if baseline is not None:
        b, bs = baseline["test_error"], baseline["servo"]
        cmd = baseline.get("command", "dvs demo --env panda")
        lines += ["", f"The same PyBullet Panda cell without franky (`{cmd}`, "
                  f"stored in `docs/panda_demo.json`): held-out error on the same detections, learned / true geometry "
                  f"{b['learned_mean']:.3f} / {b['true_geometry_mean']:.3f} px = {b['ratio']:.3f} (visible "
                  f"markers only: {b['visible_ratio']:.3f}; unpaired, as before: {b['unpaired_ratio']:.3f}); "
                  f"{bs['converged']}/{bs['targets']} targets within 0.5 px."]
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- franka-sim:begin -->", "<!-- franka-sim:end -->"


def render_into(json_path: str, md_path: str, baseline_path: str | None = None, *rerun_paths: str) -> None:
    """Replace the block between ``BEGIN`` and ``END`` in ``md_path`` by ``section`` of ``json_path`` (with the
    baseline result at ``baseline_path`` and the reruns at ``rerun_paths``, if given)."""

    def load(path):
        with open(path) as f:
            return json.load(f)

    d = load(json_path)
    baseline = None if baseline_path is None else load(baseline_path)
    reruns = tuple(load(p) for p in rerun_paths)
    fill_block(md_path, BEGIN, END, section(d, baseline, reruns))


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit("usage: python -m durablevs.experiments.franka_sim_demo RESULT.json DOC.md [BASELINE.json "
                 "[RERUN.json ...]]")
    render_into(*sys.argv[1:])
