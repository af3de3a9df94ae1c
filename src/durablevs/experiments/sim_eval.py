"""Evaluate the PyBullet cells: marker detection against the true geometry, and learning from detections.

    python -m durablevs.experiments.sim_eval [--robots ur5,xarm6,panda] [--train 50] [--test 100]
                                             [--cameras 2] [--seed 0] [--no-learn] [--json] [--keep DIR]
                                             [--distortion K1,K2,P1,P2,K3] [--resolution WxH] [--focal PX]

For each robot: one cell (c cameras, nominal intrinsics a few % off), ``--train`` + ``--test`` samples of
random joint actions around home, rendered and detected. Reported:

* detection rate: markers in view (``PyBulletCell.visibility``: inside the image, facing the camera within
  70 deg, >= 8 px sides, unoccluded) that the detector found, over train + test;
* false detections: detected corners more than 5 px from the analytic projection of the true corner
  (over every detection, in view or not);
* detector corner error (px) against the analytic projection: mean, p95, max;
* learning: ``dvs learn TRAIN.npz`` then ``dvs eval MODEL TEST.npz`` (the CLI, in a subprocess), the learned
  model's test error against the detections, next to the true geometry's error against the same detections
  (the floor set by detector noise), and their ratio (target <= 1.1).

With ``--distortion`` every camera renders through that OpenCV lens (issue 16); the rows then also give the lens
the learner chose per camera (``dvs learn --distortion auto``, its coefficients beside the true ones) and how far
the lens moves the detected corners from a pinhole's projection. ``--resolution`` / ``--focal`` set the cameras'
image size and focal length (default 640x480 and a 45 deg vertical field of view, f = 579 px); a lens that folds
back inside the image with that focal length is refused (``sim.pybullet.cell.check_lens_unfolded``).

Prints a markdown table on stdout (``--json``: one JSON object instead). Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.hardware.collection import progress_printer
from durablevs.io.dataset import save_npz
from durablevs.io.jsonable import json_default
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.client import project_points
from durablevs.sim.pybullet.collection import collect_dataset
from durablevs.sim.pybullet.robots import ROBOTS

FALSE_DETECTION_PX = 5.0


def _stats(e: np.ndarray) -> dict:
    e = np.asarray(e, dtype=np.float64)
    if e.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan"), "count": 0}
    return {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p95": float(np.percentile(e, 95)),
        "max": float(e.max()),
        "count": int(e.size),
    }


def analytic_pixels(d: dict) -> np.ndarray:
    """(T, c, m, 2) projection of the true corners with the true cameras (through ``true_distortion`` when the
    cameras have one: ``cv2.projectPoints``), whatever the visibility."""
    uv = np.stack([project_points(d["true_intrinsics"], d["true_T_cam_world"], p)[0] for p in d["true_p_world"]])
    dist = d.get("true_distortion")
    if dist is None or not np.any(dist):
        return uv
    import cv2

    P = np.asarray(d["true_p_world"], dtype=np.float64)
    for i, (K4, T) in enumerate(zip(d["true_intrinsics"], d["true_T_cam_world"])):
        Km = np.array([[K4[0], 0, K4[2]], [0, K4[1], K4[3]], [0, 0, 1.0]])
        pr = cv2.projectPoints(P.reshape(-1, 3), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].copy(), Km, dist[i])[0]
        uv[:, i] = np.where(np.isfinite(uv[:, i]), pr.reshape(P.shape[0], -1, 2), np.nan)
    return uv


def detection_metrics(datasets: list) -> dict:
    """Detection rate of in-view markers, false detections and corner errors over the given datasets."""
    vis_n = hit_n = det_n = 0
    out_of_view = 0
    errs = []
    for d in datasets:
        T, c, m, _ = d["pixels"].shape
        det = np.isfinite(d["pixels"]).all(-1)  # (T, c, m)
        vis = np.isfinite(d["true_pixels"]).all(-1)
        det_k = det.reshape(T, c, m // 4, 4).all(-1)
        vis_k = vis.reshape(T, c, m // 4, 4).all(-1)
        vis_n += int(vis_k.sum())
        hit_n += int((vis_k & det_k).sum())
        det_n += int(det_k.sum())
        out_of_view += int((det_k & ~vis_k).sum())
        e = np.linalg.norm(d["pixels"] - analytic_pixels(d), axis=-1)[det]
        errs.append(e)
    e = np.concatenate(errs)
    return {
        "markers_in_view": vis_n,
        "detected_in_view": hit_n,
        "detection_rate": hit_n / max(vis_n, 1),
        "markers_detected": det_n,
        "detected_out_of_view": out_of_view,  # grazing or partly hidden markers that were still found
        "false_corners": int((e > FALSE_DETECTION_PX).sum()),
        "corner_error_px": _stats(e),
    }


def _dvs(args: list, timeout: float = 1800.0) -> dict:
    """Run ``dvs ARGS --json`` in a subprocess -> its JSON object (DVSError with its one-line error otherwise)."""
    env = dict(os.environ)
    src = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-m", "durablevs.cli", *args, "--json"]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        raise DVSError(f"dvs {args[0]} took longer than {timeout:.0f} s") from None
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise DVSError(f"dvs {args[0]} failed (exit {r.returncode}): {last}")
    lines = [ln for ln in r.stdout.strip().splitlines() if ln.strip()]
    try:
        return json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        raise DVSError(f"dvs {args[0]} printed no JSON object") from None


def lens_shift_px(d: dict) -> dict:
    """How far the true lens moves the detected corners: |distorted - pinhole projection| of the true corners (px)
    where a corner was detected, and the largest normalised (distorted) radius of a detection."""
    pin = np.stack([project_points(d["true_intrinsics"], d["true_T_cam_world"], p)[0] for p in d["true_p_world"]])
    det = np.isfinite(d["pixels"]).all(-1)
    K4 = np.asarray(d["true_intrinsics"], dtype=np.float64)  # (c, 4)
    r = np.linalg.norm((d["pixels"] - K4[None, :, None, 2:]) / K4[None, :, None, :2], axis=-1)[det]
    return {**_stats(np.linalg.norm(analytic_pixels(d) - pin, axis=-1)[det]),
            "max_normalised_radius": float(r.max()) if r.size else float("nan")}


def learning_metrics(train: dict, test: dict, folder: str, seed: int = 0) -> dict:
    """Learn from ``train`` with ``dvs learn``, evaluate on ``test`` with ``dvs eval``; compare with the truth."""
    tr, te, model = (os.path.join(folder, x) for x in ("train.npz", "test.npz", "model.json"))
    save_npz(tr, **train)
    save_npz(te, **test)
    t0 = time.perf_counter()
    learned = _dvs(["learn", tr, "--out", model, "--seed", str(seed)])
    seconds = time.perf_counter() - t0
    ev = _dvs(["eval", model, te])
    obs = np.isfinite(test["pixels"]).all(-1)
    true_err = np.linalg.norm(test["pixels"] - analytic_pixels(test), axis=-1)[obs]
    truth = _stats(true_err)
    lens = {}
    if learned.get("distortion") is not None:
        with open(model) as f:
            coeffs = (json.load(f).get("distortion") or {}).get("coefficients")
        lens = {"lens_models": learned["distortion"], "lens_coefficients": coeffs}
    return {
        **lens,
        "learned_test_error_px": {k: float(ev[k]) for k in ("mean", "median", "p95") if k in ev},
        "true_geometry_error_px": {k: truth[k] for k in ("mean", "median", "p95")},
        "ratio_mean": float(ev["mean"]) / truth["mean"],
        "learn_seconds": seconds,
        "learn_train_error_px": learned.get("train_error"),
    }


def evaluate_robot(
    env: str, n_train: int, n_test: int, cameras: int, seed: int, learn: bool, keep: str | None, quiet: bool = False,
    distortion=None, image_size=(640, 480), focal: float | None = None,
) -> dict:
    t0 = time.perf_counter()
    W, H = (int(x) for x in image_size)
    fov = 45.0 if focal is None else float(np.degrees(2.0 * np.arctan(0.5 * H / focal)))
    with PyBulletCell(env, n_cameras=cameras, seed=seed, distortion=distortion, image_size=(W, H),
                      fov_deg=fov) as cell:
        prog = None if quiet else progress_printer(f"{env} train")
        train = collect_dataset(cell, n_train, seed=1000 * seed + 1, progress=prog)
        prog = None if quiet else progress_printer(f"{env} test")
        test = collect_dataset(cell, n_test, seed=1000 * seed + 2, progress=prog)
        n = cell.n_joints
        lens = {"true_distortion": cell.true_distortion[:, :5].tolist() if not cell.true_distortion[:, 5:].any()
                else cell.true_distortion.tolist(), "image_size": [W, H],
                "true_focal_px": cell.true_intrinsics[:, 0].tolist()} if cell.true_distortion.any() else {}
    row = {
        "env": env,
        "n": n,
        "c": cameras,
        "m": int(train["pixels"].shape[2]),
        "train": n_train,
        "test": n_test,
        "collect_seconds": time.perf_counter() - t0,
        "observed_fraction": float(np.isfinite(np.concatenate([train["pixels"], test["pixels"]])).all(-1).mean()),
        **detection_metrics([train, test]),
        **lens,
    }
    if lens:
        row["lens_shift_px"] = lens_shift_px({k: np.concatenate([train[k], test[k]]) for k in
                                              ("pixels", "true_p_world")} | {k: train[k] for k in
                                              ("true_intrinsics", "true_T_cam_world", "true_distortion")})
    if keep:
        folder = os.path.join(keep, env)
        os.makedirs(folder, exist_ok=True)
        save_npz(os.path.join(folder, "train.npz"), **train)
        save_npz(os.path.join(folder, "test.npz"), **test)
    if learn:
        with tempfile.TemporaryDirectory(prefix=f"dvs-sim-eval-{env}-") as tmp:
            try:
                row.update(learning_metrics(train, test, os.path.join(keep, env) if keep else tmp, seed))
            except DVSError as e:
                row["learn_error"] = str(e)
    return row


def markdown(rows: list) -> str:
    def f(x, p=2):
        return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{p}f}"

    lines = [
        "| robot | n | samples (train+test) | in-view markers | detection rate | false corners (>5 px) | "
        "corner error mean / p95 / max (px) | learned test error mean / p95 (px) | true geometry mean / p95 (px) | "
        "ratio |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ce = r["corner_error_px"]
        le = r.get("learned_test_error_px", {})
        tg = r.get("true_geometry_error_px", {})
        learned = f"{f(le.get('mean'))} / {f(le.get('p95'))}" if le else r.get("learn_error", "not run")
        lines.append(
            f"| {r['env']} | {r['n']} | {r['train']}+{r['test']} | {r['markers_in_view']} | "
            f"{100 * r['detection_rate']:.1f}% | {r['false_corners']} | "
            f"{f(ce['mean'])} / {f(ce['p95'])} / {f(ce['max'])} | {learned} | "
            f"{f(tg.get('mean'))} / {f(tg.get('p95'))} | {f(r.get('ratio_mean'))} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m durablevs.experiments.sim_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", default="ur5,xarm6,panda")
    ap.add_argument("--train", type=int, default=50)
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-learn", action="store_true", help="detection metrics only")
    ap.add_argument("--distortion", default=None, metavar="K1,K2,P1,P2,K3",
                    help="render every camera through this OpenCV distortion (issue 16); learning gets no nominal")
    ap.add_argument("--resolution", default=None, metavar="WxH", help="camera image size (default 640x480)")
    ap.add_argument("--focal", type=float, default=None, metavar="PX",
                    help="camera focal length in pixels (default: a 45 deg vertical field of view)")
    ap.add_argument("--keep", default=None, help="keep the datasets and models in this folder")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        robots = [r.strip() for r in a.robots.split(",") if r.strip()]
        bad = [r for r in robots if r not in ROBOTS]
        if bad or not robots:
            raise DVSError(f"--robots must list some of {', '.join(ROBOTS)}, found {a.robots!r}")
        if a.train < 1 or a.test < 1:
            raise DVSError("--train and --test must be >= 1")
        if a.keep and not os.path.isdir(a.keep):
            raise DVSError(f"--keep {a.keep}: no such folder")
        t0 = time.perf_counter()
        dist = None
        if a.distortion:
            try:
                dist = [float(x) for x in a.distortion.split(",")]
            except ValueError:
                raise DVSError(f"--distortion must be 5 numbers k1,k2,p1,p2,k3, found {a.distortion!r}") from None
            if len(dist) not in (5, 8):
                raise DVSError(f"--distortion must be 5 (or 8) numbers k1,k2,p1,p2,k3, found {len(dist)}")
        size = (640, 480)
        if a.resolution:
            try:
                size = tuple(int(x) for x in a.resolution.lower().split("x"))
            except ValueError:
                size = ()
            if len(size) != 2 or min(size) < 16:
                raise DVSError(f"--resolution must be WxH with both >= 16, e.g. 1280x720, found {a.resolution!r}")
        if a.focal is not None and not (np.isfinite(a.focal) and a.focal > 0):
            raise DVSError(f"--focal must be a positive number of pixels, found {a.focal}")
        rows = [evaluate_robot(r, a.train, a.test, a.cameras, a.seed, not a.no_learn, a.keep, a.quiet, dist,
                               size, a.focal)
                for r in robots]
        total = time.perf_counter() - t0
    except DVSError as e:
        print(f"sim_eval: error: {e}", file=sys.stderr)
        return 2
    passed = all(r["detection_rate"] >= 0.98 and r["false_corners"] == 0 for r in rows)
    learn_ok = all(r.get("ratio_mean", np.inf) <= 1.1 for r in rows) if not a.no_learn else None
    if a.json:
        print(
            json.dumps(
                {
                    "rows": rows,
                    "detection_ok": passed,
                    "learning_ok": learn_ok,
                    "seconds": total,
                    "command": "python -m durablevs.experiments.sim_eval "
                    + " ".join(argv if argv is not None else sys.argv[1:]),
                },
                default=json_default,
            ),
            flush=True,
        )
    else:
        print(markdown(rows))
        print()
        print(
            f"detection: {'PASS' if passed else 'FAIL'} (>= 98% of in-view markers, no corner > "
            f"{FALSE_DETECTION_PX:.0f} px off)"
            + ("" if learn_ok is None else f"; learning: {'PASS' if learn_ok else 'FAIL'} (learned / true <= 1.1)")
            + f"; {total:.0f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
