"""What the eye-in-hand / mixed zoo cells (``durablevs.sim.zoo_hand``) look like, measured over many cells.

``python -m durablevs.experiments.zoo_hand_stats [--robots ur5 iiwa7 random6] [--cells 20] [--samples 50]
[--out docs/eye_in_hand_hzoo.json] [--md docs/readme_hzoo.md]``

Per cell (robot x rig x seed; ``samples`` samples of ``HandCell.dataset``): the span (max - min) of the angles at
which the hand camera sees the board (board frame, about its two in-plane axes), the std of the hand camera's
rotation about its three axes, the board distance range, the board markers the hand camera sees per sample (min and
median), the share of samples whose board centre projects into the outer quarter of the image (hard cases at the
edge of the view), the observed share per camera, and for mixed rigs the share of samples where the fixed camera
also sees board markers. Rendered by :func:`section` (the README paragraph of the cells).
"""

from __future__ import annotations

import argparse
import logging

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.sim import zoo_hand
from durablevs.sim.zoo_hand import make_hand_cell

log = logging.getLogger(__name__)
COMMAND = "python -m durablevs.experiments.zoo_hand_stats --out docs/eye_in_hand_hzoo.json --md docs/readme_hzoo.md"


def cell_stats(robot: str, rig: str, seed: int, samples: int) -> dict:
    cell = make_hand_cell(robot, seed, rig)
    ds = cell.dataset(samples, seed)
    q = ds.joints
    assert q is not None
    true_px = ds.extra["true_pixels"]
    d = cell.view_directions(q)
    ax, ay = np.degrees(np.arctan2(d[:, 0], d[:, 2])), np.degrees(np.arctan2(d[:, 1], d[:, 2]))
    T_cam_world = cell.camera_poses(q)[:, 0]
    R = T_cam_world[:, :3, :3]
    rv = Rotation.from_matrix(R @ R[0].T).as_rotvec()
    ctr = np.einsum("tij,j->ti", R, cell.board_centre) + T_cam_world[:, :3, 3]
    fx, fy, cx, cy = cell.K_true[0]
    W, H = cell.image_size[0]
    u, v = fx * ctr[:, 0] / ctr[:, 2] + cx, fy * ctr[:, 1] / ctr[:, 2] + cy
    edge = (np.abs(u - W / 2) > 0.25 * W) | (np.abs(v - H / 2) > 0.25 * H)
    nb = cell.p_world.shape[0] // 4
    seen = np.isfinite(true_px[..., 0])
    board_seen = seen[:, 0, cell.k:].reshape(samples, nb, 4).all(-1).sum(-1)
    out = {"robot": robot, "rig": rig, "seed": seed, "n": cell.n, "m": cell.m, "c": cell.c, "board_markers": nb,
           "view_span_deg": [float(np.ptp(ax)), float(np.ptp(ay))],
           "rotation_std_deg": np.degrees(rv.std(0)).tolist(),
           "board_distance_m": [float(np.linalg.norm(ctr, axis=1).min()), float(np.linalg.norm(ctr, axis=1).max())],
           "board_markers_seen_min": int(board_seen.min()), "board_markers_seen_median": float(np.median(board_seen)),
           "edge_share": float(edge.mean()), "observed_share": seen.mean((0, 2)).tolist()}
    assert ds.pixels is not None and ds.intrinsics is not None
    for key, K in (("true", cell.K_true[0]), ("nominal", ds.intrinsics[0])):
        out[f"opencv_handeye_{key}_K"] = opencv_handeye_error(cell, q, ds.pixels[:, 0], K)
    if cell.c > 1:
        out["fixed_sees_board_share"] = float(seen[:, 1, cell.k:].any(-1).mean())
    return out


def opencv_handeye_error(cell, q: np.ndarray, px: np.ndarray, K: np.ndarray) -> dict:
    """The classic pipeline on the hand camera's pixels px (T, m, 2): per-sample ``cv2.solvePnP`` of the board
    with intrinsics K (4,) (no distortion), then ``cv2.calibrateHandEye`` (Tsai) with the true flange poses.
    Returns its T_ee_cam error: rotation (deg) and translation (mm)."""
    fx, fy, cx, cy = K
    Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    T_world_ee = cell.T_world_ee(q)
    R_t, t_t, R_g, t_g = [], [], [], []
    for i in range(len(q)):
        ok = np.isfinite(px[i, cell.k:, 0])
        if ok.sum() < 8:
            continue
        good, rv, tv = cv2.solvePnP(cell.p_world[ok], px[i, cell.k:][ok], Km, None)
        if good:
            R_t.append(cv2.Rodrigues(rv)[0])
            t_t.append(tv.ravel())
            R_g.append(T_world_ee[i, :3, :3])
            t_g.append(T_world_ee[i, :3, 3])
    R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t)
    dR = Rotation.from_matrix(R.T @ cell.T_ee_cam[:3, :3]).magnitude()
    dt = np.linalg.norm(t.ravel() - cell.T_ee_cam[:3, 3])
    return {"rotation_deg": float(np.degrees(dR)), "translation_mm": float(1000 * dt)}


def run(robots=("ur5", "iiwa7", "random6"), cells: int = 20, samples: int = 50) -> dict:
    rows = []
    for robot in robots:
        for rig in ("hand", "mixed"):
            for seed in range(cells):
                rows.append(cell_stats(robot, rig, seed, samples))
            log.info("%s %s: %d cells", robot, rig, cells)
    return {"command": COMMAND, "robots": list(robots), "cells": cells, "samples": samples,
            "generator": generator(robots[0]), "rows": rows}


def generator(robot: str = "ur5") -> dict:
    """The generator's ranges (sim/zoo_hand.py constants and HandCell defaults)."""
    probe = make_hand_cell(robot, 0)
    names = ("CAMERA_OFFSET", "CAMERA_TILT", "HAND_FOCAL", "BOARD_MARKERS", "MARKER_SIZE", "BOARD_SIDE",
             "HOME_DISTANCE", "FIXED_DISTANCE", "EDGE_SHIFT")
    out = {k.lower(): getattr(zoo_hand, k) for k in names}
    out.update(view_cone_deg=probe.view_cone, edge_share=probe.edge_share, max_view_angle_deg=probe.max_view_angle,
               board_distance=list(probe.board_distance), min_board_markers=probe.min_board_markers,
               min_depth=probe.min_depth)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def summary(d: dict) -> list[dict]:
    """Per robot x rig: medians / minima over the cells."""
    out = []
    for robot in d["robots"]:
        for rig in ("hand", "mixed"):
            rs = [r for r in d["rows"] if r["robot"] == robot and r["rig"] == rig]
            span = np.array([min(r["view_span_deg"]) for r in rs])
            rot = np.array([min(r["rotation_std_deg"]) for r in rs])
            out.append({"robot": robot, "rig": rig, "cells": len(rs),
                        "view_span_min_axis_median_deg": float(np.median(span)),
                        "view_span_min_axis_worst_deg": float(span.min()),
                        "rotation_std_min_axis_median_deg": float(np.median(rot)),
                        "board_markers_seen_min": int(min(r["board_markers_seen_min"] for r in rs)),
                        "board_markers_seen_median": float(np.median([r["board_markers_seen_median"] for r in rs])),
                        "edge_share_median": float(np.median([r["edge_share"] for r in rs])),
                        "distance_range_m": [float(min(r["board_distance_m"][0] for r in rs)),
                                             float(max(r["board_distance_m"][1] for r in rs))],
                        "opencv_handeye_true_K_median": {
                            k: float(np.median([r["opencv_handeye_true_K"][k] for r in rs]))
                            for k in ("rotation_deg", "translation_mm")},
                        "opencv_handeye_nominal_K_median": {
                            k: float(np.median([r["opencv_handeye_nominal_K"][k] for r in rs]))
                            for k in ("rotation_deg", "translation_mm")},
                        "fixed_sees_board_share_median": (float(np.median([r["fixed_sees_board_share"] for r in rs]))
                                                          if rig == "mixed" else None)})
    return out


def section(d: dict) -> str:
    """The README paragraph about the synthetic eye-in-hand / mixed cells, with the measured table."""
    g = d["generator"]

    def cm(r) -> str:
        return f"{100 * r[0]:.0f}-{100 * r[1]:.0f} cm"

    def m(r) -> str:
        return f"{r[0]:g}-{r[1]:g} m"

    lines = [
        "**Synthetic eye-in-hand cells** (`durablevs.sim.zoo_hand`, `dvs synth --rig hand|mixed`). Like the zoo, "
        "they are generated without the model: the zoo's numpy DH chain and `cv2.projectPoints`. `hand`: one "
        f"camera on the flange ({cm(g['camera_offset'])} off, optical axis within {g['camera_tilt']:g} deg of the "
        f"tool axis, {g['hand_focal'][0]:.0f}-{g['hand_focal'][1]:.0f} px focal length) and a board of "
        f"{g['board_markers'][0]}-{g['board_markers'][1]} square markers ({cm(g['marker_size'])}, one plane, "
        f"{100 * g['board_side']:.0f} x {100 * g['board_side']:.0f} cm) fixed in the world "
        f"{m(g['home_distance'])} ahead of the camera at home (`camera_mount` `H`, `feature_mount` `W...`). "
        f"`mixed` adds markers on the flange and one fixed camera {m(g['fixed_distance'])} away (`HW`, "
        "`E...W...`: flange markers first); the fixed camera also sees the board where it is in view. Samples keep "
        f"the board {m(g['board_distance'])} in front of the hand camera with at least {g['min_board_markers']} "
        f"markers fully in the image (a marker counts when its 4 corners are in the image, more than "
        f"{g['min_depth']:g} m ahead and it faces the camera within {g['max_view_angle_deg']:g} deg); half of them "
        f"come from viewpoints on a {g['view_cone_deg']:g} deg cone about the board normal "
        f"({100 * g['edge_share']:.0f} % of those aimed {cm(g['edge_shift'])} off the board centre: the board at "
        "the image edge), half from joint draws around home. `HandCell.true_arrays()` gives the truth in the mount "
        "convention, `HandCell.target_views` servo targets.",
        "",
        f"Measured over {d['cells']} cells per robot and rig, {d['samples']} samples each (`{d['command']}`):",
        "",
        "| robot | rig | view span, narrower axis (median / worst) | rotation std, least axis | markers seen "
        "(min / median) | board at the edge | board distance | fixed camera sees the board | OpenCV hand-eye, "
        "true K / nominal K |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    def he(e) -> str:
        return f"{e['rotation_deg']:.2f} deg, {e['translation_mm']:.1f} mm"

    for s in summary(d):
        fb = "-" if s["fixed_sees_board_share_median"] is None else f"{100 * s['fixed_sees_board_share_median']:.0f} %"
        lines.append(
            f"| {s['robot']} | {s['rig']} | {s['view_span_min_axis_median_deg']:.0f} / "
            f"{s['view_span_min_axis_worst_deg']:.0f} deg | {s['rotation_std_min_axis_median_deg']:.1f} deg | "
            f"{s['board_markers_seen_min']} / {s['board_markers_seen_median']:.0f} | "
            f"{100 * s['edge_share_median']:.0f} % | {s['distance_range_m'][0]:.2f}-{s['distance_range_m'][1]:.2f} m | "
            f"{fb} | {he(s['opencv_handeye_true_K_median'])} / {he(s['opencv_handeye_nominal_K_median'])} |")
    lines += ["", "The last column is the classic pipeline on the same pixels (median over the cells): per-sample "
              "`cv2.solvePnP` of the board, then `cv2.calibrateHandEye` (Tsai) with the true flange poses; its "
              "T_ee_cam error (rotation, translation) with the true intrinsics and with the nominal ones (~2 % off) "
              "a dataset holds. It says the views are diverse enough for hand-eye calibration, and what a "
              "calibrated pipeline loses to the nominal intrinsics."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", nargs="+", default=["ur5", "iiwa7", "random6"])
    p.add_argument("--cells", type=int, default=20)
    p.add_argument("--samples", type=int, default=50)
    p.add_argument("--out", default="docs/eye_in_hand_hzoo.json")
    p.add_argument("--md", default=None, help="also write section() here")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    d = run(tuple(a.robots), a.cells, a.samples)
    write_json_atomic(a.out, d)
    if a.md:
        text = section(d)
        atomic_write(a.md, lambda f: f.write(text), "w", ".md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
