"""Wrist-camera PyBullet cells (issue 20, "Must show": learned / true geometry <= 1.1): the data and the geometry.

``dvs wrist-eval [--envs xarm6 panda] [--fixed-cameras 0] [--samples 50] [--test-samples 20] [--seeds 0]
[--no-learn] [--json] [--out docs/eye_in_hand_pybullet.json]``.

Index letters: T samples, c cameras, m features, K_w board markers.

Per cell (``sim.pybullet.wrist``: TinyRenderer images of the hand camera, OpenCV's ArUco detector):

* the data: detection error against the analytic projection of the true geometry (the detector's noise floor,
  in-view corners), the detection rate in view, board markers seen per sample, redrawn draws, and the spread of
  the views (camera-to-board distance, angle between the optical axis and the board's normal);
* the geometry (when the learner handles a hand camera): the learned model's held-out pixel error over the
  floor (the true geometry's error on the same detections), and learned / true ratios of lengths that do not
  depend on the gauge, after fixing the scale by one known length (the printed marker side, ``board side``):
  the distances between the board's marker centres (median and worst pair), the hand camera's distance to the
  board's centroid at home, the camera's distance to the last joint axis (the hand-eye lever) and the board
  centroid's distance to the first joint axis; the focal lengths' ratio. Every ratio is reported as
  max(r, 1 / r) so that 1.1 means 10 % either way. Pass: every ratio <= ``PASS_RATIO``.

Rows run one after the other in this process (run with ``nice``); ``--out`` is written atomically;
:func:`section` renders the JSON as markdown.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.core.kernels import ModelArrays, fk
from durablevs.core.metrics import error_stats
from durablevs.core.mounts import parse_camera_mount, parse_feature_mount
from durablevs.experiments.common import machine_info
from durablevs.io.dataset import Dataset
from durablevs.learning.learn import learn
from durablevs.sim.pybullet.wrist import WristCameraCell, collect_wrist_dataset
from durablevs.vision.markers import CORNERS_PER_MARKER

log = logging.getLogger(__name__)
PASS_RATIO = 1.1
ENVS = ("xarm6", "panda")
COMMAND = ("dvs wrist-eval --envs xarm6 panda --seeds 0 --samples 50 --test-samples 20 "
           "--out docs/eye_in_hand_pybullet.json")


# ---------------------------------------------------------------------------------------------------
# the data


def data_stats(d: dict) -> dict:
    """Detection noise and coverage of a wrist-camera collection ``d`` (``collect_wrist_dataset`` keys)."""
    px, tp = d["pixels"], d["true_pixels"]
    both = np.isfinite(px).all(-1) & np.isfinite(tp).all(-1)
    e = np.linalg.norm(px - tp, axis=-1)[both]
    vis = np.isfinite(tp).all(-1)
    fm = str(d["feature_mount"])
    w = np.array([ch == "W" for ch in fm])
    seen = np.isfinite(px[:, 0]).all(-1)[:, w].reshape(px.shape[0], -1, CORNERS_PER_MARKER).all(-1)
    T_world_cam = d["true_T_world_ee"] @ d["true_T_ee_cam"]  # (T, 4, 4)
    centre = d["board_corners_world"].mean(0)
    dist = np.linalg.norm(T_world_cam[:, :3, 3] - centre, axis=1)
    ang = np.degrees(np.arccos(np.clip(-T_world_cam[:, 2, 2], -1, 1)))  # optical axis vs the board's normal -z
    rate = float((np.isfinite(px).all(-1) & vis).sum() / max(vis.sum(), 1))
    # the detector's systematic part: how far detected corners sit outside (+) or inside (-) the true square,
    # radially from the true marker centre (a shrunken square is a scale bias no noise model averages away)
    T_, c_ = px.shape[:2]
    quad_d = px.reshape(T_, c_, -1, CORNERS_PER_MARKER, 2)
    quad_t = tp.reshape(quad_d.shape)
    centre_t = quad_t.mean(3, keepdims=True)
    r_t = np.linalg.norm(quad_t - centre_t, axis=-1)
    r_d = np.linalg.norm(quad_d - centre_t, axis=-1)
    ok = np.isfinite(r_t) & np.isfinite(r_d)
    return {
        "detection_error_px": {"mean": float(e.mean()), "median": float(np.median(e)),
                               "p95": float(np.percentile(e, 95)), "max": float(e.max()), "count": int(e.size)},
        "detection_rate_in_view": rate,
        "radial_bias_px": float((r_d - r_t)[ok].mean()),
        "radial_bias_relative": float(((r_d - r_t) / r_t)[ok].mean()),
        "board_markers_seen": {"min": int(seen.sum(1).min()), "median": float(np.median(seen.sum(1))),
                               "max": int(seen.sum(1).max()), "of": int(seen.shape[1])},
        "redrawn": int(d["redrawn"]),
        "samples": int(px.shape[0]),
        "camera_to_board_m": {"min": float(dist.min()), "max": float(dist.max())},
        "view_angle_deg": {"min": float(ang.min()), "max": float(ang.max())},
    }


# ---------------------------------------------------------------------------------------------------
# the geometry of a learned model


def mounted_pixels(T_world_ee: np.ndarray, p_ee: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray,
                   camera_mount: str, feature_mount: str, dist: np.ndarray | None = None) -> np.ndarray:
    """(T, c, m, 2) pixels of a mounted rig by ``cv2.projectPoints`` (an evaluation projection, independent of
    the model's kernels). T_world_ee (T, 4, 4); p_ee (m, 3) in the ee frame (E rows) or the world (W rows);
    T_cam_world (c, 4, 4) T_cam_world (W cameras) or T_cam_ee (H cameras); K (c, 4); dist (c, 8) or None.
    NaN behind a camera."""
    import cv2

    T, c, m = T_world_ee.shape[0], K.shape[0], p_ee.shape[0]
    world = np.array([ch == "W" for ch in feature_mount])
    out = np.full((T, c, m, 2), np.nan)
    for t in range(T):
        p_world = np.where(world[:, None], p_ee, p_ee @ T_world_ee[t, :3, :3].T + T_world_ee[t, :3, 3])
        for k in range(c):
            Tc = T_cam_world[k] @ np_inv(T_world_ee[t]) if camera_mount[k] == "H" else T_cam_world[k]
            z = p_world @ Tc[2, :3] + Tc[2, 3]
            fx, fy, cx, cy = K[k]
            Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
            d = np.zeros(8) if dist is None else np.asarray(dist[k], dtype=np.float64)
            uv = cv2.projectPoints(p_world, cv2.Rodrigues(Tc[:3, :3])[0], Tc[:3, 3].copy(), Km, d)[0].reshape(-1, 2)
            out[t, k] = np.where((z > 1e-6)[:, None], uv, np.nan)
    return out


def joint_axis_line(fk, q: np.ndarray, j: int, delta: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(point (3,), unit direction (3,)) of revolute joint j's axis in the world at joints q (n,), from the motion
    of the end effector when joint j alone turns by ``delta`` (convention-free). fk: q (B, n) -> (B, 4, 4)."""
    from scipy.spatial.transform import Rotation

    dq = np.zeros_like(q)
    dq[j] = delta
    T0, T1 = fk(np.stack([q, q + dq]))
    M = T1 @ np_inv(T0)
    w = Rotation.from_matrix(M[:3, :3]).as_rotvec()
    w /= np.linalg.norm(w)
    point = np.linalg.lstsq(np.eye(3) - M[:3, :3], M[:3, 3], rcond=None)[0]
    return point, w


def _line_distance(x: np.ndarray, point: np.ndarray, w: np.ndarray) -> float:
    return float(np.linalg.norm(np.cross(x - point, w)))


def geometry(fk, p_ee, K, T_cam_world, camera_mount: str, feature_mount: str, home: np.ndarray) -> dict:
    """Gauge-free lengths (metres or model units) of a rig whose camera 0 is a hand camera: the marker side of
    the board, marker-centre distances, camera 0 to the board centroid at home, camera 0 to the last joint axis,
    the board centroid to the first joint axis; and the focal lengths (c, 2)."""
    world = np.array([ch == "W" for ch in feature_mount])
    if camera_mount[0] != "H" or not world.any():
        raise DVSError("the wrist geometry needs camera 0 on the hand and features on the board")
    board = p_ee[world].reshape(-1, CORNERS_PER_MARKER, 3)
    side = float(np.linalg.norm(board - np.roll(board, 1, axis=1), axis=-1).mean())
    centres = board.mean(1)
    i, j = np.triu_indices(len(centres), 1)
    pair = np.linalg.norm(centres[i] - centres[j], axis=1)
    T_world_ee = fk(home[None])[0]
    cam = (T_world_ee @ np_inv(T_cam_world[0]))[:3, 3]
    last = joint_axis_line(fk, home, len(home) - 1)
    first = joint_axis_line(fk, home, 0)
    centroid = centres.mean(0)
    return {"side": side, "pairs": pair, "cam_to_board": float(np.linalg.norm(cam - centroid)),
            "cam_to_last_axis": _line_distance(cam, *last), "board_to_first_axis": _line_distance(centroid, *first),
            "focal": np.asarray(K)[:, :2]}


def geometry_ratios(learned: dict, true: dict) -> dict:
    """learned / true ratios as max(r, 1 / r), the learned lengths scaled so that the board's marker side is true."""
    s = true["side"] / learned["side"]

    def sym(r):
        r = np.asarray(r, dtype=np.float64)
        return np.maximum(r, 1.0 / r)

    pairs = sym(s * learned["pairs"] / true["pairs"])
    return {
        "scale_m_per_unit": float(s),
        "board_pairs_median": float(np.median(pairs)),
        "board_pairs_worst": float(pairs.max()),
        "cam_to_board": float(sym(s * learned["cam_to_board"] / true["cam_to_board"])),
        "cam_to_last_axis": float(sym(s * learned["cam_to_last_axis"] / true["cam_to_last_axis"])),
        "board_to_first_axis": float(sym(s * learned["board_to_first_axis"] / true["board_to_first_axis"])),
        "focal_worst": float(sym(learned["focal"] / true["focal"]).max()),
        "true_cam_to_last_axis_m": float(true["cam_to_last_axis"]),
        "true_cam_to_board_m": float(true["cam_to_board"]),
    }


def mounted_dataset(d: dict) -> Dataset:
    """The training Dataset of a wrist collection (``collect_wrist_dataset`` keys), with its mounts."""
    c, m = d["pixels"].shape[1:3]
    return Dataset(d["joints"], d["pixels"], d["image_size"], d["intrinsics"], d["actions"],
                   camera_mount=parse_camera_mount(str(d["camera_mount"]), c, "camera_mount"),
                   feature_mount=parse_feature_mount(str(d["feature_mount"]), m, "feature_mount"))


def learn_geometry(cell: WristCameraCell, tr: dict, te: dict) -> dict:
    """Learn on ``tr`` and measure the geometry and the held-out error on ``te`` (see the module docstring)."""
    t = time.perf_counter()
    res = learn(mounted_dataset(tr))
    out = measure_geometry(cell, res.model, tr, te)
    out["learn_s"] = time.perf_counter() - t
    out["fit"] = str(getattr(res, "fit", ""))[:200]
    return out


def learned_pixels(model, joints: np.ndarray, camera_mount: str, feature_mount: str) -> np.ndarray:
    """(T, c, m, 2) pixels of a learned model at joints (T, n) through ``mounted_pixels``."""
    P = model.params()
    A = ModelArrays.from_model(model)
    return mounted_pixels(fk(A, np.asarray(joints, dtype=np.float64)), P.p_ee.numpy(), P.K.numpy(),
                          P.T_cam_world.numpy(), camera_mount, feature_mount,
                          None if P.dist is None else P.dist.numpy())


def measure_geometry(cell: WristCameraCell, model, tr: dict, te: dict) -> dict:
    """Held-out error over the floor on ``te`` and learned / true geometry ratios of a learned ``model``."""
    cm = getattr(model, "camera_mount", None) or "W" * tr["pixels"].shape[1]
    fm = getattr(model, "feature_mount", None) or "E" * tr["pixels"].shape[2]
    if cm != str(tr["camera_mount"]) or fm != str(tr["feature_mount"]):
        raise DVSError(f"the learned model's mounts {cm!r} / {fm!r} are not the data's")
    P = model.params()
    A = ModelArrays.from_model(model)

    def fk_learned(q):
        return fk(A, np.asarray(q, dtype=np.float64))

    ours = error_stats(learned_pixels(model, te["joints"], cm, fm), te["pixels"])
    floor = error_stats(te["true_pixels"], te["pixels"])
    learned = geometry(fk_learned, P.p_ee.numpy(), P.K.numpy(), P.T_cam_world.numpy(), cm, fm, cell.home)
    truth = cell.true_params()
    true = geometry(lambda q: np.stack([true_fk(cell, x) for x in q]), truth["true_p_ee"], truth["true_intrinsics"],
                    truth["true_T_cam_world"], cm, fm, cell.home)
    ratios = geometry_ratios(learned, true)
    ratios["heldout_over_floor"] = float(ours["mean"] / floor["mean"])
    worst = max(v for k, v in ratios.items() if k not in ("scale_m_per_unit",) and not k.startswith("true_"))
    return {"heldout_px": ours["mean"], "floor_px": floor["mean"], "ratios": ratios, "worst_ratio": worst,
            "pass": bool(worst <= PASS_RATIO)}


def true_fk(cell: WristCameraCell, q: np.ndarray) -> np.ndarray:
    """T_world_ee (4, 4) of the cell at joints q (n,), its state left as it was."""
    keep = cell.read_joints()
    cell.command_joints(q)
    try:
        return cell.T_world_ee()
    finally:
        cell.command_joints(keep)


# ---------------------------------------------------------------------------------------------------
# rows


def run_cell(env: str, seed: int = 0, samples: int = 50, test_samples: int = 20, fixed_cameras: int = 0,
             learn_too: bool = True) -> dict:
    """One wrist cell: collect, data statistics, and (``learn_too``) the learned geometry."""
    t = time.perf_counter()
    with WristCameraCell(env, fixed_cameras=fixed_cameras, seed=seed) as cell:
        tr = collect_wrist_dataset(cell, samples, seed=seed)
        te = collect_wrist_dataset(cell, test_samples, seed=seed + 1000)
        row: dict = {"env": env, "seed": seed, "fixed_cameras": fixed_cameras, "camera_mount": cell.camera_mount,
                     "samples": samples, "test_samples": test_samples, "board_markers": len(cell.board_ids),
                     "board_distance_home_m": cell.board_distance, "collect_s": time.perf_counter() - t,
                     "data": data_stats(tr)}
        if learn_too:
            try:
                row["learned"] = learn_geometry(cell, tr, te)
            except Exception as ex:  # a cell the learner cannot do is a row, not a crash
                row["learned"] = {"error": f"{type(ex).__name__}: {str(ex)[:300]}", "pass": False}
    log.info(f"{env} seed {seed}: {_row_line(row)}")
    return row


def run(envs=ENVS, seeds=(0,), samples: int = 50, test_samples: int = 20, fixed_cameras: int = 0,
        learn_too: bool = True, out: str = "docs/eye_in_hand_pybullet.json") -> dict:
    rows = [run_cell(e, s, samples, test_samples, fixed_cameras, learn_too) for e in envs for s in seeds]
    learned = [r["learned"] for r in rows if "learned" in r]
    command = (f"dvs wrist-eval --envs {' '.join(envs)} --seeds {' '.join(str(s) for s in seeds)} --samples {samples} "
               f"--test-samples {test_samples}" + (f" --fixed-cameras {fixed_cameras}" if fixed_cameras else "")
               + ("" if learn_too else " --no-learn") + f" --out {out}")
    return {"command": command, "pass_ratio": PASS_RATIO, "rows": rows,
            "passed": sum(bool(x.get("pass")) for x in learned), "learned_cells": len(learned),
            "machine": machine_info()}


def _row_line(r: dict) -> str:
    d = r["data"]
    s = (f"detection {d['detection_error_px']['median']:.3f} px median, board markers seen "
         f"{d['board_markers_seen']['min']}-{d['board_markers_seen']['max']} of {d['board_markers_seen']['of']}")
    lr = r.get("learned")
    if lr:
        s += f"; learned: {lr['error']}" if "error" in lr else f"; worst ratio {lr['worst_ratio']:.3f}"
    return s


def section(res: dict) -> str:
    """Markdown of a ``run`` result (docs/eye_in_hand_pybullet.json)."""
    out = ["### Wrist-camera PyBullet cells", "",
           f"Command: `{res['command']}`. The hand camera rides on "
           "the flange, a board of ArUco markers lies on the table; images by TinyRenderer, corners by OpenCV's "
           "ArUco detector.", "",
           "| robot | seed | rig | samples | detection error median / p95 (px) | radial bias (px, %) | rate in view | "
           "board markers seen | camera to board (m) | view angle (deg) | redrawn |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["rows"]:
        d = r["data"]
        b = d["board_markers_seen"]
        bias = (f"{d['radial_bias_px']:+.3f}, {100 * d['radial_bias_relative']:+.2f}" if "radial_bias_px" in d
                else "-")
        out.append(f"| {r['env']} | {r.get('seed', 0)} | {r['camera_mount']} | {r['samples']} | "
                   f"{d['detection_error_px']['median']:.3f} / "
                   f"{d['detection_error_px']['p95']:.3f} | {bias} | {d['detection_rate_in_view']:.1%} | "
                   f"{b['min']}-{b['max']} "
                   f"of {b['of']} | {d['camera_to_board_m']['min']:.2f}-{d['camera_to_board_m']['max']:.2f} | "
                   f"{d['view_angle_deg']['min']:.0f}-{d['view_angle_deg']['max']:.0f} | {d['redrawn']} |")
    learned = [r for r in res["rows"] if "learned" in r]
    if learned:
        out += ["", f"Learned / true geometry (scale fixed by the printed marker side; max(r, 1/r); pass <= "
                    f"{res['pass_ratio']}): {res['passed']}/{res['learned_cells']} cells pass.", "",
                "| robot | seed | held-out / floor | board distances median / worst | camera to board | camera to last "
                "axis | board to first axis | focal | worst | pass |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in learned:
            lr = r["learned"]
            if "error" in lr:
                out.append(f"| {r['env']} | {r.get('seed', 0)} | not learned: {lr['error'][:120]} | | | | | | | no |")
                continue
            x = lr["ratios"]
            out.append(f"| {r['env']} | {r.get('seed', 0)} | {x['heldout_over_floor']:.3f} "
                       f"({lr['heldout_px']:.3f} / {lr['floor_px']:.3f} "
                       f"px) | {x['board_pairs_median']:.3f} / {x['board_pairs_worst']:.3f} | "
                       f"{x['cam_to_board']:.3f} | "
                       f"{x['cam_to_last_axis']:.3f} | {x['board_to_first_axis']:.3f} | {x['focal_worst']:.3f} | "
                       f"{lr['worst_ratio']:.3f} | {'yes' if lr['pass'] else 'no'} |")
        secs = [r["learned"]["learn_s"] for r in learned if "learn_s" in r["learned"]]
        if secs:
            out += ["", f"Learning took {min(secs):.0f}-{max(secs):.0f} s per cell (collection included in "
                        f"neither; timings on a shared, loaded machine). Held-out / floor: the learned model's mean "
                        "error on the held-out views over the true geometry's on the same detections."]
    return "\n".join(out) + "\n"


def demo_section(res: dict) -> str:
    """Markdown of docs/eye_in_hand_pybullet_demo.json (``dvs demo --hand-camera`` runs, timed)."""
    out = ["### `dvs demo --hand-camera`", "", res["what"] + ".", "",
           "| command | wall (s) | learning (s) | held-out learned / true geometry (px) | worst geometry ratio | "
           "target views reached | median final error (px) |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in res["runs"]:
        s = r["summary"]
        t, sv = s["test_error"], s.get("servo", {})
        geo = s.get("geometry", {})
        out.append(f"| `{r['command']}` | {r['wall_s']:.0f} | {s.get('learn_seconds', float('nan')):.1f} | "
                   f"{t.get('learned_mean', float('nan')):.3f} / {t['true_geometry_mean']:.3f} | "
                   f"{geo.get('worst_ratio', float('nan')):.3f} | {sv.get('converged', 0)}/{sv.get('targets', 0)} | "
                   f"{sv.get('median_final_px', float('nan')):.3f} |")
    return "\n".join(out) + "\n"
