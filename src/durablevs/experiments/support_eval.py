"""Inference inside the data (issue 15 item 4): targets from the training distribution, inferred with no guess.

Index letters: T targets, n joints, c cameras, m features.

Per cell: learn from ``samples`` noisy samples, draw ``targets`` joint configurations from the same
distribution, render their noise-free pixels, infer the joints with no starting guess, and measure the TRUE
model's pixel error at the inferred joints (true model at the inferred joints vs the target's noise-free
pixels, RMS point distance over the target's observed features). The same with noisy targets is reported
beside the floor that noise sets (a warm solve from the target's own joints). Then place targets on another IK
branch on purpose (the true model's inverse kinematics of the same end-effector pose from random starts, a
solution > 0.5 rad from the training-like one): the learned model solved from that configuration (a local
solve) must say ``extrapolated``.

Run: ``python -m durablevs.experiments.support_eval [--robots ur5,iiwa7] [--cells 1] [--generator zoo] [--json]``.
``--generator zoo`` (default): cells from ``durablevs.sim.zoo`` (its own numpy DH chain and
``cv2.projectPoints``, no code shared with the model; other branches from ``ZooCell.other_branch``);
``synthetic``: ``durablevs.sim.synthetic`` cells (rendered by the true DVSModel).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from durablevs.core.kernels import ModelArrays, fk
from durablevs.inference.joints import infer_joints, random_starts, solve_joints_points
from durablevs.learning.learn import learn
from durablevs.sim.synthetic import make_synthetic_cell
from durablevs.sim.zoo import make_zoo_cell

BRANCH_MIN_RAD = 0.5  # an "other branch" solution differs from the target's joints by more than this (max abs)


def true_error_px(true_model, q: np.ndarray, px_true: np.ndarray, project=None) -> np.ndarray:
    """q (T, n) inferred joints, px_true (T, c, m, 2) noise-free target pixels (NaN = not seen) -> RMS px (T,)
    of the true cell's pixels at q (``true_model.predict_np`` or ``project(q)``) against px_true."""
    pred = true_model.predict_np(q) if project is None else project(q)
    d2 = ((pred - px_true) ** 2).sum(-1)
    obs = np.isfinite(d2)
    return np.sqrt(np.where(obs, d2, 0.0).reshape(len(q), -1).sum(-1) / np.maximum(obs.reshape(len(q), -1).sum(-1), 1))


def other_branch(true_model, q: np.ndarray, rng, starts: int = 64) -> np.ndarray:
    """q (T, n) -> (T, n) configurations with the same true end-effector pose on another IK branch (NaN rows
    where none was found): least squares on the features' 3-D positions from random starts."""
    A = ModelArrays.from_model(true_model)
    T_ee = fk(A, q)
    p_t = A.p_ee @ np.swapaxes(T_ee[:, :3, :3], -1, -2) + T_ee[:, None, :3, 3]
    out = np.full_like(q, np.nan)
    for t in range(len(q)):
        s = random_starts(A, starts, rng=rng)
        qs, res, _ = solve_joints_points(A, np.repeat(p_t[t:t + 1], starts, 0), s, None, None, 100)
        dq = np.abs(np.remainder(qs - q[t] + np.pi, 2 * np.pi) - np.pi).max(-1)
        ok = (res < 1e-7) & (dq > BRANCH_MIN_RAD)
        if ok.any():
            out[t] = qs[np.flatnonzero(ok)[np.argmax(dq[ok])]]
    return out


def run_zoo_cell(robot: str, seed: int, samples: int = 50, targets: int = 20, noise: float = 0.4,
                 cameras: int = 2) -> dict:
    """As ``run_cell`` on a ``durablevs.sim.zoo`` cell (the true pixels by its own projection)."""
    cell = make_zoo_cell(robot, cameras, seed)
    model = learn(cell.dataset(samples, seed, noise), seed=seed).model
    tg = cell.dataset(targets, 3000 + seed, 0.0)  # noise-free target pixels (NaN where not detected)
    sol = infer_joints(model, tg.pixels)
    err = true_error_px(None, sol.q, tg.pixels, cell.project)
    noisy = cell.dataset(targets, 3000 + seed, noise).pixels
    err_noisy = true_error_px(None, infer_joints(model, noisy).q, tg.pixels, cell.project)
    err_floor = true_error_px(None, infer_joints(model, noisy, q0=tg.joints).q, tg.pixels, cell.project)
    rng = np.random.default_rng(4000 + seed)
    tried = flagged = cold_ext = 0
    for t in range(targets):
        q2 = cell.other_branch(tg.joints[t], seed=seed + t)
        if q2 is None:
            continue
        px2 = cell.render(q2[None], noise, rng)
        if not np.isfinite(px2).all(-1).any():
            continue
        tried += 1
        flagged += int(infer_joints(model, px2, q0=q2[None]).extrapolated[0])
        cold_ext += int(infer_joints(model, px2).extrapolated[0])
    return row(robot, seed, cell.n, sol, err, tg.joints, err_noisy, err_floor, targets, tried, flagged, cold_ext)


def row(robot, seed, n, sol, err, q_t, err_noisy, err_floor, targets, tried, flagged, cold_ext) -> dict:
    return {"robot": robot, "seed": seed, "n": n, "true_px_median": float(np.median(err)),
            "true_px_max": float(err.max()), "far_from_target": int((np.abs(sol.q - q_t).max(-1) > 0.5).sum()),
            "noisy_true_px_median": float(np.median(err_noisy)), "noisy_true_px_max": float(err_noisy.max()),
            "noisy_floor_px_median": float(np.median(err_floor)), "explained": int(sol.explained.sum()),
            "extrapolated_in_distribution": int(sol.extrapolated.sum()), "targets": targets,
            "other_branch_targets": tried, "other_branch_flagged": flagged,
            "other_branch_cold_extrapolated": cold_ext, "cold_seconds_per_target": sol.seconds / targets}


def run_cell(robot: str, seed: int, samples: int = 50, targets: int = 20, noise: float = 0.4,
             cameras: int = 2) -> dict:
    cell = make_synthetic_cell(robot, cameras=cameras, seed=seed)
    true = cell.true_model()
    ds = cell.dataset(samples, seed, noise)
    model = learn(ds, seed=seed).model
    rng = np.random.default_rng(1000 + seed)
    q_t = cell.sample_joints(targets, rng)
    px_true = cell.render(q_t)
    sol = infer_joints(model, px_true)
    err = true_error_px(true, sol.q, px_true)
    # the same targets with detector noise: the noise itself moves the joints; the floor is the warm solve from
    # the target's own joints
    px = px_true + rng.normal(0.0, noise, px_true.shape)
    err_noisy = true_error_px(true, infer_joints(model, px).q, px_true)
    err_floor = true_error_px(true, infer_joints(model, px, q0=q_t).q, px_true)
    # other IK branches on purpose
    q_o = other_branch(true, q_t, rng)
    have = np.isfinite(q_o).all(-1)
    px_o = cell.render(np.where(have[:, None], q_o, q_t))
    have &= np.isfinite(px_o).all(-1).any((1, 2))
    flagged = cold_ext = 0
    if have.any():
        px_on = px_o[have] + rng.normal(0.0, noise, px_o[have].shape)
        local = infer_joints(model, px_on, q0=q_o[have])
        flagged = int(local.extrapolated.sum())
        cold = infer_joints(model, px_on)
        cold_ext = int(cold.extrapolated.sum())
    return row(robot, seed, cell.n, sol, err, q_t, err_noisy, err_floor, targets, int(have.sum()), flagged,
               cold_ext)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", default="ur5,iiwa7")
    p.add_argument("--cells", type=int, default=1)
    p.add_argument("--generator", choices=("zoo", "synthetic"), default="zoo")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    run = run_zoo_cell if a.generator == "zoo" else run_cell
    rows = [run(r, s) for r in a.robots.split(",") for s in range(a.cells)]
    if a.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['robot']} seed {r['seed']}: true-model px at inferred joints median {r['true_px_median']:.3f}"
                  f" max {r['true_px_max']:.3f}, {r['far_from_target']} > 0.5 rad from the target's joints; with "
                  f"{0.4} px noise median {r['noisy_true_px_median']:.3f} max {r['noisy_true_px_max']:.3f} (warm "
                  f"solve from the target's joints: {r['noisy_floor_px_median']:.3f}) "
                  f"({r['explained']}/{r['targets']} explained, "
                  f"{r['extrapolated_in_distribution']} flagged extrapolated); other branch: "
                  f"{r['other_branch_flagged']}/{r['other_branch_targets']} flagged (local solve), cold solve "
                  f"extrapolated {r['other_branch_cold_extrapolated']}; {r['cold_seconds_per_target'] * 1e3:.0f} "
                  "ms per cold target")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
