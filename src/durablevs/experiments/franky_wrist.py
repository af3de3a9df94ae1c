"""Why franky-sim's joint 7 stops off target, and which read-back strategy lands it: the numbers behind
docs/hardware.md ("Why franky-sim's joint 7 stopped 1.8 mrad off").

Index letters: n = 7 joints.

Two parts, one JSON (``docs/franky_wrist.json``)::

    python -m durablevs.experiments.franky_wrist --poses 20 --json > docs/franky_wrist.json
    python -m durablevs.experiments.franky_wrist --render docs/franky_wrist.json docs/hardware.md

1. ``gains``: franky-sim's own MuJoCo robot class, in process, stepped at its 1 kHz with its joint PD and the
   derivative gain of joint 7 set to 200 (franky-sim's), 150 and 100: joint 7's inertia (the MuJoCo mass-matrix
   diagonal, armature included), kd dt / I, and where joint 7 settles (mean over the last 0.3 s of 1.5 s held)
   after moves to random poses.
2. ``strategies``: franky-sim over the protocol (franky, ``FrankaDriver`` behind ``SafeRobot``, speed 1.0): the
   same random poses (home +- 0.3 rad per joint) reached with each read-back strategy; per pose the worst joint's
   |read - asked| when the command returns and again a second later.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.experiments.common import fill_block, machine_info
from durablevs.hardware.franka import FrankaDriver
from durablevs.hardware.safety import SafeRobot, SafetyLimits
from durablevs.sim.franky_sim import FrankySim

TOL_RAD = 1e-3
KD7 = (200.0, 150.0, 100.0)

# name -> (read window s, SafetyLimits keywords, what it is)
STRATEGIES = {
    "none": (0.0, dict(corrections=0), "no correction; one reading per read; at rest: 2 readings 50 ms apart "
                                       "within 0.02 mrad (the defaults before)"),
    "re-command": (0.0, dict(corrections=3, correct_backoff=None), "re-command the residual, at most 3 times"),
    "re-command, same way": (0.02, dict(corrections=3), "each correction ends moving the way the command went "
                                                        "(5 mrad back-off); reads average 20 ms"),
    "re-command, same way, settled": (0.02, dict(corrections=3, rest_tol=5e-5, rest_dt=0.1, rest_readings=4),
                                      "as above; at rest: 4 readings 0.1 s apart within 0.05 mrad (the demo's)"),
}


def gain_rows(moves: int = 6, seed: int = 0) -> list[dict]:
    """Part 1: joint 7's settling offset (mrad) after ``moves`` random moves, for each kd of joint 7 in KD7."""
    import mujoco
    from franky_sim.mujoco_simulator import MUJOCO_DEFAULT_KV, MujocoSimulator

    rows = []
    for kd in KD7:
        kv = list(MUJOCO_DEFAULT_KV)
        kv[6] = kd
        sim = MujocoSimulator()
        robot = sim.add_robot(kv=tuple(kv))
        sim.init()
        sim.start()
        M = np.zeros((sim.model.nv, sim.model.nv))
        mujoco.mj_forward(sim.model, sim.data)
        mujoco.mj_fullM(sim.model, sim.data, M)
        inertia = float(M[robot._dof_addrs[6], robot._dof_addrs[6]])
        q0 = np.array(robot.inner_state.q)
        rng = np.random.default_rng(seed)
        hold, offsets = q0.copy(), []
        for _ in range(moves):
            target = q0 + rng.uniform(-0.3, 0.3, 7)
            s = np.linspace(0, 1, 501)[1:]  # a 0.5 s quintic to the target, then 1.5 s held
            for qc in hold + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * (target - hold):
                robot.joint_position_control(qc)
                sim.step()
            hold, q7 = target, []
            for _ in range(1500):
                robot.joint_position_control(hold)
                sim.step()
                q7.append(robot.inner_state.q[6])
            offsets.append(1e3 * (float(np.mean(q7[-300:])) - hold[6]))
        sim.cleanup()
        rows.append({"kd7": kd, "inertia7": inertia, "kd_dt_over_I": kd * 1e-3 / inertia,
                     "offset_mrad": offsets, "max_abs_offset_mrad": float(np.abs(offsets).max())})
    return rows


def strategy_rows(poses: int, seed: int = 11, progress=None) -> list[dict]:
    """Part 2: over the protocol, each of STRATEGIES on the same ``poses`` random poses."""
    rows = []
    for name, (window, kw, what) in STRATEGIES.items():
        with FrankySim() as sim:
            assert sim.host is not None
            driver = FrankaDriver(sim.host, realtime=False, read_window_s=window)
            robot = SafeRobot(driver, SafetyLimits(max_step=0.8, speed_scale=1.0, settle_s=0.2, **kw))
            q0 = robot.read_joints()
            rng = np.random.default_rng(seed)
            now, later, corrections, seconds = [], [], [], []
            for _ in range(poses):
                asked = q0 + rng.uniform(-0.3, 0.3, 7)
                c0, t0 = robot.corrected, time.perf_counter()
                robot.move_to(asked)
                seconds.append(time.perf_counter() - t0)
                corrections.append(robot.corrected - c0)
                now.append(float(np.abs(robot.read_joints() - asked).max()))
                time.sleep(1.0)
                later.append(float(np.abs(robot.read_joints() - asked).max()))
            driver.close()
        now_a, later_a = np.array(now), np.array(later)
        rows.append({
            "strategy": name, "what": what, "read_window_s": window, "limits": {k: v for k, v in kw.items()},
            "poses": poses, "worst_rad": float(now_a.max()), "median_rad": float(np.median(now_a)),
            "over_tol": int((now_a > TOL_RAD).sum()), "worst_1s_later_rad": float(later_a.max()),
            "over_tol_1s_later": int((later_a > TOL_RAD).sum()),
            "corrections_per_pose": np.bincount(np.array(corrections, dtype=int), minlength=4).tolist(),
            "seconds_per_pose": float(np.mean(seconds)), "readback_rad": now, "readback_1s_later_rad": later,
        })
        if progress is not None:
            progress(f"{name}: worst {1e3 * now_a.max():.2f} mrad, {rows[-1]['over_tol']}/{poses} over")
    return rows


def section(d: dict) -> str:
    """Markdown of ``docs/franky_wrist.json``."""
    lines = [f"Measured with `{d['config']['command']}` (stored in `docs/franky_wrist.json`; "
             f"{d['seconds']:.0f} s on a shared CPU, load average {d['machine'].get('load_average', ['?'])[0]}).",
             "", "franky-sim's robot in process, joint 7's derivative gain varied (moves to "
             f"{len(d['gains'][0]['offset_mrad'])} random poses, 1.5 s held):", "",
             "| kd of joint 7 | joint 7 inertia (kg m²) | kd dt / I | where joint 7 settles (mrad from target) |",
             "| --- | --- | --- | --- |"]
    for r in d["gains"]:
        lines.append(f"| {r['kd7']:.0f} | {r['inertia7']:.4f} | {r['kd_dt_over_I']:.2f} | "
                     f"{', '.join(f'{x:+.2f}' for x in r['offset_mrad'])} |")
    lines += ["", f"Over the protocol, {d['strategies'][0]['poses']} random poses (home ± 0.3 rad per joint), the same "
              "for every strategy; read-back = worst joint's |read - asked|:", "",
              "| strategy | worst (mrad) | median (mrad) | poses over 1 mrad | a second later: worst, over | "
              "poses needing 0 / 1 / 2 / 3 corrections | s per pose |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in d["strategies"]:
        c = r["corrections_per_pose"]
        lines.append(f"| {r['what']} | {1e3 * r['worst_rad']:.2f} | {1e3 * r['median_rad']:.2f} | "
                     f"{r['over_tol']}/{r['poses']} | {1e3 * r['worst_1s_later_rad']:.2f}, {r['over_tol_1s_later']} | "
                     f"{' / '.join(str(x) for x in c[:4])} | {r['seconds_per_pose']:.1f} |")
    return "\n".join(lines) + "\n"


BEGIN, END = "<!-- franky-wrist:begin -->", "<!-- franky-wrist:end -->"


def render_into(json_path: str, md_path: str) -> None:
    """Replace the block between ``BEGIN`` and ``END`` in ``md_path`` by ``section`` of ``json_path``."""
    with open(json_path) as f:
        d = json.load(f)
    fill_block(md_path, BEGIN, END, section(d))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m durablevs.experiments.franky_wrist", description=__doc__.split("\n")[0])
    p.add_argument("--poses", type=int, default=20, help="random poses per read-back strategy")
    p.add_argument("--moves", type=int, default=6, help="random moves per gain, in process")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--render", nargs=2, metavar=("JSON", "DOC"), help="render a stored result into DOC and exit")
    a = p.parse_args(argv)
    if a.render:
        render_into(*a.render)
        return 0
    if a.poses < 1 or a.moves < 1:
        raise DVSError(f"--poses and --moves must be >= 1, found {a.poses}, {a.moves}")
    t0 = time.perf_counter()
    say = (lambda m: print(m, file=sys.stderr, flush=True))
    gains = gain_rows(a.moves)
    say("gains: " + "; ".join(f"kd {r['kd7']:.0f}: {r['max_abs_offset_mrad']:.2f} mrad" for r in gains))
    d = {"config": {"command": f"python -m durablevs.experiments.franky_wrist --poses {a.poses} --moves {a.moves} "
                               "--json", "poses": a.poses, "moves": a.moves, "tol_rad": TOL_RAD},
         "gains": gains, "strategies": strategy_rows(a.poses, progress=say), "machine": machine_info()}
    d["seconds"] = time.perf_counter() - t0
    if a.json:
        print(json.dumps(d, indent=1))
    else:
        print(section(d))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except DVSError as e:
        sys.exit(f"error: {e}")
