"""``dvs demo --hand-camera``: collect with a PyBullet wrist camera, learn, servo to target views, one PNG.

    dvs demo --hand-camera [--env xarm6|panda] [--samples 50] [--test-samples 20] [--targets 3] [--seed 0]
             [--out dvs-demo] [--json]

Index letters: T samples, n joints, c cameras (here 1, the hand camera), m features (the board's corners).

The cell is ``sim.pybullet.wrist.WristCameraCell`` (a hand camera on the flange, a board of ArUco markers on the
table). The demo learns the model from the wrist camera's detections alone, reports its held-out error against
the true geometry's and the learned / true geometry (``experiments.wrist_eval.measure_geometry``), then brings the
wrist camera to ``targets`` target views: the board seen from a random reachable pose, reached from home by the
servo loop with the learned model (``control.servo`` with ``DVSInference``). Files in ``--out``: ``train.npz``,
``model.json``, ``detections.png`` (the training view that shows most of the board, with its detections) and
``hand_camera.png`` (four panels: that view, the held-out errors, the servo errors per step, the learned board
over the true one). A step the installed learner or servo cannot do is reported, not
raised: the summary says what ran.
"""

from __future__ import annotations

import os
import time

import numpy as np

from durablevs.control import DVSInference, ServoConfig, servo
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.experiments.wrist_eval import learned_pixels, measure_geometry, mounted_dataset
from durablevs.hardware.collection import progress_printer
from durablevs.io.dataset import save_npz
from durablevs.io.model_file import save_model
from durablevs.learning.learn import learn
from durablevs.sim.pybullet.collection import overlay
from durablevs.sim.pybullet.robots import ROBOTS
from durablevs.sim.pybullet.wrist import CORNERS_PER_MARKER, WristCameraCell, collect_wrist_dataset

TARGET_MIN_MARKERS = 3
"""A target view shows at least this many board markers."""


def run_demo(a, stage) -> dict:
    """The demo; ``a`` the parsed ``dvs demo`` arguments, ``stage(msg)`` the progress lines. Returns the summary."""
    import cv2

    env = {"iiwa7": "panda"}.get(a.env, a.env)
    os.makedirs(a.out, exist_ok=True)
    files: list[str] = []
    summary: dict = {"env": env, "rendered": True, "hand_camera": True, "files": files}
    stage(f"building the PyBullet wrist-camera cell: {env}, a hand camera on the flange, a board of 6 ArUco markers")
    with WristCameraCell(env, seed=a.seed) as cell:
        prog = progress_printer("  collect")
        stage(f"collecting {a.samples} training views of the board (random actions, rendered, ArUco detection)")
        tr = collect_wrist_dataset(cell, a.samples, seed=a.seed, progress=prog)
        stage(f"collecting {a.test_samples} held-out views")
        te = collect_wrist_dataset(cell, a.test_samples, seed=a.seed + 1000, progress=prog)
        keys = ("joints", "pixels", "image_size", "intrinsics", "actions", "camera_mount", "feature_mount")
        save_npz(os.path.join(a.out, "train.npz"), **{k: tr[k] for k in keys})
        files.append("train.npz")
        best = int(np.isfinite(tr["pixels"][:, 0]).all(-1).sum(1).argmax())  # the view that shows most of the board
        cell.command_joints(tr["joints"][best])
        frame = cell.render()[0]
        cv2.imwrite(os.path.join(a.out, "detections.png"),
                    overlay(cell.last_images, cell.detect(cell.last_images), cell.true_pixels()))
        files.append("detections.png")
        floor = error_stats(te["true_pixels"], te["pixels"])
        summary["test_error"] = {"true_geometry_mean": floor["mean"]}
        model, results, pred = None, [], None
        stage(f"learning from {a.samples} samples of the hand camera ({tr['camera_mount']}, "
              f"{tr['pixels'].shape[2]} board corners)")
        try:
            t = time.perf_counter()
            res = learn(mounted_dataset(tr))
            model = res.model
            summary["learn_seconds"] = time.perf_counter() - t
            geo = measure_geometry(cell, model, tr, te)
            pred = learned_pixels(model, te["joints"], str(tr["camera_mount"]), str(tr["feature_mount"]))
            summary["test_error"].update(learned_mean=geo["heldout_px"])
            summary["geometry"] = geo
            stage(f"held-out error: learned {geo['heldout_px']:.3f} px, true geometry {geo['floor_px']:.3f} px; "
                  f"worst learned / true geometry ratio {geo['worst_ratio']:.3f}")
        except Exception as ex:  # the installed learner may not know hand cameras yet
            model = None
            summary["learn_error"] = f"{type(ex).__name__}: {str(ex)[:300]}"
            stage(f"learning did not run: {summary['learn_error']}")
        if model is not None:
            try:
                save_model(model, os.path.join(a.out, "model.json"))
                files.append("model.json")
            except Exception as ex:
                summary["model_file_error"] = f"{type(ex).__name__}: {str(ex)[:200]}"
            results = _servo_targets(cell, model, a, stage, summary)
        board_learned = None
        if model is not None:
            w = np.array([ch == "W" for ch in str(tr["feature_mount"])])
            board_learned = model.params().p_ee.numpy()[w]
        files.append(_figure(a.out, frame, tr["pixels"][best, 0], te, pred, results, board_learned, cell.true_params()))
    return summary


def _servo_targets(cell: WristCameraCell, model, a, stage, summary: dict) -> list:
    """Servo from home to ``a.targets`` target views of the board; the results (``ServoResult``) that ran."""
    rng = np.random.default_rng(a.seed + 7)
    results = []
    for k in range(a.targets):
        target = None
        for _ in range(100):
            qt = np.clip(cell.home + rng.uniform(-1, 1, cell.n_joints) * cell.spread * 0.7,
                         cell.joint_limits[:, 0], cell.joint_limits[:, 1])
            if cell.board_in_view(qt) < TARGET_MIN_MARKERS:
                continue
            cell.command_joints(qt)
            obs = cell.observe()
            if cell.board_detected(obs) >= TARGET_MIN_MARKERS:
                target = obs
                break
        if target is None:
            continue
        cell.command_joints(cell.home)
        try:
            law = DVSInference(model, limits=cell.joint_limits)
            r = servo(cell, target, law, ServoConfig(tol_px=0.1, max_steps=20))
        except Exception as ex:  # the installed inference may not know hand cameras yet
            summary["servo_error"] = f"{type(ex).__name__}: {str(ex)[:300]}"
            stage(f"servo did not run: {summary['servo_error']}")
            break
        results.append(r)
        stage(f"servo to target view {k + 1}/{a.targets}: {r.errors[0]:.1f} px -> {r.final_error:.3f} px in "
              f"{r.steps} steps ({r.reason})")
    finals = np.array([r.final_error for r in results]) if results else np.array([np.nan])
    summary["servo"] = {"targets": len(results), "converged": int(sum(r.final_error <= 0.5 for r in results)),
                        "median_final_px": float(np.nanmedian(finals)), "steps": [r.steps for r in results]}
    return results


def similarity_align(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """src (N, 3) moved onto dst (N, 3) by the least-squares similarity (Umeyama 1991): (N, 3)."""
    ms, md = src.mean(0), dst.mean(0)
    A, B = src - ms, dst - md
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / (A ** 2).sum()
    return s * A @ R.T + md


def _figure(out: str, frame, px, te: dict, pred, results, board_learned, truth: dict) -> str:
    """hand_camera.png: frame (H, W, 3) with its detections px (m, 2), the held-out errors of pred (T, c, m, 2)
    against te, the servo errors, the learned board (4 K_w, 3) similarity-aligned onto the true one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 8.5))
    a0, a1, a2, a3 = ax.ravel()
    a0.imshow(frame)
    ok = np.isfinite(px).all(-1)
    a0.plot(px[ok, 0], px[ok, 1], "o", mfc="none", mec="lime", ms=6)
    a0.set_title("hand camera: a training view and its detections")
    a0.axis("off")
    obs = np.isfinite(te["pixels"]).all(-1)
    e_true = np.linalg.norm(te["true_pixels"] - te["pixels"], axis=-1)[obs]
    e_true = e_true[np.isfinite(e_true)]
    a1.set_xlabel("pixel error on held-out views (px)")
    if pred is not None:
        e_ours = np.linalg.norm(pred - te["pixels"], axis=-1)[obs]
        e_ours = e_ours[np.isfinite(e_ours)]
        hi = float(np.percentile(np.concatenate([e_ours, e_true]), 99.5))
        bins = np.linspace(0, hi, 40)
        a1.hist(e_true, bins=bins, alpha=0.6, label=f"true geometry (mean {e_true.mean():.3f} px)")
        a1.hist(e_ours, bins=bins, alpha=0.6, label=f"learned model (mean {e_ours.mean():.3f} px)")
    else:
        a1.hist(e_true, bins=40, alpha=0.6, label=f"true geometry (mean {e_true.mean():.3f} px)")
        a1.set_title("no learned model (see the summary)")
    a1.legend()
    a1.set_ylabel("features")
    for i, r in enumerate(results):
        a2.semilogy(np.arange(len(r.errors)), np.maximum(r.errors, 1e-3), "o-", ms=3, label=f"target view {i + 1}")
    a2.set_xlabel("servo step")
    a2.set_ylabel("mean pixel error (px)")
    a2.set_title("servoing the wrist camera to target views" if results else "no servo run (see the summary)")
    a2.grid(True, which="both", alpha=0.3)
    if results:
        a2.legend()
    true_board = truth["board_corners_world"]
    for k in range(len(true_board) // CORNERS_PER_MARKER):
        sq = true_board[CORNERS_PER_MARKER * k:CORNERS_PER_MARKER * (k + 1)]
        loop = np.vstack([sq, sq[:1]])
        a3.plot(loop[:, 0], loop[:, 1], "-", color="0.5", lw=2, label="true" if k == 0 else None)
    if board_learned is not None and len(board_learned) == len(true_board):
        al = similarity_align(board_learned, true_board)
        for k in range(len(al) // CORNERS_PER_MARKER):
            sq = al[CORNERS_PER_MARKER * k:CORNERS_PER_MARKER * (k + 1)]
            loop = np.vstack([sq, sq[:1]])
            a3.plot(loop[:, 0], loop[:, 1], "--", color="C1", label="learned (similarity-aligned)" if k == 0 else None)
    a3.set_aspect("equal")
    a3.set_xlabel("x (m)")
    a3.set_ylabel("y (m)")
    a3.set_title("the board on the table, top view")
    a3.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(out, "hand_camera.png"), dpi=100)
    plt.close(fig)
    return "hand_camera.png"


def check_args(a) -> None:
    """The demo's bounds (DVSError, one line)."""
    env = {"iiwa7": "panda"}.get(a.env, a.env)
    if env not in ROBOTS:
        raise DVSError(f"--env must be one of {', '.join(ROBOTS)} with --hand-camera, found '{a.env}'")
    bounds = (("--samples", a.samples, 10), ("--test-samples", a.test_samples, 1), ("--targets", a.targets, 0))
    for flag, v, lo in bounds:
        if v < lo:
            raise DVSError(f"{flag} must be >= {lo}, found {v}")
