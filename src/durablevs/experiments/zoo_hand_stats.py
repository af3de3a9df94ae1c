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

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.io.atomic import atomic_write, write_json_atomic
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
    if cell.c > 1:
        out["fixed_sees_board_share"] = float(seen[:, 1, cell.k:].any(-1).mean())
    return out


def run(robots=("ur5", "iiwa7", "random6"), cells: int = 20, samples: int = 50) -> dict:
    rows = []
    for robot in robots:
        for rig in ("hand", "mixed"):
            for seed in range(cells):
                rows.append(cell_stats(robot, rig, seed, samples))
            log.info("%s %s: %d cells", robot, rig, cells)
    probe = make_hand_cell(robots[0], 0)
    return {"command": COMMAND, "robots": list(robots), "cells": cells, "samples": samples,
            "view_cone_deg": probe.view_cone, "edge_share": probe.edge_share, "rows": rows}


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
                        "fixed_sees_board_share_median": (float(np.median([r["fixed_sees_board_share"] for r in rs]))
                                                          if rig == "mixed" else None)})
    return out


def section(d: dict) -> str:
    """The README paragraph about the synthetic eye-in-hand / mixed cells, with the measured table."""
    lines = [
        "**Synthetic eye-in-hand cells** (`durablevs.sim.zoo_hand`, `dvs synth --rig hand|mixed`). Like the zoo, "
        "they are generated without the model: the zoo's numpy DH chain and `cv2.projectPoints`. `hand`: one "
        "camera on the flange (3-10 cm off, optical axis within 20 deg of the tool axis, 500-1000 px focal length) "
        "and a board of 4-8 square markers (3-6 cm, one plane, 25 x 25 cm) fixed in the world 0.3-0.7 m ahead "
        "of the camera at home (`camera_mount` `H`, `feature_mount` `W...`). `mixed` adds markers on the flange "
        "and one fixed camera 0.6-2 m away (`HW`, `E...W...`: flange markers first); the fixed camera also sees "
        "the board where it is in view. Samples keep the board 0.25-0.9 m in front of the hand camera with at "
        f"least 2 markers fully in the image; half of them come from viewpoints on a {d['view_cone_deg']:.0f} deg "
        f"cone about the board normal ({100 * d['edge_share']:.0f} % of those aimed 8-18 cm off the board centre: "
        "the board at the image edge), half from joint draws around home. `HandCell.true_arrays()` gives the "
        "truth in the mount convention, `HandCell.target_views` servo targets.",
        "",
        f"Measured over {d['cells']} cells per robot and rig, {d['samples']} samples each (`{d['command']}`):",
        "",
        "| robot | rig | view span, narrower axis (median / worst) | rotation std, least axis | markers seen "
        "(min / median) | board at the edge | board distance | fixed camera sees the board |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in summary(d):
        fb = "-" if s["fixed_sees_board_share_median"] is None else f"{100 * s['fixed_sees_board_share_median']:.0f} %"
        lines.append(
            f"| {s['robot']} | {s['rig']} | {s['view_span_min_axis_median_deg']:.0f} / "
            f"{s['view_span_min_axis_worst_deg']:.0f} deg | {s['rotation_std_min_axis_median_deg']:.1f} deg | "
            f"{s['board_markers_seen_min']} / {s['board_markers_seen_median']:.0f} | "
            f"{100 * s['edge_share_median']:.0f} % | {s['distance_range_m'][0]:.2f}-{s['distance_range_m'][1]:.2f} m | "
            f"{fb} |")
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
