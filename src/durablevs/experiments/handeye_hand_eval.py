"""Eye-in-hand: our metric export of a wrist camera against OpenCV's hand-eye calibration (issue 20), on cells of
the independent generator ``durablevs.sim.zoo_hand``.

``dvs handeye-eval --rig hand [--families ur5 iiwa7 random6] [--cells 20] [--samples 50]
[--out docs/handeye_hand.json] [--json]``

Per cell (family x seed; one hand camera, a board of 4-8 markers fixed in the world, ``samples`` training samples
with 0.4 px noise):

* **ours**: ``learn`` on the pixels and joints (no board geometry, no kinematics, nominal intrinsics ~2 % off as a
  prior), then ``io.export.metric_calibration(model, marker_size)``: the metres come from the printed marker edge.
* **OpenCV**: what users do today (easy_handeye / MoveIt calibration in eye-in-hand mode): the board's geometry
  known exactly, ``cv2.solvePnP`` of the whole board in every sample (SQPnP), the datasheet (true) kinematics of
  the zoo arm, then ``cv2.calibrateHandEye`` (Park's method) for T_flange_cam, and the board's pose in the base as
  the mean over samples of T_base_flange T_flange_cam T_cam_board. Run twice: with the nominal intrinsics the
  dataset holds and with the true ones.

Gauge-free scores against the truth (our learned end-effector frame is not the datasheet flange: its offset along
and roll about the last joint axis are not fixed by images, ``io.export``):

* ``axis_distance_mm``: the error of the optical centre's distance from the last joint axis;
* ``axis_angle_deg``: the error of the angle between the optical axis and the last joint axis;
* ``corner_mm``: every board corner the camera sees at 100 held-out joints, in the camera's frame (the whole chain:
  kinematics, hand-eye and board; the median per cell).

Numbers: ``docs/handeye_hand.json``, rendered by :func:`section`.
"""

from __future__ import annotations

import logging
import statistics
import time

import cv2
import numpy as np

from durablevs.core.geometry import np_dh, np_inv
from durablevs.core.model import DVSModel
from durablevs.core.mounts import world_features
from durablevs.experiments.common import machine_info
from durablevs.io.atomic import write_json_atomic
from durablevs.io.export import MetricCalibration, metric_calibration
from durablevs.learning.learn import learn
from durablevs.sim.zoo import chain_fk
from durablevs.sim.zoo_hand import make_hand_cell

log = logging.getLogger(__name__)
FAMILIES = ("ur5", "iiwa7", "random6")
NOISE = 0.4
HELD_OUT = 100
METRICS = ("axis_distance_mm", "axis_angle_deg", "corner_mm")


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _rotation_mean(Rs: list) -> np.ndarray:
    """The chordal mean of rotation matrices (3, 3)."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R


def opencv_eye_in_hand(cell, ds, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Classic eye-in-hand calibration of camera 0 from ``ds``: K (4,) [fx, fy, cx, cy] given to PnP. Returns
    (T_flange_cam (4, 4), T_base_board (4, 4) (the board frame = the frame of ``cell.p_world``), info)."""
    world = world_features(cell.feature_mount, cell.m)
    board = cell.p_world  # (l, 3) the printed board's geometry, known to the baseline
    Km = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
    T_base_flange = cell.T_world_base @ chain_fk(cell.arm.dh, cell.arm.types, ds.joints)
    R_g2b, t_g2b, R_t2c, t_t2c, used = [], [], [], [], []
    cv2.setNumThreads(1)
    for t in range(len(ds.joints)):
        px = ds.pixels[t, 0, world]
        seen = np.isfinite(px).all(-1)
        if seen.sum() < 6:
            continue
        ok, rv, tv = cv2.solvePnP(board[seen], px[seen].astype(np.float64), Km, np.zeros(5), flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            continue
        ok, rv, tv = cv2.solvePnP(board[seen], px[seen].astype(np.float64), Km, np.zeros(5), rv, tv, True,
                                  cv2.SOLVEPNP_ITERATIVE)
        R_g2b.append(T_base_flange[t, :3, :3].copy())
        t_g2b.append(T_base_flange[t, :3, 3:4].copy())
        R_t2c.append(cv2.Rodrigues(rv)[0])
        t_t2c.append(tv.reshape(3, 1))
        used.append(t)
    if len(used) < 3:
        return np.full((4, 4), np.nan), np.full((4, 4), np.nan), {"views": len(used)}
    R, tr = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=cv2.CALIB_HAND_EYE_PARK)
    X = _T(R, tr)
    boards = [T_base_flange[t] @ X @ _T(R_t2c[i], t_t2c[i]) for i, t in enumerate(used)]
    T_bb = _T(_rotation_mean([B[:3, :3] for B in boards]), np.mean([B[:3, 3] for B in boards], 0))
    return X, T_bb, {"views": len(used)}


def last_axis_numbers(T_base_last: np.ndarray, T_base_cam: np.ndarray) -> tuple[float, float]:
    """Frame of the last joint (its z is the axis, through its origin) and the camera's optical frame, both in the
    same base frame (4, 4) -> (distance of the optical centre from the axis (m), angle between the optical axis and
    the joint axis (deg))."""
    z, o = T_base_last[:3, 2], T_base_last[:3, 3]
    d = T_base_cam[:3, 3] - o
    dist = float(np.linalg.norm(d - (d @ z) * z))
    ang = float(np.degrees(np.arccos(np.clip(T_base_cam[:3, 2] @ z, -1.0, 1.0))))
    return dist, ang


def true_numbers(cell) -> dict:
    """The truth's gauge-free numbers and the held-out board corners in the camera frame."""
    q0 = cell.arm.home[None]
    T_last = cell.T_world_base @ chain_fk(cell.arm.dh[:-1], cell.arm.types[:-1], q0[:, :-1])[0]
    T_cam = cell.T_world_ee(q0)[0] @ cell.T_ee_cam
    d, a = last_axis_numbers(T_last, T_cam)
    return {"axis_distance": d, "axis_angle": a}


def held_out(cell, seed: int) -> dict:
    """HELD_OUT joints from the training distribution, the board corners in the hand camera's frame (T, l, 3) and
    which of them the camera sees (T, l)."""
    q = cell.sample_joints(HELD_OUT, np.random.default_rng(9_000_000 + seed))
    world = world_features(cell.feature_mount, cell.m)
    T_cam_world = cell.camera_poses(q)[:, 0]
    p = np.einsum("tij,lj->tli", T_cam_world[:, :3, :3], cell.p_world) + T_cam_world[:, None, :3, 3]
    seen = np.isfinite(cell.project(q)[:, 0, world]).all(-1)
    return {"q": q, "p_cam": p, "seen": seen}


def _corner_mm(p_est: np.ndarray, ho: dict) -> float:
    e = np.linalg.norm(p_est - ho["p_cam"], axis=-1)[ho["seen"]]
    return float(np.median(e) * 1000) if e.size else float("nan")


def ours_numbers(cal: MetricCalibration, ho: dict) -> dict:
    """Our calibration's gauge-free numbers (base frame of the calibration, metres) and held-out corner error."""
    q0 = ho["q"][:1]
    pm = np.array([x == "P" for x in cal.joint_types])
    L = np_dh(cal.dh[:, 0] + np.where(pm, 0.0, q0[0]), cal.dh[:, 1] + np.where(pm, q0[0], 0.0), cal.dh[:, 2],
              cal.dh[:, 3])  # (n, 4, 4) the metric chain's links at q0
    T_last = cal.T_base_dvs.copy()
    for i in range(cal.n - 1):
        T_last = T_last @ L[i]
    d, a = last_axis_numbers(T_last, cal.cameras_base(q0)[0, 0])
    world = world_features(cal.feature_mount, cal.p_flange.shape[0])
    return {"axis_distance": d, "axis_angle": a, "corner_mm": _corner_mm(cal.corners_cam(ho["q"])[:, 0][:, world], ho)}


def opencv_numbers(cell, X: np.ndarray, T_bb: np.ndarray, ho: dict) -> dict:
    if not np.isfinite(X).all():
        return {"axis_distance": float("nan"), "axis_angle": float("nan"), "corner_mm": float("nan")}
    q0 = cell.arm.home[None]
    T_last = cell.T_world_base @ chain_fk(cell.arm.dh[:-1], cell.arm.types[:-1], q0[:, :-1])[0]
    d, a = last_axis_numbers(T_last, cell.T_world_ee(q0)[0] @ X)
    T_cam_base = np_inv(cell.T_world_ee(ho["q"]) @ X)  # (T, 4, 4)
    T_cam_board = T_cam_base @ T_bb
    p = np.einsum("tij,lj->tli", T_cam_board[:, :3, :3], cell.p_world) + T_cam_board[:, None, :3, 3]
    return {"axis_distance": d, "axis_angle": a, "corner_mm": _corner_mm(p, ho)}


def _scores(est: dict, true: dict) -> dict:
    return {"axis_distance_mm": abs(est["axis_distance"] - true["axis_distance"]) * 1000,
            "axis_angle_deg": abs(est["axis_angle"] - true["axis_angle"]), "corner_mm": est["corner_mm"]}


def run_cell(family: str, seed: int, samples: int = 50, rig: str = "hand", model: DVSModel | None = None) -> dict:
    """One cell: ours (learned, or ``model`` when given) and OpenCV with the nominal and the true intrinsics."""
    cell = make_hand_cell(family, seed, rig=rig)
    ds = cell.dataset(samples, 1000 + seed, NOISE)
    ho = held_out(cell, seed)
    truth = true_numbers(cell)
    row: dict = {"family": family, "seed": seed, "rig": rig, "samples": samples,
                 "marker_size": float(cell.info["marker_size"])}
    t0 = time.perf_counter()
    explains = None
    if model is None:
        res = learn(ds, seed=seed)
        model = res.model
        explains = None if res.fit is None else bool(res.fit.explains)
    row["learn_s"] = time.perf_counter() - t0
    row["explains"] = explains
    cal = metric_calibration(model, float(cell.info["marker_size"]))
    row["ours"] = _scores(ours_numbers(cal, ho), truth)
    for name, K in (("opencv_nominal_K", ds.intrinsics[0]), ("opencv_true_K", cell.K_true[0])):
        X, T_bb, info = opencv_eye_in_hand(cell, ds, K)
        row[name] = _scores(opencv_numbers(cell, X, T_bb, ho), truth)
        row[name]["views"] = info["views"]
    return row


def summarize(rows: list[dict]) -> list[dict]:
    """Per family: the median of each score for ours and both OpenCV runs, and the cells where ours is at least
    as good as OpenCV with the true intrinsics."""
    out = []
    for fam in dict.fromkeys(r["family"] for r in rows):
        rs = [r for r in rows if r["family"] == fam]
        s: dict = {"family": fam, "cells": len(rs)}
        for who in ("ours", "opencv_nominal_K", "opencv_true_K"):
            s[who] = {k: _median([r[who][k] for r in rs]) for k in METRICS}
        s["ours_le_opencv_true_K"] = {k: int(sum(r["ours"][k] <= r["opencv_true_K"][k] for r in rs)) for k in METRICS}
        out.append(s)
    return out


def _median(x: list) -> float:
    x = [v for v in x if np.isfinite(v)]
    return float(statistics.median(x)) if x else float("nan")


def handeye_hand_eval(families=FAMILIES, cells: int = 20, samples: int = 50, rig: str = "hand") -> dict:
    rows = []
    for fam in families:
        for seed in range(cells):
            t0 = time.perf_counter()
            rows.append(run_cell(fam, seed, samples, rig))
            o = rows[-1]["ours"]
            log.info(f"handeye-eval --rig {rig} {fam} seed {seed}: ours {o['corner_mm']:.2f} mm corners, "
                     f"OpenCV {rows[-1]['opencv_true_K']['corner_mm']:.2f} mm ({time.perf_counter() - t0:.0f} s)")
    return {"command": f"dvs handeye-eval --rig {rig} --families {' '.join(families)} --cells {cells} "
                       f"--samples {samples}", "rig": rig, "noise_px": NOISE, "rows": rows,
            "summary": summarize(rows), "machine": machine_info()}


def _f(x: float, fmt: str = ".2f") -> str:
    return "n/a" if not np.isfinite(x) else format(x, fmt)


def section(r: dict) -> str:
    """The markdown section of a results dict (``docs/handeye_hand.json``)."""
    lines = [f"Command: `{r['command']}` ({r['noise_px']} px noise; one hand camera, a board of 4-8 markers; "
             "OpenCV: SQPnP of the known board per sample, the datasheet kinematics, `cv2.calibrateHandEye` "
             "(Park)). Medians over the cells; lower is better.", "",
             "| arm | cells | who | optical centre to last axis (mm) | optical axis to last axis (deg) | "
             "held-out board corners in the camera (mm) |", "| --- | ---: | --- | ---: | ---: | ---: |"]
    names = {"ours": "ours (learned, no board geometry, no kinematics)", "opencv_nominal_K": "OpenCV, nominal K",
             "opencv_true_K": "OpenCV, true K"}
    for s in r["summary"]:
        for who, label in names.items():
            v = s[who]
            lines.append(f"| {s['family']} | {s['cells']} | {label} | {_f(v['axis_distance_mm'])} | "
                         f"{_f(v['axis_angle_deg'], '.3f')} | {_f(v['corner_mm'])} |")
    lines += ["", "Cells where ours is at least as good as OpenCV with the true intrinsics:", ""]
    for s in r["summary"]:
        w = s["ours_le_opencv_true_K"]
        lines.append(f"- {s['family']}: centre-to-axis {w['axis_distance_mm']}/{s['cells']}, axis angle "
                     f"{w['axis_angle_deg']}/{s['cells']}, corners {w['corner_mm']}/{s['cells']}")
    return "\n".join(lines) + "\n"


def save(r: dict, path: str) -> None:
    write_json_atomic(path, r)
