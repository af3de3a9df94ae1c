"""Where the insertion's lateral error comes from, split with the PyBullet cell's ground truth (a diagnostic of
``dvs task-eval --task insert``; the truth is read here only, never given to the method).

Index letters: n joints, g features of a group.

``python -m durablevs.experiments.task_diag --trials N [--model M.json] [--out docs/task_diag.json]`` sets up the
insert task as ``task_eval.setup`` does and reports:

* the learned structure: the flange's and the fixture's corners against the true ones in the hand frame (after
  the similarity that best maps the learned flange onto the true flange), the hole's centre and axis implied by
  the learned fixture corners, and the metric unit from the marker size against that similarity's scale;
* per placement: the peg in the hand (actual against designed), the peg tip's lateral offset from the hole's
  axis at the inferred joints of the 4.5 cm stage and of the final stage (true kinematics at those joints:
  structure and inference together), and where the tip actually is after the flange servo of the 4.5 cm stage
  (the execution), for the servo alone and with ``finish_on_joints`` (the move to the inferred joints after it).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import time

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.control import skills
from durablevs.core import kernels
from durablevs.core.geometry import np_inv
from durablevs.experiments import task_eval as te
from durablevs.io.atomic import write_json_atomic
from durablevs.sim.pybullet.manipulation import PEG_SIZE, T_hand_peg, T_peg_fixture_inserted


def similarity(A: np.ndarray, B: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R (3, 3), t (3,) minimising |s R A + t - B| over points A, B (k, 3) (Umeyama)."""
    ma, mb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / ((A - ma) ** 2).sum())
    return s, R, mb - s * R @ ma


def _r(x, k=2):
    return np.round(np.asarray(x, dtype=np.float64), k).tolist()


def diag(trials: int, seed: int = 0, model_path: str | None = None) -> dict:
    S = te.setup("insert", seed, 0.001, model_path=model_path)
    cell, model, cal = S["cell"], S["model"], S["cal"]
    out: dict = {}
    try:
        g = model.meta[skills.GROUPS_KEY]
        fl, fx = g["flange"], g["fixture"]
        P = model.features.p_ee.detach().numpy()
        layout = cell.T_ee_marker[len(fl) // 4:]
        p_fix = (np.einsum("kij,lj->kli", layout[:, :3, :3], cell._corners_local)
                 + layout[:, None, :3, 3]).reshape(-1, 3)
        T_hf = T_hand_peg() @ T_peg_fixture_inserted()
        true_fx = p_fix @ T_hf[:3, :3].T + T_hf[:3, 3]
        s, R, t = similarity(P[fl], cal.p_ee[fl])
        fx_al = s * P[fx] @ R.T + t
        _, R2, t2 = similarity(p_fix, fx_al)
        axis_deg = np.degrees(np.arccos(np.clip((R2 @ [0, 0, 1]) @ (T_hf[:3, :3] @ [0, 0, 1]), -1, 1)))
        out["structure"] = {
            "flange_corner_error_mm": {"mean": float(np.linalg.norm(s * P[fl] @ R.T + t - cal.p_ee[fl], axis=1)
                                                     .mean() * 1e3)},
            "fixture_corner_error_mm": {"mean": float(np.linalg.norm(fx_al - true_fx, axis=1).mean() * 1e3),
                                        "max": float(np.linalg.norm(fx_al - true_fx, axis=1).max() * 1e3)},
            "hole_centre_error_hand_mm": _r((t2 - T_hf[:3, 3]) * 1e3),
            "hole_axis_error_deg": float(axis_deg),
            "metres_per_unit_from_marker_size": S["unit_m"], "metres_per_unit_true": s,
        }
        bot = np.array([0.0, 0.0, -PEG_SIZE[2] / 2.0, 1.0])
        rows = []
        for k in range(trials):
            row: dict = {"trial": k}
            for finish in (False, True):
                T_obj0 = te.reset_placement(S, np.random.default_rng([seed, 77, k]))
                T_hp = np_inv(cell.T_world_ee()) @ cell.body_pose(cell.peg)
                row["peg_in_hand_error_mm"] = _r((T_hp[:3, 3] - T_hand_peg()[:3, 3]) * 1e3)
                row["peg_in_hand_tilt_deg"] = float(np.degrees(np.linalg.norm(
                    Rotation.from_matrix(T_hand_peg()[:3, :3].T @ T_hp[:3, :3]).as_rotvec())))
                res = skills.SkillResult()
                seen: list = []

                def rec(c, res=res, seen=seen, T_obj0=T_obj0):
                    T_fix = np_inv(T_obj0)
                    at_q = T_fix @ cal.kinematics.pose(res.stages[-1]) @ T_hand_peg() @ bot
                    now = T_fix @ c.body_pose(c.peg) @ bot
                    seen.append((at_q[:2] * 1e3, now[:2] * 1e3))

                skills.approach(cell, model, "fixture", S["up_ee"], te.INSERT_OFFSETS[:2], S["unit_m"],
                                result=res, record=rec, servo_down_to=te.INSERT_SERVO_DOWN_TO,
                                finish_on_joints=finish)
                key = "with_joint_finish" if finish else "servo_only"
                row[f"tip_xy_after_45mm_stage_{key}_mm"] = _r(seen[-1][1])
                row["tip_xy_at_inferred_45mm_joints_mm"] = _r(seen[-1][0])
                if not finish:
                    q0, _ = skills.joints_for_group(model, skills.only(cell.observe(), fx), res.stages[-1],
                                                    cell.joint_limits)
                    tip = np_inv(T_obj0) @ cal.kinematics.pose(q0) @ T_hand_peg() @ bot
                    row["tip_xy_at_inferred_final_joints_mm"] = _r(tip[:2] * 1e3)
            rows.append(row)
        out["trials"] = rows

        def med(key):
            return float(np.median([np.linalg.norm(r[key]) for r in rows]))

        out["summary"] = {"median_tip_offset_mm": {
            "at_inferred_45mm_joints": med("tip_xy_at_inferred_45mm_joints_mm"),
            "at_inferred_final_joints": med("tip_xy_at_inferred_final_joints_mm"),
            "after_flange_servo": med("tip_xy_after_45mm_stage_servo_only_mm"),
            "after_servo_then_inferred_joints": med("tip_xy_after_45mm_stage_with_joint_finish_mm")}}
    finally:
        cell.close()
        if hasattr(cal.kinematics, "close"):
            cal.kinematics.close()
    return out


def _peg_in_hand(cell, bot: np.ndarray) -> dict:
    """The held peg against its designed pose in the hand now: ``tilt_deg``, the angle of the rotation between
    them (about any axis, the peg's own included: a square peg turned about its axis by more than ~2.9 deg does
    not fit the 1 mm-clearance hole), and its end's offset (mm, hand frame)."""
    T_hp = np_inv(cell.T_world_ee()) @ cell.body_pose(cell.peg)
    tilt = np.degrees(np.linalg.norm(Rotation.from_matrix(T_hand_peg()[:3, :3].T @ T_hp[:3, :3]).as_rotvec()))
    return {"tilt_deg": round(float(tilt), 2), "end_offset_mm": _r(((T_hp @ bot)[:3] - (T_hand_peg() @ bot)[:3]) * 1e3)}


def bump_diag(trials: int, seed: int = 1, model_path: str | None = None) -> dict:
    """``--bump``: the bumped trials of ``dvs task-eval --task insert --bump`` (camera 0 moved before each,
    cumulatively, and re-learned online as there), each split with the cell's truth: per camera, the RMS
    pixel error of the fixture's features predicted at the true goal joints (the hand where the peg is
    INSERT_DEPTH in the hole; PyBullet's inverse kinematics) against where they are seen (camera 0 is the
    re-learned one), with the re-learning's observations and the learner's state after them; the peg end's
    distance from the hole's axis at the inferred final joints (true kinematics); the peg in the hand (tilt,
    end offset) before the first guarded step into the hole and at the end; and the outcome of ours' trial
    (success, search tries, final distance from the axis)."""
    S = te.setup("insert", seed, 0.001, model_path=model_path)
    cell, cal = S["cell"], S["cal"]
    bot = np.array([0.0, 0.0, -PEG_SIZE[2] / 2.0, 1.0])
    rows = []
    try:
        fx = S["model"].meta[skills.GROUPS_KEY]["fixture"]
        for k in range(trials):
            cell.bump_camera(0, 3.0, 0.05, seed=seed * 1000 + k)
            t0 = S["learner"].t
            events = te.relearn_after_bump(S, np.random.default_rng([seed, 78, k]))
            batch = {"samples": S["learner"].t - t0, "learner_state_after": S["learner"].state}
            model = S["model"]
            T_obj0 = te.reset_placement(S, np.random.default_rng([seed, 77, k]))
            obs = cell.observe()
            q_true = te.q_for(cell, T_obj0 @ np_inv(T_hand_peg() @ T_peg_fixture_inserted()))
            pred = kernels.predict(kernels.prepare(model), q_true[None])[0][0]
            err = np.linalg.norm(pred[:, fx] - obs[:, fx], axis=-1)
            q_inf, _ = skills.joints_for_group(model, skills.only(obs, fx), cell.read_joints(), cell.joint_limits)
            end = np_inv(T_obj0) @ cal.kinematics.pose(q_inf) @ T_hand_peg() @ bot
            seen: list = []
            move = cell.move_joints

            def watched(q, speed=0.6, settle=30, guard_nm=None, move=move, seen=seen):
                if guard_nm is not None and not seen:
                    seen.append(_peg_in_hand(cell, bot))
                return move(q, speed, settle, guard_nm)

            cell.move_joints = watched
            try:
                out = te.trial_dvs(S, T_obj0)
            finally:
                del cell.move_joints
            rows.append({"trial": k, "events": events, **batch,
                         "fixture_px_error_at_true_goal": [round(float(np.sqrt(np.nanmean(e ** 2))), 2) for e in err],
                         "end_from_axis_at_inferred_joints_mm": round(float(np.linalg.norm(end[:2]) * 1e3), 2),
                         "peg_in_hand_before_descent": seen[0] if seen else None,
                         "peg_in_hand_at_end": _peg_in_hand(cell, bot),
                         "success": bool(out["success"]), "search_tries": int(out.get("search_tries", 0)),
                         "final_from_axis_mm": round(float(out["error_mm"]), 2)})
            print(json.dumps(rows[-1]), flush=True)
    finally:
        cell.close()
        if hasattr(cal.kinematics, "close"):
            cal.kinematics.close()

    def med(key, ok):
        v = [r[key] if not isinstance(r[key], list) else r[key][0] for r in rows if r["success"] == ok]
        return float(np.median(v)) if v else float("nan")

    def med_tilt(ok):
        v = [r["peg_in_hand_before_descent"]["tilt_deg"] for r in rows
             if r["success"] == ok and r["peg_in_hand_before_descent"]]
        return float(np.median(v)) if v else float("nan")

    summary = {"failed_trials": [r["trial"] for r in rows if not r["success"]]}
    for ok, name in ((True, "succeeded"), (False, "failed")):
        summary[name] = {"camera0_fixture_px_error": med("fixture_px_error_at_true_goal", ok),
                         "camera1_fixture_px_error": float(np.median([r["fixture_px_error_at_true_goal"][1]
                                                                      for r in rows if r["success"] == ok]
                                                                     or [np.nan])),
                         "end_from_axis_at_inferred_joints_mm": med("end_from_axis_at_inferred_joints_mm", ok),
                         "peg_tilt_before_descent_deg": med_tilt(ok)}
    return {"bump_trials": rows, "summary": summary}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m durablevs.experiments.task_diag")
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--bump", action="store_true", help="the bumped trials instead (bump_diag)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    r = (bump_diag if a.bump else diag)(a.trials, a.seed, a.model)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    doc = {"config": {"command": "python -m durablevs.experiments.task_diag --trials "
                                 f"{a.trials} --seed {a.seed}" + (" --bump" if a.bump else "")
                                 + (" --model M.json" if a.model else ""),
                      "machine": f"{platform.machine()}, 2 shared cores", "commit": commit,
                      "seconds": round(time.perf_counter() - t0, 1)}, **r}
    if a.out:
        write_json_atomic(a.out, doc)
    print(json.dumps(doc["summary"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
