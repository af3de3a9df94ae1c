"""``dvs task-eval`` and ``dvs demo --task``: grasping and peg insertion by servoing, ours and the baselines.

Index letters: n joints, m features, c cameras, g features of a group.

Setup (once per run, ``setup``): a :class:`~durablevs.sim.pybullet.manipulation.ManipulationCell`; 40 samples of
the flange's markers around a pose above the table (rendered, detected), learned (``durablevs.learn``); then the
object (grasp: the block; insert: the fixture, held as it is when the held peg is INSERT_DEPTH in its hole) is put
in the gripper and 5 views are fed to an :class:`~durablevs.online.OnlineLearner`, which adds its markers as new
features (``features-added``); they are kept as the group "object" / "fixture" in ``model.meta["groups"]``.

Each trial puts the block (or fixture) at a random pose on the table (the same placements for every method):

* ``dvs`` (ours): ``durablevs.control.skills.approach`` (joints inferred from the object's features alone, with
  the group shifted along its approach axis by 10 / 4 / 0 cm (grasp) or 12 / 4.5 cm (insert), servo on the
  flange's features at each stage; insert then moves to the 4.5 cm stage's inferred joints and goes 1 cm at a
  time into the hole to each stage's inferred joints, guarded by the joint torques, with a spiral search on
  contact: ``skills.step_in``, 24 tries out to 1.75 mm for insert), then close and lift 10 cm (grasp);
* ``calibrated`` (baseline): the object's pose from its markers (multi-camera PnP with the calibrated cameras and
  the object's designed marker positions), the designed grasp, inverse kinematics with the datasheet (URDF)
  kinematics, and at each stage calibrated IBVS on the flange's features (``control.ibvs``), cameras with 1 %
  focal and 5 mm / 0.5 deg pose error;
* ``open-loop``: the same calibrated plan, joints commanded without feedback.

Success: grasp, the block is >= 8 cm above where it lay and still between both fingers 2 s after the lift;
insert, the peg's bottom is >= 2 cm below the fixture's top, inside the hole. ``final_error_mm``: the hand's
position error against the designed grasp (grasp, before closing) or the peg's distance from the hole's axis
(insert), ours. ``--bump``: before each trial camera 0 is moved by 3 deg / 5 cm; ours feeds BUMP_SAMPLES observations
of the flange near home to the online learner first (which re-learns the camera; more while its last change has
fewer than that since its alarm), the baselines keep their calibration.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from durablevs.control.ibvs import CalibratedIBVS
from durablevs.control.loop import ServoConfig, servo
from durablevs.control.skills import (
    GROUPS_KEY,
    FlangeView,
    SkillResult,
    approach,
    lift,
    marker_axes,
    metres_per_unit,
    spiral_offsets,
)
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.dataset import Dataset
from durablevs.io.model_file import load_model, save_model
from durablevs.learning.learn import learn
from durablevs.online.learner import OnlineLearner
from durablevs.sim.pybullet.client import project_points
from durablevs.sim.pybullet.collection import collect_dataset
from durablevs.sim.pybullet.manipulation import (
    MARKER_SIZE,
    PEG_SIZE,
    ManipulationCell,
    R_hand_down,
    T_hand_block,
    T_hand_peg,
    T_peg_fixture_inserted,
)
from durablevs.sim.servo_cell import pybullet_calibration

log = logging.getLogger(__name__)

GRASP_OFFSETS = (0.10, 0.04, 0.0)
INSERT_OFFSETS = (0.12, 0.045, 0.035, 0.025, 0.015, 0.005, 0.0)
INSERT_SERVO_DOWN_TO = 0.04  # below: 1 cm steps into the hole, inferred, not servoed
# insert (``trial_dvs``): a spiral search of INSERT_SEARCH_TRIES out to INSERT_SEARCH_STEP_M * sqrt(tries) = 1.75 mm
# (skills' default: SEARCH_TRIES = 12 out to 0.87 mm; after a re-learned camera only, at c653ea8 and d759657)
INSERT_SEARCH_TRIES, INSERT_SEARCH_STEP_M = 24, 0.000357
LEARN_POSE = (np.array([0.46, 0.0, 0.36]), 0.0)  # where the object is held for its 5 views (hand position, yaw)
# the 5 views of the held object: hand offset (m), yaw and tilts about world x, y (rad) from LEARN_POSE
VIEWS = ((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (0.06, 0.12, -0.05, 0.5, 0.25, 0.0), (0.06, -0.12, -0.05, -0.5, -0.25, 0.0),
         (-0.08, 0.05, 0.08, 0.3, 0.0, 0.3), (-0.04, -0.08, 0.1, -0.3, 0.0, -0.3))
WATCH_POSE = np.array([0.30, 0.30, 0.42])  # where the hand waits while the cameras look at the table


def ik(kin, T_target: np.ndarray, q0: np.ndarray, limits: np.ndarray, iters: int = 100) -> np.ndarray:
    """Damped least-squares inverse kinematics on ``kin.pose_jacobian`` (position and orientation)."""
    q = q0.copy()
    for _ in range(iters):
        T, J = kin.pose_jacobian(q)
        e = np.concatenate([T_target[:3, 3] - T[:3, 3],
                            Rotation.from_matrix(T_target[:3, :3] @ T[:3, :3].T).as_rotvec()])
        if np.linalg.norm(e) < 1e-7:
            break
        dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), e)
        q = np.clip(q + dq, limits[:, 0], limits[:, 1])
    return q


def pose_from_markers(uv: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray, p_body: np.ndarray,
                      T0: np.ndarray) -> np.ndarray:
    """T_world_body (4, 4) whose points p_body (g, 3) project to uv (c, g, 2) (NaN = unseen) in the cameras
    K (c, 4), T_cam_world (c, 4, 4): least squares from T0."""
    ok = np.isfinite(uv).all(-1)

    def res(x):
        T = np_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])
        pred, _ = project_points(K, T_cam_world, p_body @ T[:3, :3].T + T[:3, 3])
        return (pred - uv)[ok].ravel()

    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3]])
    x = least_squares(res, x0, method="lm").x
    return np_T(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])


def q_for(cell, T_world_hand):
    """Joints (n,) that put the hand at T_world_hand (PyBullet's own inverse kinematics): only to choose where
    data is collected and where the hand waits, never by the methods under test."""
    p = cell._p
    pos = T_world_hand[:3, 3].tolist()
    quat = Rotation.from_matrix(T_world_hand[:3, :3]).as_quat().tolist()
    q = p.calculateInverseKinematics(cell._robot, cell._ee, pos, quat, maxNumIterations=200,
                                     residualThreshold=1e-6, physicsClientId=cell._cid)
    return np.asarray(q[:cell.n_joints])


def setup(task: str, seed: int = 0, clearance: float = 0.001, samples: int = 40, model_path: str | None = None,
          ) -> dict:
    """Cell, learned model with its feature groups, calibration of the baselines (see the module docstring)."""
    t0 = time.perf_counter()
    cell = ManipulationCell(task, clearance=clearance, seed=seed)
    try:
        pos, yaw = LEARN_POSE
        q_mid = q_for(cell, np_T(R_hand_down(yaw), np.array([0.47, 0.0, 0.30])))
        cell.home = q_mid.copy()
        cell.command_joints(q_mid)
        flange = cell.groups["flange"]
        cell.set_body_pose(cell.obj, np_T(np.eye(3), np.array([0.0, 3.0, 0.5])))  # out of the way
        if model_path and os.path.exists(model_path):  # a model learned before (its groups included)
            model = load_model(model_path)
        else:
            arr = collect_dataset(cell, samples, seed=seed)
            log.info(f"collected {samples} samples in {time.perf_counter() - t0:.0f} s")
            px = arr["pixels"][:, :, flange]
            model = learn(Dataset(arr["joints"], px, arr["image_size"], arr["intrinsics"], arr["actions"])).model
        t_learn = time.perf_counter() - t0
        log.info(f"flange model ready after {t_learn:.0f} s")
        # the object in the gripper, 5 views, through the online learner
        name = "object" if task == "grasp" else "fixture"
        idx = cell.groups[name]
        T_hand_obj = T_hand_block() if task == "grasp" else T_hand_peg() @ T_peg_fixture_inserted()
        learner = OnlineLearner(model)
        kinds = []
        for dx, dy, dz, yaw_k, tilt_x, tilt_y in VIEWS:
            R = Rotation.from_euler("xy", [tilt_x, tilt_y]).as_matrix() @ R_hand_down(yaw + yaw_k)
            q = q_for(cell, np_T(R, pos + np.array([dx, dy, dz])))
            cell.command_joints(q)
            if task == "insert":
                cell.set_body_pose(cell.peg, cell.T_world_ee() @ T_hand_peg())
            cell.set_body_pose(cell.obj, cell.T_world_ee() @ T_hand_obj)
            ev = learner.observe(cell.read_joints(), cell.observe()[:, : idx[-1] + 1])
            if ev is not None:
                kinds.append(ev.kind)
        model = learner.model
        if model.m != idx[-1] + 1:
            raise DVSError(f"the {name}'s markers were not added from 5 views (events: {kinds})")
        model.meta[GROUPS_KEY] = {"flange": flange, name: idx}
        if model_path and not os.path.exists(model_path):
            save_model(model, model_path)
        p_g = model.features.p_ee.detach().numpy()[idx]
        down, normal = marker_axes(p_g)
        up_ee = -down if task == "grasp" else normal
        unit = metres_per_unit(model, flange, MARKER_SIZE)
        cell.command_joints(q_mid)
        cal = pybullet_calibration(cell, seed=seed)
        q_watch = q_for(cell, np_T(R_hand_down(0.0), WATCH_POSE))
    except BaseException:
        cell.close()
        raise
    return {"cell": cell, "model": model, "learner": learner, "up_ee": up_ee, "unit_m": unit, "cal": cal,
            "home": q_watch, "q_mid": q_mid, "task": task, "name": name, "events": kinds, "learn_s": t_learn,
            "setup_s": time.perf_counter() - t0}


def reset_placement(S: dict, rng: np.random.Generator) -> np.ndarray:
    cell = S["cell"]
    cell.command_joints(S["home"])
    cell.set_gripper(False, steps=0)
    if S["task"] == "insert":
        cell.put_in_hand(cell.peg, T_hand_peg())
    return cell.place_object(rng)


def _outcome(S: dict, T_obj0: np.ndarray) -> dict:
    cell = S["cell"]
    if S["task"] == "grasp":
        T_hand_obj = np_inv(cell.T_world_ee()) @ cell.body_pose(cell.obj)
        err = float(np.linalg.norm(T_hand_obj[:3, 3] - T_hand_block()[:3, 3]) * 1e3)
        return {"error_mm": err}
    T_fix_peg = np_inv(T_obj0) @ cell.body_pose(cell.peg)
    bottom = T_fix_peg[2, 3] - PEG_SIZE[2] / 2.0
    depth = -bottom
    xy = float(np.linalg.norm(T_fix_peg[:2, 3]) * 1e3)
    inside = xy < (cell.clearance + 0.002) * 1e3
    return {"error_mm": xy, "depth_mm": float(depth * 1e3), "success": bool(depth >= 0.02 and inside)}


def _finish_grasp(S: dict, T_obj0: np.ndarray, lift_fn) -> bool:
    cell = S["cell"]
    cell.set_gripper(True, steps=240)
    lift_fn()
    cell.settle(480)  # 2 s
    dz = cell.body_pose(cell.obj)[2, 3] - T_obj0[2, 3]
    return bool(dz >= 0.08 and cell.finger_contacts(cell.obj) == 2)


def trial_dvs(S: dict, T_obj0: np.ndarray, record=None) -> dict:
    cell, model = S["cell"], S["model"]
    if S["task"] == "insert":
        # the steps into the hole on a longer spiral search (INSERT_SEARCH_TRIES out to 1.75 mm, not skills' 12
        # out to 0.87 mm), on the unit of the model as it is now (a re-learned camera 0 re-gauges it: the learner
        # keeps camera 0 at distance 1). After a bump the re-learned camera puts the peg's end up to 0.9 mm off the
        # hole's axis at the inferred joints, and the peg shifts in the fingers on contact
        # (docs/task_diag_bump.json); placements that needed 17 and 22 tries went in. What no lateral search
        # fixes: the square peg turned in the fingers by more than ~2.9 deg (it then does not fit the hole).
        unit = metres_per_unit(model, model.meta[GROUPS_KEY]["flange"], MARKER_SIZE)
        res = approach(cell, model, S["name"], S["up_ee"], INSERT_OFFSETS, unit, result=SkillResult(),
                       record=record, servo_down_to=INSERT_SERVO_DOWN_TO, finish_on_joints=True,
                       spiral=spiral_offsets(INSERT_SEARCH_TRIES, INSERT_SEARCH_STEP_M))
    else:
        res = approach(cell, model, S["name"], S["up_ee"], GRASP_OFFSETS, S["unit_m"], result=SkillResult(),
                       record=record)
    if res.reason == "object not seen":
        return {"success": False, "reason": res.reason, "error_mm": float("nan")}
    out = _outcome(S, T_obj0)
    out["search_tries"] = res.search_tries
    if S["task"] == "grasp":
        up_now = S["up_ee"]
        out["success"] = _finish_grasp(S, T_obj0, lambda: lift(cell, model, up_now, 0.10, S["unit_m"],
                                                               cell.joint_limits))
        if record is not None:
            record(cell)
    out["residual_px"] = res.residuals
    return out


def trial_calibrated(S: dict, T_obj0: np.ndarray, closed_loop: bool) -> dict:
    """The calibrated pipeline (``closed_loop``: IBVS at each stage) or its open-loop execution."""
    cell, cal = S["cell"], S["cal"]
    idx, flange = cell.groups[S["name"]], cell.groups["flange"]
    obs = cell.observe()
    uv = obs[:, idx]
    if np.isfinite(uv).all(-1).sum() < 4:
        return {"success": False, "error_mm": float("nan"), "reason": "object not seen"}
    layout = cell.T_ee_marker[len(flange) // 4:]
    p_body = (np.einsum("kij,lj->kli", layout[:, :3, :3], cell._corners_local) + layout[:, None, :3, 3]).reshape(-1, 3)
    T0 = np_T(np.eye(3), np.array([0.49, 0.0, 0.05]))
    T_est = pose_from_markers(uv, cal.K, cal.T_cam_world, p_body, T0)
    T_hand_obj = T_hand_block() if S["task"] == "grasp" else T_hand_peg() @ T_peg_fixture_inserted()
    T_goal = T_est @ np_inv(T_hand_obj)
    offs = GRASP_OFFSETS if S["task"] == "grasp" else INSERT_OFFSETS
    q = cell.read_joints()
    p_fl = cal.p_ee[flange]
    for d in offs:
        T_s = T_goal.copy()
        T_s[2, 3] += d
        q = ik(cal.kinematics, T_s, q, cell.joint_limits)
        if closed_loop and (S["task"] == "grasp" or d >= INSERT_SERVO_DOWN_TO):
            pf = p_fl @ T_s[:3, :3].T + T_s[:3, 3]
            tgt_f, _ = project_points(cal.K, cal.T_cam_world, pf)
            tgt = np.full(obs.shape, np.nan)
            tgt[:, flange] = tgt_f
            servo(FlangeView(cell, flange), tgt, CalibratedIBVS(cal),
                  ServoConfig(tol_px=0.3, max_steps=12, max_joint_step=0.3, patience=4))
        else:
            cell.move_joints(q, speed=0.2)
    out = _outcome(S, T_obj0)
    if S["task"] == "grasp":
        def up():
            T_up = cal.kinematics.pose(cell.read_joints())
            T_up[2, 3] += 0.10
            cell.move_joints(ik(cal.kinematics, T_up, cell.read_joints(), cell.joint_limits), speed=0.3)

        out["success"] = _finish_grasp(S, T_obj0, up)
    return out


BUMP_SAMPLES = 16  # observations of the flange near home after a bump (8 until 2026-12-24: insert with the bump 39/50)
BUMP_EXTRA = 24  # at most this many more, while the last re-learning has used fewer than BUMP_SAMPLES


def relearn_after_bump(S: dict, rng: np.random.Generator, samples: int = BUMP_SAMPLES,
                        extra: int = BUMP_EXTRA) -> list:
    """Feed ``samples`` observations of the flange near home to the online learner (it finds the moved camera
    and re-learns it on them); returns the events' kinds. The cameras re-learned go to ``S["relearned"]``.

    A re-learned camera is refined on the samples since its change only; when the learner takes a second change
    late in the batch (its refinement of the first raised an alarm) or is still deciding one, that camera rests
    on a few samples (docs/task_diag_bump.json: two changes in one batch left camera 0 1.7-2.4 px off at the
    fixture, against 0.2-0.9 px after one). So observation goes on, up to ``extra`` more, until the last change
    has ``samples`` samples since its first alarm and nothing is pending."""
    cell, learner = S["cell"], S["learner"]
    m = S["model"].m
    flange = S["model"].meta[GROUPS_KEY]["flange"]
    kinds, last = [], None
    for k in range(samples + extra):
        if k >= samples and learner.state != "suspect" and (last is None or learner.t - last.detected_at >= samples):
            break
        q = S["q_mid"] + rng.uniform(-1, 1, cell.n_joints) * 0.2
        cell.command_joints(q)
        px = np.full((cell.n_cameras, m, 2), np.nan)
        px[:, flange] = cell.observe()[:, flange]
        ev = learner.observe(cell.read_joints(), px)
        if ev is not None:
            kinds.append(ev.kind)
            last = ev
            S.setdefault("relearned", set()).update(int(c) for c in ev.cameras)
    groups = S["model"].meta[GROUPS_KEY]
    S["model"] = learner.model
    S["model"].meta[GROUPS_KEY] = groups
    cell.command_joints(S["home"])
    return kinds


def _stats(x) -> dict:
    x = np.asarray([v for v in x if np.isfinite(v)], dtype=np.float64)
    if not x.size:
        return {"median": float("nan"), "p95": float("nan")}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))}


def task_eval(task: str, trials: int = 10, seed: int = 0, bump: bool = False, clearance: float = 0.001,
              baselines: bool = True, progress=None, model_path: str | None = None, samples: int = 40) -> dict:
    """Run ``trials`` placements of ``task`` for ours and (``baselines``) the two baselines -> the result dict of
    ``dvs task-eval`` (see the module docstring)."""
    if task not in ("grasp", "insert"):
        raise DVSError(f"--task must be grasp or insert, found {task!r}")
    if trials < 1:
        raise DVSError(f"--trials must be >= 1, found {trials}")
    t0 = time.perf_counter()
    S = setup(task, seed, clearance, samples=samples, model_path=model_path)
    cell = S["cell"]
    try:
        rows, bump_events = [], []
        for k in range(trials):
            if bump:
                cell.bump_camera(0, 3.0, 0.05, seed=seed * 1000 + k)
                bump_events.append(relearn_after_bump(S, np.random.default_rng([seed, 78, k])))
            row = {}
            T_obj0 = reset_placement(S, np.random.default_rng([seed, 77, k]))
            row["dvs"] = trial_dvs(S, T_obj0)
            if baselines:
                for name, closed in (("calibrated", True), ("open_loop", False)):
                    T_obj0 = reset_placement(S, np.random.default_rng([seed, 77, k]))
                    row[name] = trial_calibrated(S, T_obj0, closed)
            rows.append(row)
            if progress is not None:
                progress(k + 1, trials, {m: r["success"] for m, r in row.items()})
    finally:
        cell.close()
        if hasattr(S["cal"].kinematics, "close"):
            S["cal"].kinematics.close()

    def count(m):
        return int(sum(bool(r[m]["success"]) for r in rows)) if baselines or m == "dvs" else None

    return {
        "task": task,
        "trials": int(trials),
        "successes": count("dvs"),
        "baseline_successes": count("calibrated"),
        "open_loop_successes": count("open_loop"),
        "final_error_mm": _stats([r["dvs"]["error_mm"] for r in rows]),
        "baseline_final_error_mm": _stats([r["calibrated"]["error_mm"] for r in rows]) if baselines else None,
        "open_loop_final_error_mm": _stats([r["open_loop"]["error_mm"] for r in rows]) if baselines else None,
        "seed": int(seed),
        "bump": bool(bump),
        "clearance_mm": float(clearance * 1e3) if task == "insert" else None,
        "object_events": S["events"],
        "bump_events": bump_events,
        "setup_seconds": round(S["setup_s"], 1),
        "seconds": round(time.perf_counter() - t0, 1),
        "per_trial": rows,
    }


def demo_trial(task: str, out_dir: str, seed: int = 0, model_path: str | None = None) -> dict:
    """One trial of ours with the camera views recorded at each stage: ``task_<task>_filmstrip.png`` (frames
    top to bottom, cameras side by side) and ``task_<task>.gif`` in out_dir. Returns the outcome and the paths."""
    import cv2

    S = setup(task, seed, model_path=model_path)
    cell = S["cell"]
    frames = []

    def record(c):
        frames.append(np.concatenate(list(c.render()), axis=1))

    try:
        T_obj0 = reset_placement(S, np.random.default_rng([seed, 77, 0]))
        record(cell)
        out = trial_dvs(S, T_obj0, record=record)
    finally:
        cell.close()
        if hasattr(S["cal"].kinematics, "close"):
            S["cal"].kinematics.close()
    small = [cv2.resize(f, (f.shape[1] // 2, f.shape[0] // 2), interpolation=cv2.INTER_AREA) for f in frames]
    for k, f in enumerate(small):
        label = "start" if k == 0 else (f"stage {k}" if k <= len(small) - (2 if task == "grasp" else 1)
                                        else "closed, lifted, held 2 s")
        cv2.putText(f, label, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (20, 20, 20), 1)
    strip = os.path.join(out_dir, f"task_{task}_filmstrip.png")
    gif = os.path.join(out_dir, f"task_{task}.gif")
    png = cv2.imencode(".png", np.concatenate(small, axis=0)[..., ::-1])[1].tobytes()
    atomic_write(strip, lambda fh: fh.write(png), suffix=".png")
    anim = cv2.Animation()
    anim.frames = [np.ascontiguousarray(f[..., ::-1]) for f in small]
    anim.durations = [700] * len(small)
    ok, buf = cv2.imencodeanimation(".gif", anim)
    if not ok:
        raise DVSError("OpenCV could not encode the GIF")
    atomic_write(gif, lambda fh: fh.write(bytes(buf)), suffix=".gif")
    return {"task": task, "success": bool(out.get("success")), "error_mm": out.get("error_mm"),
            "frames": len(small), "filmstrip": strip, "gif": gif}


def _of(v, n) -> str:
    return "-" if v is None else f"{v}/{n}"


def section(doc: dict) -> str:
    """docs/tasks.json -> the markdown of docs/tasks.md: one row per stored run (its command, ours, the
    calibrated baseline, open loop, ours' final error, wall time, the commit it ran at, and the commit whose
    run superseded it, ``superseded_by``)."""
    lines = [
        "# Grasp and insert by servoing (`dvs task-eval`)",
        "",
        doc.get("intro", ""),
        "",
        "| command | task | trials | ours | calibrated IBVS | open loop | final error median / p95 (mm) | wall (s) "
        "| commit |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in doc.get("runs", []):
        fe = r["final_error_mm"]
        task = r["task"] + (f" {r['clearance_mm']:g} mm" if r.get("clearance_mm") else "") + (
            " bump" if r.get("bump") else "")
        n = r["trials"]
        lines.append(f"| `{r['command']}` | {task} | {n} | {_of(r['successes'], n)} | "
                     f"{_of(r['baseline_successes'], n)} | {_of(r['open_loop_successes'], n)} | "
                     f"{fe['median']:.1f} / {fe['p95']:.1f} | {r['seconds']:.0f} | {r.get('commit', '-')}"
                     + (f" (superseded by {r['superseded_by']})" if r.get("superseded_by") else "") + " |")
    for note in doc.get("notes", []):
        lines += ["", note]
    return "\n".join(lines) + "\n"


def store_run(doc_path: str, result: dict, command: str, commit: str) -> dict:
    """Add one ``task_eval`` result (without its per-trial rows) to the runs of docs/tasks.json, with the command
    that made it and the commit it ran at; returns the document."""
    import json

    doc = {"runs": []}
    if os.path.exists(doc_path):
        with open(doc_path) as f:
            doc = json.load(f)
    row = {k: v for k, v in result.items() if k != "per_trial"}
    row["command"], row["commit"] = command, commit
    row["per_trial_success"] = {m: [bool(r[m]["success"]) for r in result["per_trial"]]
                                for m in result["per_trial"][0]} if result.get("per_trial") else {}
    doc["runs"].append(row)
    write_json_atomic(doc_path, doc)
    return doc
