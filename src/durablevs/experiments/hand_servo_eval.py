"""The wrist-camera servoing evaluation behind ``dvs hand-servo-eval`` (issue 20, item 3).

Index letters: K targets per robot, n joints, m features, c cameras.

Per robot, ``cells`` cells of ``durablevs.sim.zoo_hand`` (a camera on the flange, a board of markers on the
table; generated without the model: numpy DH and ``cv2.projectPoints``) and K target views in all (the board as
the wrist camera sees it at random reachable joints, with ``noise`` px detector noise):

* inference: the joints inferred from each target view (multi-start, preferring home, the PnP start of the wrist
  camera) with the TRUE model (``DVSModel.from_arrays(**cell.true_arrays())``), re-projected by the cell itself
  and compared with the target's true pixels (median, p95 over targets of each target's median feature error);
* servoing from home to each target view: ``dvs`` (the paper's inference law, ``DVSInference``, on the true model;
  with a learned model ``dvs-learned``; near the target its damped image step, ``fine_law="image"``)
  and ``ibvs-hand`` (calibrated eye-in-hand IBVS, ``EyeInHandIBVS``: the
  datasheet kinematics, the board where it was measured, intrinsics 1% and the hand-eye transform 5 mm / 0.5 deg
  off the truth, ``perturb_cameras``). The robot is the cell's true chain (perfect position control), the
  pixels the cell's ``project`` with ``noise`` px Gaussian noise per coordinate.

Success, as ``dvs servo-eval`` counts it: the final error at or below ``converged_px`` (0.5 px). The observations
here are noisy (two noisy images are ~0.7 px apart at best), so the error counted is the true one: the cell's
noise-free pixels at the final joints against the target's noise-free pixels.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from durablevs.control.ibvs import DHKinematics, perturb_cameras
from durablevs.control.ibvs_hand import EyeInHandIBVS, MountedCalibration
from durablevs.control.laws import DVSInference
from durablevs.control.loop import ServoConfig, pixel_error, servo
from durablevs.core.errors import DVSError
from durablevs.core.model import DVSModel
from durablevs.experiments.servo_eval import paired_comparison
from durablevs.inference.joints import infer_joints
from durablevs.learning.learn import learn
from durablevs.sim.servo_cell import ProjectedRobotCell
from durablevs.sim.zoo_hand import make_hand_cell

log = logging.getLogger(__name__)

ROBOTS = ("ur5", "iiwa7", "random6")
BASELINE = "ibvs-hand"
OURS: dict[str, Any] = {"fine_law": "image", "fine_gain": 0.3}  # DVSInference: near the target, damped image steps


def stats(x) -> dict:
    """median, p95, mean, max of the finite values of x (NaN when none), and how many were finite."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median": float("nan"), "p95": float("nan"), "mean": float("nan"), "max": float("nan"), "count": 0}
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)), "mean": float(x.mean()),
            "max": float(x.max()), "count": int(x.size)}


def true_model(cell, noise_sigma_px: float | None = None) -> DVSModel:
    """The cell's true geometry as a model (``cell.true_arrays()`` -> ``DVSModel.from_arrays``); with
    ``noise_sigma_px`` it records that pixel noise as a learned model records its own (``meta["noise_sigma_px"]``:
    the servo law's Huber scale and near-target zone follow it)."""
    model = DVSModel.from_arrays(**cell.true_arrays())
    if noise_sigma_px:
        model.meta["noise_sigma_px"] = float(noise_sigma_px)
    return model


def hand_calibration(cell, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                     seed: int = 0) -> MountedCalibration:
    """What the eye-in-hand baseline believes about ``cell``: the datasheet (true) DH chain and base, the features
    where they were measured (true), each camera's intrinsics and pose (a hand camera's: its hand-eye transform
    T_cam_ee) with ``perturb_cameras`` error."""
    a = cell.true_arrays()
    K, T = perturb_cameras(a["K"], a["T_cam_world"], focal, trans, rot_deg, seed)
    kin = DHKinematics(a["dh"], a["T_world_base"], a.get("joint_types"))
    return MountedCalibration(K, T, kin, a["p_ee"], a.get("camera_mount"), a.get("feature_mount"))


def target_median_errors(project, q: np.ndarray, uv_true: np.ndarray) -> np.ndarray:
    """Per target, the median distance (px) between the cell's pixels at joints q (K, n) and the true target pixels
    uv_true (K, c, m, 2), over the features seen in the target (NaN: none)."""
    d = np.linalg.norm(np.asarray(project(q), dtype=np.float64) - uv_true, axis=-1).reshape(q.shape[0], -1)
    return np.array([np.median(r[np.isfinite(r)]) if np.isfinite(r).any() else np.nan for r in d])


def _method_summary(runs: list, converged_px: float, max_steps: int) -> dict:
    final_true = [r.final_true_error if r is not None else float("nan") for r in runs]
    final = [r.final_error if r is not None else float("nan") for r in runs]
    settled_true = [float(np.median(r.true_errors[-5:])) if r is not None else float("nan") for r in runs]
    conv = [bool(np.isfinite(e) and e <= converged_px) for e in final_true]
    steps = [int(np.argmax(r.true_errors <= converged_px)) for r, ok in zip(runs, conv, strict=True) if ok]
    return {
        "converged_count": int(sum(conv)),
        "converged": float(np.mean(conv)) if conv else float("nan"),
        "final_true_error_px": stats(final_true),
        "final_error_px": stats(final),
        "settled_true_error_px": stats(settled_true),
        "steps_to_converge": stats(steps),
        "reasons": {x: sum(1 for r in runs if r is not None and r.reason == x)
                    for x in ("tolerance", "max_steps", "stalled", "lost")},
        "failed_to_start": sum(1 for r in runs if r is None),
        "per_target": {"final_true_error_px": final_true, "final_error_px": final},
    }


def hand_servo_eval(robots=ROBOTS, targets: int = 50, *, cells: int = 5, seed: int = 0, noise: float = 0.4,
                    converged_px: float = 0.5, config: ServoConfig | None = None, rig: str = "hand",
                    calib_error=(0.01, 0.005, 0.5), learned: bool = False, samples: int = 50) -> dict:
    """Run the evaluation; returns the JSON-ready dict ``section`` renders (module docstring).

    targets: per robot, spread over ``cells`` cells (seeds seed .. seed + cells - 1). learned: also learn a model
    per cell from ``samples`` samples of the cell (``HandCell.dataset``, ``noise`` px; ``learning.learn``) and
    report its inference and servoing as ``dvs-learned``."""
    cfg = config or ServoConfig(max_steps=60, patience=15)
    if targets < 1 or cells < 1:
        raise DVSError(f"targets and cells must be >= 1, found {targets} and {cells}")
    t_all = time.perf_counter()
    out: dict = {"robots": {}}
    for robot in robots:
        t_r = time.perf_counter()
        per_cell = [targets // cells + (1 if i < targets % cells else 0) for i in range(cells)]
        inf_noisy: list[float] = []
        inf_exact: list[float] = []
        inf_rms: list[float] = []
        inf_learned: list[float] = []
        learn_s: list[float] = []
        runs: dict = {}
        for ci, k_cell in enumerate(per_cell):
            if not k_cell:
                continue
            cs = seed + ci
            cell = make_hand_cell(robot, cs, rig)
            model = true_model(cell, noise)
            home, limits = np.asarray(cell.arm.home, float), np.asarray(cell.arm.limits, float)
            q_t, uv_true = cell.target_views(k_cell, cs + 7)
            rng = np.random.default_rng([cs, 77])
            uv_t = uv_true + rng.normal(0.0, noise, uv_true.shape)
            for views, sink in ((uv_t, inf_noisy), (uv_true, inf_exact)):
                sol = infer_joints(model, views, limits=limits, prefer=home)
                sink.extend(target_median_errors(cell.project, sol.q, uv_true).tolist())
                if views is uv_t and sol.rms_px is not None:
                    inf_rms.extend(sol.rms_px.tolist())
            cal = hand_calibration(cell, calib_error[0], calib_error[1], calib_error[2], seed=cs)
            models = {"dvs": model}
            if learned:
                t_l = time.perf_counter()
                fit = learn(cell.dataset(samples, 1000 + cs, noise))
                models["dvs-learned"] = fit.model
                learn_s.append(time.perf_counter() - t_l)
                sol = infer_joints(fit.model, uv_t, limits=limits, prefer=home)
                inf_learned.extend(target_median_errors(cell.project, sol.q, uv_true).tolist())
                log.info(f"{robot} cell {cs}: learned from {samples} samples in {learn_s[-1]:.0f} s")
            names = [*models, BASELINE]
            for k in range(k_cell):
                for name in names:
                    rc = ProjectedRobotCell(cell.project, home, limits, noise, seed=cs * 1000 + k)
                    ctrl = (EyeInHandIBVS(cal) if name == BASELINE
                            else DVSInference(models[name], limits=limits, **OURS))
                    try:
                        r = servo(rc, uv_t[k], ctrl, cfg, truth=rc.true_pixels, truth_target=uv_true[k])
                    except DVSError as e:  # a target the method cannot start on: not converged
                        log.info(f"{robot} cell {cs} target {k} {name}: {e}")
                        r = None
                    runs.setdefault(name, []).append(r)
            log.info(f"{robot} cell {cs}: {k_cell} targets, start error "
                     f"{np.nanmedian([pixel_error(cell.project(home[None])[0], u) for u in uv_true]):.1f} px")
        methods = {name: _method_summary(rs, converged_px, cfg.max_steps) for name, rs in runs.items()}
        out["robots"][robot] = {
            "cells": [seed + i for i, k in enumerate(per_cell) if k],
            "targets": int(targets),
            "inference": {"noisy_views_px": stats(inf_noisy), "exact_views_px": stats(inf_exact),
                          "model_residual_px": stats(inf_rms),
                          **({"learned_noisy_views_px": stats(inf_learned)} if learned else {})},
            **({"learn_seconds": stats(learn_s)} if learned else {}),
            "methods": methods,
            "paired": paired_comparison(methods, baseline=BASELINE),
            "seconds": time.perf_counter() - t_r,
        }
        m = methods
        log.info(f"{robot}: dvs {m['dvs']['converged_count']}/{targets}, {BASELINE} "
                 f"{m[BASELINE]['converged_count']}/{targets}, {time.perf_counter() - t_r:.0f} s")
    out.update({
        "rig": rig,
        "noise_px": float(noise),
        "learned": bool(learned),
        "train_samples": int(samples) if learned else None,
        "converged_px": float(converged_px),
        "cells_per_robot": int(cells),
        "seed": int(seed),
        "ours": dict(OURS),
        "config": {"tol_px": cfg.tol_px, "max_steps": cfg.max_steps, "max_joint_step": cfg.max_joint_step,
                   "patience": cfg.patience},
        "calibration_error": {"focal": calib_error[0], "trans_m": calib_error[1], "rot_deg": calib_error[2]},
        "seconds": time.perf_counter() - t_all,
    })
    return out


def _f(x, digits: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def section(result: dict) -> str:
    """The markdown of the evaluation (``result`` as ``hand_servo_eval`` returns it, or read back from its JSON):
    inference accuracy and servoing per robot, ours against the baseline."""
    r0 = result
    ce = r0["calibration_error"]
    lines = [
        f"Wrist camera on the flange, a marker board on the table (`sim.zoo_hand`, rig `{r0['rig']}`), "
        f"{r0['cells_per_robot']} cells per robot, {r0['noise_px']} px detector noise on every view (targets and "
        f"observations), the TRUE model (built from the cell's true arrays). Inferred joints: multi-start from the "
        f"target view alone, re-projected by the cell, median feature distance to the target's true pixels per "
        f"target (median / p95 over targets). Servoing from home; the baseline `{BASELINE}` is calibrated "
        f"eye-in-hand IBVS (datasheet kinematics, intrinsics {100 * ce['focal']:.0f}% and the hand-eye transform "
        f"{1000 * ce['trans_m']:.0f} mm / {ce['rot_deg']} deg off). Converged: final true error (noise-free "
        f"pixels at the final joints vs the target's) <= {r0['converged_px']} px. "
        + (f"`dvs-learned`: the same law on a model learned from {r0['train_samples']} samples of each cell "
           f"({r0['noise_px']} px). " if r0.get("learned") else "")
        + f"Command: `{r0.get('command', 'dvs hand-servo-eval')}` ({r0['seconds'] / 60:.0f} min on a shared CPU).",
        "",
        "| robot | inferred joints, noisy views (px) | exact views (px) | method | converged "
        "| final true error median / p95 (px) | at or below the baseline |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for robot, r in r0["robots"].items():
        inf = r["inference"]
        first = True
        for name, m in r["methods"].items():
            f = m["final_true_error_px"]
            pc = r["paired"].get(name)
            below = f"{100 * pc['at_or_below_baseline']:.0f}%" if pc else "-"
            nv = inf["noisy_views_px"]
            if name == "dvs-learned" and "learned_noisy_views_px" in inf:
                lv = inf["learned_noisy_views_px"]
                head = f"| | learned model: {_f(lv['median'])} / {_f(lv['p95'])} | |"
            elif first:
                head = (f"| {robot} | {_f(nv['median'])} / {_f(nv['p95'])} | "
                        f"{_f(inf['exact_views_px']['median'], 4)} |")
            else:
                head = "| | | |"
            lines.append(f"{head} {name} | {m['converged_count']}/{r['targets']} | {_f(f['median'])} / "
                         f"{_f(f['p95'])} | {below} |")
            first = False
    return "\n".join(lines) + "\n"
