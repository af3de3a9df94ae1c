"""The paper's experiments, reproducible: Table I (data efficiency), Table II (speed) and a results page.

Index letters: T samples, n joints, m features, c cameras, R timed repeats, S cells (seeds).

* ``table1``: for each environment and 50 / 75 / 100 training samples, the mean pixel error on 100 held-out
  samples of NN1-4 (``durablevs.baselines``), DVS-NoFull, DVS-OnlyFull, DVS (``durablevs.learn``) and the true
  model (the noise floor), each a mean over S cells with its spread, beside the paper's numbers (quoted).
* ``bench`` (= ``table2``): the paper's Table II queries on a 6-DoF robot, 12 features, 2 cameras, each timed
  one query at a time (median over R calls after warm-up), and in the same run the reference implementations
  (plain autograd on the ``nn.Module`` and L-BFGS, as the paper used), with the speed-up as their ratio.
* ``results_page``: runs both (and the colleagues' online / servo evaluations where they exist) and writes
  ``docs/results.md`` with its figures.

Everything here runs on one CPU thread (``torch.set_num_threads(1)``): the problems are tiny, and threads
only add spin-waits on a shared machine.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from typing import Callable

import numpy as np
import torch

from ..errors import DVSError

Log = Callable[[str], None]


def _quiet(_msg: str) -> None:
    pass


# ---------------------------------------------------------------------------------------------------
# the paper's numbers (quoted: DURableVS paper, Tables I and II; measured on a 2.40 GHz Intel i9 laptop)

PAPER_TABLE1 = {  # environment -> samples -> method -> mean test pixel error
    "UR5 (sim)": {
        50: {"nn1": 26.45, "nn2": 13.87, "nn3": 70.51, "nn4": 12.43, "nofull": 10.91, "onlyfull": 8.92, "dvs": 0.64},
        75: {"nn1": 15.00, "nn2": 14.35, "nn3": 85.45, "nn4": 9.15, "nofull": 11.40, "onlyfull": 4.36, "dvs": 0.64},
        100: {"nn1": 20.45, "nn2": 11.35, "nn3": 79.34, "nn4": 10.36, "nofull": 12.54, "onlyfull": 3.04, "dvs": 0.63},
    },
    "Xarm (sim)": {
        50: {"nn1": 39.27, "nn2": 27.15, "nn3": 27.82, "nn4": 23.00, "nofull": 7.54, "onlyfull": 31.02, "dvs": 0.37},
        75: {"nn1": 38.24, "nn2": 19.47, "nn3": 29.05, "nn4": 16.08, "nofull": 7.58, "onlyfull": 0.36, "dvs": 0.36},
        100: {"nn1": 33.80, "nn2": 14.76, "nn3": 16.90, "nn4": 14.01, "nofull": 9.40, "onlyfull": 0.36, "dvs": 0.36},
    },
    "UR5 (real)": {
        50: {"nn1": 60.28, "nn2": 3.56, "nn3": 29.61, "nn4": 4.48, "nofull": 6.46, "onlyfull": 4.64, "dvs": 0.36},
        75: {"nn1": 60.27, "nn2": 23.00, "nn3": 28.99, "nn4": 3.96, "nofull": 9.28, "onlyfull": 4.25, "dvs": 0.37},
        100: {"nn1": 60.27, "nn2": 3.62, "nn3": 59.69, "nn4": 5.58, "nofull": 6.53, "onlyfull": 4.84, "dvs": 0.36},
    },
    "Baxter (real)": {
        50: {"nn1": 16.07, "nn2": 13.54, "nn3": 16.25, "nn4": 14.76, "nofull": 7.87, "onlyfull": 12.17, "dvs": 2.40},
        75: {"nn1": 12.61, "nn2": 11.02, "nn3": 14.48, "nn4": 8.88, "nofull": 12.36, "onlyfull": 2.21, "dvs": 2.20},
        100: {"nn1": 13.83, "nn2": 9.57, "nn3": 11.31, "nn4": 7.93, "nofull": 7.58, "onlyfull": 2.01, "dvs": 2.00},
    },
}

# Table II rows: key -> (label, the paper's time in seconds)
TABLE2 = {
    "forward_kinematics": ("Forward Kinematics", 0.0012),
    "forward_camera_feature": ("Forward Camera/Feature", 0.0014),
    "forward_full_model": ("Forward Full Model", 0.0025),
    "gradient_full_model": ("Gradient Full Model", 0.0161),
    "gradient_kinematics": ("Gradient Kinematics", 0.0126),
    "gradient_camera_feature": ("Gradient Camera/Feature", 0.0091),
    "infer_pose_from_image": ("Infer Pose from Image", 0.0005),
    "infer_joints_from_pose": ("Infer Joints from Pose", 0.1012),
    "infer_joints_from_image": ("Infer Joints from Image", 0.1025),
    "learn_50_samples": ("Learn from 50 samples", None),  # the paper says only "in less than a minute"
}
PAPER_LEARN_TEXT = "< 60 s (text: 'in less than a minute')"


# ---------------------------------------------------------------------------------------------------
# timing


def time_call(fn: Callable[[int], object], repeats: int, warmup: int = 3) -> dict:
    """Call ``fn(i)`` for i in 0..repeats-1, each timed alone, after ``warmup`` untimed calls.

    Returns {"median_s", "p95_s", "min_s", "repeats"}: the median is robust to the other users of a shared CPU."""
    repeats = max(1, int(repeats))
    for i in range(warmup):
        fn(i % repeats)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        ts[i] = time.perf_counter() - t0
    return {"median_s": float(np.median(ts)), "p95_s": float(np.percentile(ts, 95)), "min_s": float(ts.min()),
            "repeats": repeats}


def speed_probe(repeats: int = 20000) -> float:
    """Machine speed probe: microseconds per small numpy product ((12, 3) @ (3, 3)), best of 5 chunks; the
    per-call overhead that dominates the single-query rows. On this shared VM it switches between about 0.8 and
    2 us (2.4 at worst), at times within seconds; the bench records it before and after so that runs can be
    compared."""
    a, b = np.ones((12, 3)), np.ones((3, 3))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(repeats // 5):
            a @ b
        best = min(best, (time.perf_counter() - t0) / (repeats // 5))
    return best * 1e6


def _probe_text(setup: dict) -> str:
    p = setup.get("numpy_small_matmul_us")
    if not p:
        return ""
    return (f" Machine speed during the run: a (12, 3) @ (3, 3) numpy product took {p['before']:.2f} us before and "
            f"{p['after']:.2f} us after (`speed_probe`; on this shared VM it switches between about 0.8 and 2 us, at "
            "times within seconds, and the single-query rows move with it).")


def machine_info() -> dict:
    info = {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "platform": platform.platform()}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        info["load_average"] = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        pass
    return info


def _infer_module():
    """The colleague's inference module, or None while it does not exist in this build."""
    try:
        from .. import infer
    except ModuleNotFoundError as e:
        if e.name and e.name.endswith("infer"):
            return None
        raise
    return infer


# ---------------------------------------------------------------------------------------------------
# numpy forward passes of the camera / feature stage (the fast path of the forward rows)


def np_camera_feature(T_world_ee: np.ndarray, p_ee: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray) -> np.ndarray:
    """T_world_ee (B, 4, 4), p_ee (m, 3), K (c, 4), T_cam_world (c, 4, 4) -> uv (B, c, m, 2) (no visibility)."""
    p_world = p_ee @ np.swapaxes(T_world_ee[:, :3, :3], -1, -2) + T_world_ee[:, None, :3, 3]  # (B, m, 3)
    p_cam = p_world[:, None] @ np.swapaxes(T_cam_world[:, :3, :3], -1, -2) + T_cam_world[:, None, :3, 3]  # (B, c, m, 3)
    z = np.maximum(p_cam[..., 2:], 1e-6)
    return p_cam[..., :2] / z * K[:, None, :2] + K[:, None, 2:]


def np_pose_pixel_jacobian(T_world_ee: np.ndarray, p_ee: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray):
    """Pixels and their Jacobian with respect to the body perturbation T_world_ee exp([rho, phi]).

    T_world_ee (4, 4) -> uv (c, m, 2), J (c, m, 2, 6). With p = R p_ee + t and the retraction of
    ``durablevs.geometry.se3_exp`` (rotation and translation decoupled): dp/drho = R, dp/dphi = -R [p_ee]x;
    the pinhole derivative is [[fx/Z, 0, -fx X/Z^2], [0, fy/Z, -fy Y/Z^2]] on p_cam = R_c p + t_c.
    """
    R, t = T_world_ee[:3, :3], T_world_ee[:3, 3]
    m = p_ee.shape[0]
    px = np.zeros((m, 3, 3))
    px[:, 0, 1], px[:, 0, 2], px[:, 1, 2] = -p_ee[:, 2], p_ee[:, 1], -p_ee[:, 0]
    px[:, 1, 0], px[:, 2, 0], px[:, 2, 1] = p_ee[:, 2], -p_ee[:, 1], p_ee[:, 0]
    dp = np.concatenate([np.broadcast_to(R, (m, 3, 3)), -R @ px], -1)  # (m, 3, 6)
    p_world = p_ee @ R.T + t
    Rc = T_cam_world[:, :3, :3]
    p_cam = p_world[None] @ np.swapaxes(Rc, -1, -2) + T_cam_world[:, None, :3, 3]  # (c, m, 3)
    z = np.maximum(p_cam[..., 2], 1e-6)
    f = K[:, None, :2]
    uv = p_cam[..., :2] / z[..., None] * f + K[:, None, 2:]
    D = np.zeros(p_cam.shape[:2] + (2, 3))
    D[..., 0, 0] = f[..., 0] / z
    D[..., 1, 1] = f[..., 1] / z
    D[..., :, 2] = -f * p_cam[..., :2] / (z * z)[..., None]
    J = D @ (Rc[:, None] @ dp[None])  # (c, m, 2, 6)
    return uv, J


def np_pose_loss_gradient(T: np.ndarray, J: np.ndarray, T_goal: np.ndarray) -> np.ndarray:
    """Gradient over q of |R - R_g|^2 + |t - t_g|^2 from the geometric Jacobian J (6, n) = [v; w] at pose T.

    A joint speed moves t at v and turns R at dR = [w]x R, so d/dq_i = 2 (v_i . (t - t_g) + w_i . a) with
    a = vex-like contraction of G = (R - R_g) R^T: <G, [w]x> = w . (G32 - G23, G13 - G31, G21 - G12)."""
    G = (T[:3, :3] - T_goal[:3, :3]) @ T[:3, :3].T
    a = np.array([G[2, 1] - G[1, 2], G[0, 2] - G[2, 0], G[1, 0] - G[0, 1]])
    return 2 * (J[:3].T @ (T[:3, 3] - T_goal[:3, 3]) + J[3:].T @ a)


# ---------------------------------------------------------------------------------------------------
# Table II: the speed benchmark


def _bench_setup(seed: int = 0, R: int = 50):
    from ..sim.synthetic import make_cell

    cell = make_cell("ur5", 2, seed)  # 6-DoF UR5, 3 markers = 12 features, 2 cameras
    rng = np.random.default_rng(7000 + seed)
    q = cell.sample_joints(R, rng)
    target = cell.render(q)  # (R, c, m, 2) noise-free pixels, NaN where a marker is not detected
    warm = q + rng.normal(0.0, 0.05, q.shape)  # one servo step away: the guess of every warm query
    return cell, q, target, warm


def _best(variants: dict) -> tuple[str, dict]:
    ok = {k: v for k, v in variants.items() if v.get("median_s") is not None}
    k = min(ok, key=lambda k: ok[k]["median_s"])
    return k, ok[k]


def bench(repeats: int = 50, *, learn_repeats: int = 3, lbfgs_learn_repeats: int = 1, seed: int = 0,
          skip: tuple = (), log: Log = _quiet) -> dict:
    """Time every Table II query for one target at a time: ours (each candidate implementation; the fastest is
    "ours") and the reference (the paper's way: autograd on the nn.Module; L-BFGS for inference and learning).

    Returns ``{"queries": {row: {"median_s", "implementation", "variants", ...}}, "reference": {row:
    {"median_s", "implementation", ...}}, "speedup": {row: reference / ours}, "paper_s": {...},
    "vs_paper": {row: paper / ours}, "setup": {...}}``. Rows in ``skip`` (keys of ``TABLE2`` or "learn" /
    "infer") are left out of the timing and reported with ``"status": "skipped"``.
    """
    from ..geometry import make_T, se3_exp, so3_exp
    from ..learn import pixel_residual
    from ..model import cameras as cam_fn, fk, predict, structure
    from ..solvers import Var, lbfgs_minimize

    torch.set_num_threads(1)
    probe_before = speed_probe()
    R = max(1, int(repeats))
    cell, q_np, target, warm = _bench_setup(seed, max(R, 8))
    model = cell.true_model()
    P = model.params()
    Tb, dh, p_ee, K, Tcw = P.astuple()
    q_t = torch.as_tensor(q_np)
    obs = torch.as_tensor(np.isfinite(target).all(-1).astype(np.float64))  # (R, c, m)
    tgt_t = torch.as_tensor(np.nan_to_num(target))
    with torch.no_grad():
        Tee_t = fk(q_t, Tb, dh)  # (R, 4, 4) true poses
    Tee_np = Tee_t.numpy()
    infer = _infer_module()
    A = infer.prepare(model) if infer is not None and hasattr(infer, "prepare") else None
    K_np, Tcw_np, p_np = K.numpy(), Tcw.numpy(), p_ee.numpy()
    N = len(q_np)
    queries: dict = {}
    reference: dict = {}

    def skipped(row):
        return row in skip or (row.startswith("learn") and "learn" in skip) or (row.startswith("infer") and "infer" in skip)

    def paper_module():
        """A fresh DVSModel whose parameters require grad (what the paper's code timed)."""
        from ..model import DVSModel

        return DVSModel.from_params(P)

    ref_model = paper_module()

    def sq_loss(uv, obs_i, tgt_i):
        return (((uv - tgt_i) ** 2).sum(-1) * obs_i).sum()

    # ---- forward rows
    rows: dict = {}
    rows["forward_kinematics"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(fk, q_t[i], Tb, dh),
         **({"numpy (durablevs.infer.fk_np)": lambda i: infer.fk_np(A, q_np[i:i + 1])} if A is not None else {})},
        ("autograd nn.Module (Kinematics.forward, parameters requiring grad)", lambda i: ref_model.kinematics(q_t[i])),
    )
    rows["forward_camera_feature"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(lambda T: cam_fn(structure(T, p_ee), K, Tcw), Tee_t[i]),
         "numpy (np_camera_feature)": lambda i: np_camera_feature(Tee_np[i:i + 1], p_np, K_np, Tcw_np)},
        ("autograd nn.Module (Cameras(FeatureStructure(T)))", lambda i: ref_model.cameras(ref_model.features(Tee_t[i]))),
    )
    rows["forward_full_model"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(predict, q_t[i], Tb, dh, p_ee, K, Tcw),
         **({"numpy (infer.fk_np + np_camera_feature)":
             lambda i: np_camera_feature(infer.fk_np(A, q_np[i:i + 1]), p_np, K_np, Tcw_np)} if A is not None else {})},
        ("autograd nn.Module (DVSModel.forward)", lambda i: ref_model(q_t[i])),
    )

    # ---- gradient rows: gradient of the squared pixel (pose) error with respect to the query variable
    def grad_full_backward(i):
        q = q_t[i].clone().requires_grad_()
        uv, _, _ = predict(q, Tb, dh, p_ee, K, Tcw)
        return torch.autograd.grad(sq_loss(uv, obs[i], tgt_t[i]), q)[0]

    def grad_full_jacfwd(i):
        from torch.func import jacfwd

        J = jacfwd(lambda q: predict(q, Tb, dh, p_ee, K, Tcw)[0])(q_t[i])  # (c, m, 2, n)
        with torch.no_grad():
            r = (predict(q_t[i], Tb, dh, p_ee, K, Tcw)[0] - tgt_t[i]) * obs[i][..., None]
        return 2 * torch.einsum("cmk,cmkn->n", r, J)

    def grad_full_numpy(i):
        uv, J, _ = infer.image_jacobian_np(A, q_np[i:i + 1])
        r = np.nan_to_num(uv[0] - target[i])
        return 2 * np.einsum("cmk,cmkn->n", r, J[0])

    def grad_full_ref(i):
        q = q_t[i].clone().requires_grad_()
        ref_model.zero_grad(set_to_none=True)
        uv, _ = ref_model(q)
        sq_loss(uv, obs[i], tgt_t[i]).backward()
        return q.grad

    rows["gradient_full_model"] = (
        {"torch autograd backward (d loss / d q)": grad_full_backward,
         "torch.func.jacfwd (d uv / d q, then 2 J^T r)": grad_full_jacfwd,
         **({"numpy analytic Jacobian (infer.image_jacobian_np, then 2 J^T r)": grad_full_numpy} if A is not None else {})},
        ("autograd nn.Module, loss.backward() (all parameters require grad)", grad_full_ref),
    )

    T_goal = Tee_t.roll(1, 0)  # pose targets: another sample's pose

    def pose_loss(T, i):
        return ((T[:3, :] - T_goal[i, :3, :]) ** 2).sum()

    def grad_kin_backward(i):
        q = q_t[i].clone().requires_grad_()
        return torch.autograd.grad(pose_loss(fk(q, Tb, dh), i), q)[0]

    def grad_kin_jacfwd(i):
        from torch.func import jacfwd

        J = jacfwd(lambda q: fk(q, Tb, dh))(q_t[i])  # (4, 4, n)
        with torch.no_grad():
            r = fk(q_t[i], Tb, dh)[:3, :] - T_goal[i, :3, :]
        return 2 * torch.einsum("ij,ijn->n", r, J[:3])

    Tg_np = T_goal.numpy()

    def grad_kin_numpy(i):
        T, J = infer.geometric_jacobian_np(A, q_np[i:i + 1])  # (1, 6, n) [linear; angular] in the world
        return np_pose_loss_gradient(T[0], J[0], Tg_np[i])

    def grad_kin_ref(i):
        q = q_t[i].clone().requires_grad_()
        ref_model.zero_grad(set_to_none=True)
        pose_loss(ref_model.kinematics(q), i).backward()
        return q.grad

    rows["gradient_kinematics"] = (
        {"torch autograd backward (d loss / d q)": grad_kin_backward,
         "torch.func.jacfwd (d T / d q, then the chain rule)": grad_kin_jacfwd,
         **({"numpy geometric Jacobian (infer.geometric_jacobian_np, 6 x n)": grad_kin_numpy} if A is not None else {})},
        ("autograd nn.Module, loss.backward() (all parameters require grad)", grad_kin_ref),
    )

    z6 = torch.zeros(6, dtype=torch.float64)

    def cf_uv(delta, i):
        return cam_fn(structure(Tee_t[i] @ se3_exp(delta), p_ee), K, Tcw)[0]

    def grad_cf_backward(i):
        d = z6.clone().requires_grad_()
        return torch.autograd.grad(sq_loss(cf_uv(d, i), obs[i], tgt_t[i]), d)[0]

    def grad_cf_jacfwd(i):
        from torch.func import jacfwd

        J = jacfwd(lambda d: cf_uv(d, i))(z6)  # (c, m, 2, 6)
        with torch.no_grad():
            r = (cf_uv(z6, i) - tgt_t[i]) * obs[i][..., None]
        return 2 * torch.einsum("cmk,cmkn->n", r, J)

    def grad_cf_numpy(i):
        uv, J = np_pose_pixel_jacobian(Tee_np[i], p_np, K_np, Tcw_np)
        r = np.nan_to_num(uv - target[i])
        return 2 * np.einsum("cmk,cmkn->n", r, J)

    Tee_rv = [torch.as_tensor(_rotvec(Tee_np[i, :3, :3])) for i in range(N)]

    def grad_cf_ref(i):
        rv = Tee_rv[i].clone().requires_grad_()
        t = Tee_t[i, :3, 3].clone().requires_grad_()
        ref_model.zero_grad(set_to_none=True)
        uv, _, _ = ref_model.cameras(ref_model.features(make_T(so3_exp(rv), t)))
        sq_loss(uv, obs[i], tgt_t[i]).backward()
        return rv.grad

    rows["gradient_camera_feature"] = (
        {"torch autograd backward (d loss / d pose)": grad_cf_backward,
         "torch.func.jacfwd (d uv / d pose, then 2 J^T r)": grad_cf_jacfwd,
         "numpy analytic Jacobian (np_pose_pixel_jacobian, then 2 J^T r)": grad_cf_numpy},
        ("autograd nn.Module, loss.backward() (all parameters require grad)", grad_cf_ref),
    )

    for row, (variants, (ref_name, ref_fn)) in rows.items():
        if skipped(row):
            continue
        vs = {}
        for name, fn in variants.items():
            vs[name] = time_call(lambda i, fn=fn: fn(i % N), R)
        best_name, best = _best(vs)
        queries[row] = {**best, "implementation": best_name, "variants": vs}
        if row.startswith("gradient"):  # every variant computes the same gradient: check it at sample 0
            outs = {name: _flat(fn(0)) for name, fn in variants.items()}
            first = next(iter(outs.values()))
            queries[row]["max_abs_difference_to_autograd"] = {name: float(np.abs(o - first).max()) for name, o in outs.items()}
        reference[row] = {**time_call(lambda i: ref_fn(i % N), R), "implementation": ref_name}
        log(f"  {row}: ours {best['median_s'] * 1e3:.3f} ms ({best_name}), reference "
            f"{reference[row]['median_s'] * 1e3:.3f} ms")

    # ---- inference rows
    def lbfgs_pose(i):
        obs_i, tgt_i = obs[i:i + 1], tgt_t[i:i + 1]
        T0 = torch.as_tensor(_fk_np_torch(warm[i:i + 1], Tb, dh))

        def res(v):
            uv, front, depth = cam_fn(structure(v["T"], p_ee), K, Tcw)
            return pixel_residual(uv, front, depth, tgt_i, obs_i, K), None

        out = lbfgs_minimize(res, {}, {"T": Var(T0.clone(), "se3_right")}, max_iter=500, ftol=1e-14)
        return out.values["T"]

    def lbfgs_ik(i):
        p_t = structure(Tee_t[i:i + 1], p_ee)  # (1, m, 3)

        def res(v):
            return (structure(fk(v["q"], Tb, dh), p_ee) - p_t).reshape(1, -1), None

        out = lbfgs_minimize(res, {}, {"q": Var(torch.as_tensor(warm[i:i + 1]).clone())}, group=3, max_iter=500,
                             ftol=1e-14)
        return out.values["q"]

    def lbfgs_joints_image(i):
        obs_i, tgt_i = obs[i:i + 1], tgt_t[i:i + 1]

        def res(v):
            uv, front, depth = predict(v["q"], Tb, dh, p_ee, K, Tcw)
            return pixel_residual(uv, front, depth, tgt_i, obs_i, K), None

        out = lbfgs_minimize(res, {}, {"q": Var(torch.as_tensor(warm[i:i + 1]).clone())}, max_iter=500, ftol=1e-14)
        return out.values["q"]

    Tee_warm = _fk_np_torch(warm, Tb, dh)
    inf_rows = {
        "infer_pose_from_image": (
            (lambda i: infer.pose_from_image(A, target[i:i + 1])) if infer is not None else None,
            "durablevs.infer.pose_from_image, no start needed (closed-form multi-camera pose, checked by its pixel "
            "residual; Gauss-Newton when that is not exact)",
            lbfgs_pose, "autograd + L-BFGS over the pose (durablevs.solvers.lbfgs_minimize), from the warm start"),
        "infer_joints_from_pose": (
            (lambda i: infer.joints_from_pose(A, Tee_np[i:i + 1], warm[i:i + 1])) if infer is not None else None,
            "durablevs.infer.joints_from_pose (warm start)",
            lbfgs_ik, "autograd + L-BFGS over the joints (3-D feature residual), same start"),
        "infer_joints_from_image": (
            (lambda i: infer.joints_from_image(A, target[i:i + 1], q0=warm[i:i + 1])) if infer is not None else None,
            "durablevs.infer.joints_from_image (warm start)",
            lbfgs_joints_image, "autograd + L-BFGS over the joints (pixel residual), same start"),
    }
    R_ref = max(1, min(R, 20))  # L-BFGS queries take tens of ms each
    for row, (fn, name, ref_fn, ref_name) in inf_rows.items():
        if skipped(row):
            continue
        if fn is None:
            queries[row] = {"median_s": None, "status": "not available",
                            "implementation": "durablevs.infer is not in this build"}
        else:
            queries[row] = {**time_call(lambda i, fn=fn: fn(i % N), R), "implementation": name}
        reference[row] = {**time_call(lambda i: ref_fn(i % N), R_ref, warmup=1), "implementation": ref_name}
        ours = queries[row]["median_s"]
        log(f"  {row}: ours {'n/a' if ours is None else f'{ours * 1e3:.3f} ms'}, reference "
            f"{reference[row]['median_s'] * 1e3:.3f} ms")
    if infer is not None and not skipped("infer_pose_from_image"):
        # the same query from the warm start, and both on noisy targets (exact pixels make the closed-form start
        # exact; detected pixels are not, and then a warm start one servo step away takes fewer steps)
        noisy = target + np.random.default_rng(8000 + seed).normal(0.0, 0.4, target.shape)
        row = queries["infer_pose_from_image"]
        # (the first variant on exact targets is the row's own call, timed again later in the run: it shows how
        # far the machine's phase moves a single-query median)
        calls = {"no start (closed-form pose)": lambda i, t: infer.pose_from_image(A, t[i:i + 1]),
                 "warm start (Gauss-Newton from the pose one servo step away)":
                     lambda i, t: infer.pose_from_image(A, t[i:i + 1], Tee_warm[i:i + 1])}
        row["variants"] = {}
        for px, tg in ((0.0, target), (0.4, noisy)):
            for name, f in calls.items():
                key = name if px == 0 else f"{name}, targets with {px} px noise"
                row["variants"][key] = {**time_call(lambda i, f=f, tg=tg: f(i % N, tg), R), "pixel_noise_px": px}
        Tp = np.concatenate([infer.pose_from_image(A, target[i:i + 1])[0] for i in range(N)])
        row["max_abs_error_to_truth"] = float(np.abs(Tp - Tee_np[:N]).max())
        log("  infer_pose_from_image variants: " + ", ".join(
            f"{k}: {v['median_s'] * 1e3:.3f} ms" for k, v in row["variants"].items()))
    if infer is not None and not skipped("infer_joints_from_image"):
        # accuracy of the timed answers (both must converge for the ratio to mean anything)
        qo = np.concatenate([infer.joints_from_image(A, target[i:i + 1], q0=warm[i:i + 1])[0] for i in range(N)])
        qr = np.concatenate([lbfgs_joints_image(i).detach().numpy() for i in range(min(N, R_ref))])
        queries["infer_joints_from_image"]["residual_px_median"] = _px_rms(model, qo, target)
        reference["infer_joints_from_image"]["residual_px_median"] = _px_rms(model, qr, target[:len(qr)])
        # the cold query (no guess: multi-start), for servoing from an unknown state
        queries["infer_joints_from_image_cold"] = {
            **time_call(lambda i: infer.joints_from_image(A, target[i % N:i % N + 1]), max(1, min(R, 10)), warmup=1),
            "implementation": "durablevs.infer.joints_from_image without a guess (multi-start)"}

    # ---- learning
    if not skipped("learn_50_samples"):
        from ..learn import error_stats, learn

        tr = cell.dataset(50, 1000 + seed, 0.4)
        te = cell.dataset(100, 2000 + seed, 0.4)
        errs = {}

        def run(method):
            def f(_i):
                res = learn(tr, method=method, seed=seed)
                errs[method] = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
            return f

        queries["learn_50_samples"] = {**time_call(run("dvs"), learn_repeats, warmup=1),
                                       "implementation": "durablevs.learn.learn(method='dvs'): Levenberg-Marquardt"}
        queries["learn_50_samples"]["test_error_px"] = errs["dvs"]
        log(f"  learn_50_samples: ours {queries['learn_50_samples']['median_s']:.2f} s")
        reference["learn_50_samples"] = {**time_call(run("lbfgs"), lbfgs_learn_repeats, warmup=0),
                                         "implementation": "durablevs.learn.learn(method='lbfgs'): autograd + L-BFGS, "
                                                           "same stages and starts"}
        reference["learn_50_samples"]["test_error_px"] = errs["lbfgs"]
        log(f"  learn_50_samples: reference {reference['learn_50_samples']['median_s']:.2f} s")

    speedup, vs_paper = {}, {}
    for row in list(queries):
        o = queries[row].get("median_s")
        r = reference.get(row, {}).get("median_s")
        if row in reference:
            speedup[row] = None if (o is None or r is None) else r / o
        paper = TABLE2.get(row, (None, None))[1]
        if paper is not None:
            vs_paper[row] = None if o is None else paper / o
    for row in TABLE2:
        if row not in queries and skipped(row):
            queries[row] = {"median_s": None, "status": "skipped"}
    return {"queries": queries, "reference": reference, "speedup": speedup,
            "paper_s": {k: v[1] for k, v in TABLE2.items()}, "vs_paper": vs_paper,
            "setup": {"robot": "ur5 (synthetic)", "n": cell.n, "m": cell.m, "c": cell.c, "repeats": R,
                      "reference_inference_repeats": R_ref, "learn_repeats": learn_repeats,
                      "lbfgs_learn_repeats": lbfgs_learn_repeats, "one_query_per_call": True,
                      "infer_available": infer is not None,
                      "numpy_small_matmul_us": {"before": probe_before, "after": speed_probe()}, **machine_info()}}


def _flat(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def _nograd(fn, *args):
    with torch.no_grad():
        return fn(*args)


def _rotvec(Rm: np.ndarray) -> np.ndarray:
    from ..geometry import rotvec_from_matrix

    return rotvec_from_matrix(Rm)


def _fk_np_torch(q: np.ndarray, Tb, dh) -> np.ndarray:
    from ..model import fk

    with torch.no_grad():
        return fk(torch.as_tensor(q), Tb, dh).numpy()


def _px_rms(model, q: np.ndarray, target: np.ndarray) -> float:
    """Median over queries of the RMS pixel distance between the model at q and the target (observed features)."""
    uv = model.predict_np(q)
    d = np.linalg.norm(uv - target, axis=-1)
    obs = np.isfinite(target).all(-1)
    per = [float(np.sqrt(np.nanmean(d[t][obs[t]] ** 2))) for t in range(len(q)) if obs[t].any()]
    return float(np.median(per)) if per else float("nan")


def bench_markdown(b: dict) -> str:
    """The speed table: ours, the reference in the same run, the ratio, and the paper's figure (quoted)."""
    def ms(x, seconds=False):  # the learning row in seconds throughout
        return "n/a" if x is None else (f"{x * 1e3:.3f} ms" if x < 1 and not seconds else f"{x:.2f} s")

    def rat(x):
        return "n/a" if x is None else f"{x:.1f}x"

    lines = ["| query | ours (median) | reference (median, same run) | speed-up vs reference | paper (quoted, "
             "other machine) | paper / ours | ours: implementation |",
             "|---|---|---|---|---|---|---|"]
    for row, (label, paper) in TABLE2.items():
        q = b["queries"].get(row, {})
        r = b["reference"].get(row, {})
        p = PAPER_LEARN_TEXT if row == "learn_50_samples" else ms(paper)
        impl = q.get("status") or q.get("implementation", "")
        sec = row.startswith("learn")
        lines.append(f"| {label} | {ms(q.get('median_s'), sec)} | {ms(r.get('median_s'), sec)} | "
                     f"{rat(b['speedup'].get(row))} | "
                     f"{p} | {rat(b['vs_paper'].get(row))} | {impl} |")
    paper_pose = TABLE2["infer_pose_from_image"][1]
    for name, v in b["queries"].get("infer_pose_from_image", {}).get("variants", {}).items():
        if v.get("median_s") is not None:
            lines.append(f"| (extra) Infer Pose from Image, {name} | {ms(v['median_s'])} | | | {ms(paper_pose)} | "
                         f"{rat(paper_pose / v['median_s'])} | |")
    if "infer_joints_from_image_cold" in b["queries"]:
        q = b["queries"]["infer_joints_from_image_cold"]
        lines.append(f"| (extra) Infer Joints from Image, no guess | {ms(q['median_s'])} | | | | | {q['implementation']} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# Table I: data efficiency

METHODS_T1 = ("nn1", "nn2", "nn3", "nn4", "nofull", "onlyfull", "dvs", "true")
LABELS_T1 = {"nn1": "NN1", "nn2": "NN2", "nn3": "NN3", "nn4": "NN4", "nofull": "DVS-NoFull",
             "onlyfull": "DVS-OnlyFull", "dvs": "DVS", "true": "true model (floor)"}
# environment -> (kind, robot, the paper's environment whose numbers are quoted beside it)
ENVIRONMENTS = {
    "ur5-synthetic": ("synthetic", "ur5", "UR5 (sim)"),
    "xarm6-synthetic": ("synthetic", "xarm6", "Xarm (sim)"),
    "ur5-pybullet": ("pybullet", "ur5", "UR5 (sim)"),
    "xarm6-pybullet": ("pybullet", "xarm6", "Xarm (sim)"),
}
NOISE_PX = 0.4  # synthetic cells: pixel noise sigma (the PyBullet cells have the detector's own noise)
TEST_SAMPLES = 100


def pybullet_available() -> bool:
    """True when the PyBullet cells and their data collector can run here."""
    try:
        from ..sim import pybullet_cell

        if not hasattr(pybullet_cell, "collect_dataset"):
            return False
        import pybullet  # noqa: F401
    except ImportError:
        return False
    return True


def _cell_data(env: str, seed: int, n_train: int, log: Log):
    """One cell of an environment: (train Dataset with n_train samples, test Dataset, floor error function).

    The floor is the pixel error of the true geometry on the test samples: for synthetic cells the true
    model; for PyBullet cells the analytic projection of the true marker corners against the detections."""
    from ..data import Dataset
    from ..learn import error_stats

    kind, robot, _ = ENVIRONMENTS[env]
    if kind == "synthetic":
        from ..sim.synthetic import make_cell

        cell = make_cell(robot, 2, seed)  # 3 markers = 12 features, 2 cameras
        tr = cell.dataset(n_train, 1000 + seed, NOISE_PX)
        te = cell.dataset(TEST_SAMPLES, 2000 + seed, NOISE_PX)
        floor = error_stats(cell.true_model().predict_np(te.joints), te.pixels)
        return tr, te, floor
    from ..sim.pybullet_cell import PyBulletCell, collect_dataset, project_points

    t0 = time.perf_counter()
    with PyBulletCell(robot, n_cameras=2, seed=seed) as cell:
        d_tr = collect_dataset(cell, n_train, seed=1000 * seed + 1)
        d_te = collect_dataset(cell, TEST_SAMPLES, seed=1000 * seed + 2)
    log(f"  collected {env} cell {seed}: {n_train} + {TEST_SAMPLES} rendered samples in {time.perf_counter() - t0:.1f} s")

    def ds(d):
        return Dataset(d["joints"], d["pixels"], d["image_size"], d["intrinsics"], None, {})

    truth = np.stack([project_points(d_te["true_intrinsics"], d_te["true_T_cam_world"], p)[0] for p in d_te["true_p_world"]])
    return ds(d_tr), ds(d_te), error_stats(truth, d_te["pixels"])


def run_method(method: str, tr, te, seed: int, log: Log = _quiet) -> dict:
    """Learn with one Table I method on ``tr`` and evaluate on ``te``: {"test", "seconds", "train"}."""
    from ..learn import error_stats, learn

    t0 = time.perf_counter()
    try:
        if method.startswith("nn"):
            from ..baselines import learn_nn

            model, info = learn_nn(tr, method, seed=seed)
            train = info["train_error"]["mean"]
        else:
            res = learn(tr, method=method, seed=seed)
            model, train = res.model, res.train_error["mean"]
        secs = time.perf_counter() - t0
        test = error_stats(model.predict_np(te.joints), te.pixels)
        e = test["mean"] if test["behind_camera"] == 0 else float("inf")
    except DVSError as ex:  # a failed fit counts as a failure of the method, not a crash of the table
        log(f"    {method}: failed ({ex})")
        return {"test": float("inf"), "seconds": time.perf_counter() - t0, "train": float("nan"), "error": str(ex)}
    return {"test": float(e), "seconds": secs, "train": float(train)}


def _summary(values: list) -> dict:
    v = np.asarray(values, dtype=np.float64)
    fin = v[np.isfinite(v)]
    out = {"mean": float(v.mean()) if len(fin) == len(v) else float("inf"), "cells": len(v), "failed": int(len(v) - len(fin))}
    if len(fin):
        out.update({"median": float(np.median(fin)), "std": float(fin.std(ddof=1)) if len(fin) > 1 else 0.0,
                    "min": float(fin.min()), "max": float(fin.max())})
    return out


def table1(envs=("ur5-synthetic", "xarm6-synthetic"), sizes=(50, 75, 100), cells: int = 3,
           methods=METHODS_T1, log: Log = _quiet) -> dict:
    """Run Table I. Returns {"config", "rows": [{env, samples, method, summary, per_cell}], "seconds"}.

    Per cell (seed s) the training sets are nested (the first N of one 100-sample draw) so that the curves
    over N compare like with like; the 100 test samples are a separate draw of the same cell."""
    t_all = time.perf_counter()
    unknown = [e for e in envs if e not in ENVIRONMENTS]
    if unknown:
        raise DVSError(f"unknown environment(s) {unknown}; expected some of {', '.join(ENVIRONMENTS)}")
    bad = [m for m in methods if m not in METHODS_T1]
    if bad:
        raise DVSError(f"unknown method(s) {bad}; expected some of {', '.join(METHODS_T1)}")
    sizes = sorted(int(s) for s in sizes)
    per: dict = {}  # (env, N, method) -> list of per-cell dicts
    for env in envs:
        for s in range(cells):
            full_tr, te, floor = _cell_data(env, s, max(sizes), log)
            for N in sizes:
                tr = full_tr.subset(np.arange(N))
                for method in methods:
                    if method == "true":
                        r = {"test": floor["mean"], "seconds": 0.0, "train": float("nan")}
                    else:
                        r = run_method(method, tr, te, s, log)
                    r["cell"] = s
                    per.setdefault((env, N, method), []).append(r)
                    log(f"  {env} cell {s} N={N} {method}: test {r['test']:.3f} px ({r['seconds']:.1f} s)")
    rows = []
    for (env, N, method), rs in per.items():
        rows.append({"env": env, "samples": N, "method": method,
                     "test_px": _summary([r["test"] for r in rs]),
                     "seconds_median": float(np.median([r["seconds"] for r in rs])),
                     "per_cell": rs})
    return {"config": {"envs": list(envs), "sizes": sizes, "cells": cells, "methods": list(methods),
                       "test_samples": TEST_SAMPLES, "noise_px_synthetic": NOISE_PX, "cameras": 2, "features": 12},
            "rows": rows, "checks": table1_checks(rows), "seconds": time.perf_counter() - t_all}


def _row(rows, env, N, method):
    for r in rows:
        if r["env"] == env and r["samples"] == N and r["method"] == method:
            return r
    return None


def table1_checks(rows: list) -> list:
    """The claims the issue asks to show, per environment at its smallest training size:
    DVS within 1.1x the floor, and >= 5x lower than the best neural baseline."""
    out = []
    envs = sorted({r["env"] for r in rows}, key=list(ENVIRONMENTS).index)
    for env in envs:
        N = min(r["samples"] for r in rows if r["env"] == env)
        d, fl = _row(rows, env, N, "dvs"), _row(rows, env, N, "true")
        nns = [_row(rows, env, N, m) for m in ("nn1", "nn2", "nn3", "nn4")]
        nns = [r for r in nns if r is not None]
        c = {"env": env, "samples": N}
        if d is not None and fl is not None:
            c["dvs_over_floor"] = d["test_px"]["mean"] / fl["test_px"]["mean"]
            c["dvs_within_1.1x_floor"] = bool(c["dvs_over_floor"] <= 1.1)
            # per cell too: the mean can hide one bad cell
            pc = [a["test"] / b["test"] for a, b in zip(d["per_cell"], fl["per_cell"])]
            c["dvs_over_floor_worst_cell"] = float(max(pc))
        if d is not None and nns:
            best = min(nns, key=lambda r: r["test_px"]["mean"])
            c["best_nn"] = best["method"]
            c["best_nn_over_dvs"] = best["test_px"]["mean"] / d["test_px"]["mean"]
            c["dvs_5x_better_than_best_nn"] = bool(c["best_nn_over_dvs"] >= 5)
        out.append(c)
    return out


def _fmt(x, p=2):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    if isinstance(x, float) and math.isinf(x):
        return "fail"
    return f"{x:.{p}f}"


def table1_markdown(t: dict) -> str:
    """One block per environment: rows = training sizes, columns = methods, "ours mean +- std (paper)"."""
    rows = t["rows"]
    methods = [m for m in METHODS_T1 if m in t["config"]["methods"]]
    out = []
    for env in t["config"]["envs"]:
        paper_env = ENVIRONMENTS[env][2]
        out.append(f"**{env}** ({t['config']['cells']} cells; in parentheses: the paper's {paper_env}, quoted)\n")
        out.append("| samples | " + " | ".join(LABELS_T1[m] for m in methods) + " |")
        out.append("|---|" + "---|" * len(methods))
        for N in t["config"]["sizes"]:
            cells_ = []
            for m in methods:
                r = _row(rows, env, N, m)
                if r is None:
                    cells_.append("")
                    continue
                s = r["test_px"]
                txt = _fmt(s["mean"])
                if s.get("std") is not None and s["cells"] > 1 and math.isfinite(s["mean"]):
                    txt += f" ± {_fmt(s['std'])}"
                if s.get("failed"):
                    txt += f" ({s['failed']} failed)"
                q = PAPER_TABLE1.get(paper_env, {}).get(N, {}).get(m)
                if q is not None:
                    txt += f" ({q:.2f})"
                cells_.append(txt)
            out.append(f"| {N} | " + " | ".join(cells_) + " |")
        out.append("")
    out.append("Mean test error (px) over the cells ± standard deviation across cells; parentheses: the paper's "
               "Table I (quoted, its own data and cells).")
    return "\n".join(out)


def checks_markdown(checks: list) -> str:
    lines = ["| environment | samples | DVS / floor (mean) | worst cell | within 1.1x | best NN | best NN / DVS | >= 5x |",
             "|---|---|---|---|---|---|---|---|"]
    for c in checks:
        yn = lambda b: "yes" if b else "**no**"  # noqa: E731
        lines.append(f"| {c['env']} | {c['samples']} | {_fmt(c.get('dvs_over_floor'), 3)} | "
                     f"{_fmt(c.get('dvs_over_floor_worst_cell'), 3)} | {yn(c.get('dvs_within_1.1x_floor'))} | "
                     f"{LABELS_T1.get(c.get('best_nn'), 'n/a')} | {_fmt(c.get('best_nn_over_dvs'), 1)} | "
                     f"{yn(c.get('dvs_5x_better_than_best_nn'))} |")
    return "\n".join(lines)


def jsonable(o):
    """Plain JSON types (numpy scalars/arrays -> Python; inf/NaN -> strings would break readers, so None)."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    return o


def _num(x) -> float:
    """Inverse of ``jsonable`` for numbers read back from a results file."""
    if x is None:
        return float("nan")
    if x == "inf":
        return float("inf")
    if x == "-inf":
        return float("-inf")
    return float(x)


# ---------------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


COLOURS = {"nn1": "#9ecae1", "nn2": "#6baed6", "nn3": "#3182bd", "nn4": "#08519c", "nofull": "#fdae6b",
           "onlyfull": "#e6550d", "dvs": "#31a354", "true": "black"}


def plot_table1(t: dict, path: str) -> None:
    """Test error vs training samples, one panel per environment, log scale; the paper's values as hollow marks."""
    plt = _plt()
    envs = t["config"]["envs"]
    fig, axes = plt.subplots(1, len(envs), figsize=(4.6 * len(envs), 3.8), squeeze=False)
    for ax, env in zip(axes[0], envs):
        paper_env = ENVIRONMENTS[env][2]
        for m in t["config"]["methods"]:
            rs = sorted([r for r in t["rows"] if r["env"] == env and r["method"] == m], key=lambda r: r["samples"])
            if not rs:
                continue
            x = [r["samples"] for r in rs]
            y = [_num(r["test_px"]["mean"]) for r in rs]
            y = [v if math.isfinite(v) else np.nan for v in y]
            ls = "--" if m == "true" else "-"
            ax.plot(x, y, ls, marker="o", ms=4, color=COLOURS[m], label=LABELS_T1[m])
            pq = [PAPER_TABLE1.get(paper_env, {}).get(N, {}).get(m) for N in x]
            if any(v is not None for v in pq):
                ax.plot(x, [np.nan if v is None else v for v in pq], ":", marker="o", ms=5, mfc="none",
                        color=COLOURS[m], lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel("training samples")
        ax.set_ylabel("mean test error (px)")
        ax.set_title(f"{env}  (hollow, dotted: paper's {paper_env}, quoted)", fontsize=9)
        ax.set_xticks(t["config"]["sizes"])
        ax.grid(alpha=0.3, which="both")
    from matplotlib.lines import Line2D

    handles, labels = axes[0][0].get_legend_handles_labels()
    handles.append(Line2D([], [], ls=":", marker="o", mfc="none", color="grey", lw=0.8))
    labels.append("paper (quoted)")
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_bench(b: dict, path: str) -> None:
    """Horizontal bars (log scale): ours, the reference of the same run, and the paper's figure (quoted)."""
    plt = _plt()
    rows = [r for r in TABLE2 if b["queries"].get(r, {}).get("median_s") is not None
            or b["reference"].get(r, {}).get("median_s") is not None]
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(rows) + 1.2))
    y = np.arange(len(rows))
    h = 0.27
    get = lambda d, r: _num(d.get(r, {}).get("median_s"))  # noqa: E731
    ax.barh(y - h, [get(b["queries"], r) for r in rows], h, color="#31a354", label="ours (median)")
    ax.barh(y, [get(b["reference"], r) for r in rows], h, color="#bdbdbd", label="reference: autograd / L-BFGS (same run)")
    ax.barh(y + h, [np.nan if TABLE2[r][1] is None else TABLE2[r][1] for r in rows], h, color="#fd8d3c",
            label="paper (quoted, other machine)")
    ax.set_yticks(y)
    ax.set_yticklabels([TABLE2[r][0] for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("seconds per query")
    ax.grid(alpha=0.3, axis="x", which="both")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------------
# learning accuracy over many cells (wraps durablevs.experiments.learning_eval)


def learning(cells: int = 10, samples=(50, 20), robots=("ur5", "xarm6", "iiwa7"), cameras=(2, 3),
             log: Log = _quiet) -> dict:
    """Learned / true-model test error ratio per robot, camera count and training size (``learning_eval``)."""
    from .learning_eval import run_cell, summarize

    t0 = time.perf_counter()
    rows, summary = [], []
    for T in samples:
        for robot in robots:
            for c in cameras:
                rs = [run_cell(robot, c, s, T) for s in range(cells)]
                for r in rs:
                    log(f"  learning {robot} c={c} T={T} cell {r['seed']}: ratio {r['ratio']:.3f} ({r['seconds']:.1f} s)")
                rows += rs
                summary.append(summarize(robot, c, T, rs))
    return {"summary": summary, "rows": rows, "seconds": time.perf_counter() - t0,
            "config": {"cells": cells, "samples": list(samples), "robots": list(robots), "cameras": list(cameras)}}


def learning_markdown(r: dict) -> str:
    lines = ["| robot | cameras | train samples | floor (px) | learned (px) | ratio median | ratio max | cells within "
             "target | learn time median (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for s in r["summary"]:
        lines.append(f"| {s['robot']} | {s['cameras']} | {s['samples']} | {_num(s['floor_px']):.3f} | "
                     f"{_num(s['test_px']):.3f} | {_num(s['ratio_median']):.3f} | {_num(s['ratio_max']):.3f} | "
                     f"{s['cells_within']}/{s['cells']} (<= {s['target']}x) | {_num(s['learn_s_median']):.2f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# the results page

PARTS = ("table1", "table2", "learning", "online", "servo")
COLLEAGUE_RUNS = {  # part -> (command, quick args, full args, figure written into --out)
    "online": ("online-eval", [["--scenario", "all", "--trials", "1"]], [["--scenario", "all", "--trials", "5"]],
               "online_eval.png"),
    "servo": ("servo-eval", [["--env", "synth-ur5", "--targets", "5", "--quiet"]],
              [["--env", "synth-ur5", "--targets", "50", "--quiet"], ["--env", "synth-xarm6", "--targets", "50", "--quiet"]],
              "servo_error.png"),
}


def _unjson(o):
    if isinstance(o, dict):
        return {k: _unjson(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_unjson(v) for v in o]
    if o == "inf":
        return float("inf")
    if o == "-inf":
        return float("-inf")
    return o


def _command_exists(name: str) -> bool:
    from ..cli import build_parser

    p = build_parser()
    for act in p._subparsers._group_actions:  # argparse keeps the sub-commands here
        if name in getattr(act, "choices", {}):
            return True
    return False


def _run_dvs(args: list, timeout: float) -> tuple[int, str, str]:
    env = dict(os.environ)
    src = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("OMP_NUM_THREADS", "1")
    try:
        r = subprocess.run([sys.executable, "-m", "durablevs.cli", *args], capture_output=True, text=True,
                           timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return 124, "", f"timed out after {timeout:.0f} s"
    return r.returncode, r.stdout, r.stderr


def run_colleague_part(part: str, quick: bool, fig_dir: str, log: Log = _quiet, timeout: float = 3600) -> dict:
    """Run ``dvs online-eval`` / ``dvs servo-eval`` (when this build has them); keep their table and figure."""
    import shutil
    import tempfile

    cmd, qargs, fargs, fig = COLLEAGUE_RUNS[part]
    if not _command_exists(cmd):
        return {"status": "not available", "command": f"dvs {cmd}"}
    runs = []
    for k, args in enumerate(qargs if quick else fargs):
        tmp = tempfile.mkdtemp(prefix=f"dvs-{part}-")
        full = [cmd, *args, "--out", tmp]
        log(f"  running dvs {' '.join(full[:-2])}")
        t0 = time.perf_counter()
        rc, out, err = _run_dvs(full, timeout)
        secs = time.perf_counter() - t0
        run = {"command": "dvs " + " ".join(a for a in full[:-2]), "seconds": secs, "rc": rc, "stdout": out.strip()}
        if rc != 0:
            run["error"] = (err.strip().splitlines() or ["(no message)"])[-1]
        src = os.path.join(tmp, fig)
        if os.path.exists(src):
            name = f"{part}_{k}.png" if len(fargs if not quick else qargs) > 1 else f"{part}.png"
            shutil.copyfile(src, os.path.join(fig_dir, name))
            run["figure"] = name
        shutil.rmtree(tmp, ignore_errors=True)
        runs.append(run)
        log(f"  dvs {cmd}: exit {rc} in {secs:.0f} s")
    return {"status": "ok" if all(r["rc"] == 0 for r in runs) else "failed", "runs": runs}


def results_page(out: str, *, quick: bool = False, sim: bool = False, parts=PARTS, quick_cfg: dict,
                 full_cfg: dict, log: Log = _quiet) -> dict:
    """(Re)run ``parts``, keep the others from ``out/results.json``, write ``out/results.md`` and its figures."""
    from ..serialize import write_json_atomic

    fig_dir = os.path.join(out, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    store_path = os.path.join(out, "results.json")
    store = {}
    if os.path.exists(store_path):
        try:
            with open(store_path) as f:
                store = _unjson(json.load(f))
        except (OSError, json.JSONDecodeError):
            store = {}
    cfgs = quick_cfg if quick else full_cfg
    flag = " --quick" if quick else ""
    seconds = {}
    for part in parts:
        t0, c0 = time.perf_counter(), _cpu_seconds()
        log(f"results: {part}{flag}")
        if part == "table1":
            c = cfgs["table1"]
            envs = ["ur5-synthetic", "xarm6-synthetic"] + (["ur5-pybullet", "xarm6-pybullet"] if sim and pybullet_available() else [])
            data = table1(envs, c["sizes"], c["cells"], log=log)
            command = f"dvs reproduce table1{flag}" + (" --sim" if sim else "")
        elif part == "table2":
            c = cfgs["table2"]
            data = bench(c["repeats"], learn_repeats=c["learn_repeats"], lbfgs_learn_repeats=c["lbfgs_learn_repeats"], log=log)
            command = f"dvs reproduce table2{flag} (= dvs bench{flag})"
        elif part == "learning":
            data = learning(**cfgs["learning"], log=log)
            command = f"dvs reproduce learning{flag}"
        else:
            data = run_colleague_part(part, quick, fig_dir, log)
            command = " ; ".join(r["command"] for r in data.get("runs", [])) or data.get("command", "")
        seconds[part] = time.perf_counter() - t0
        store[part] = {"data": data, "seconds": seconds[part], "cpu_seconds": _cpu_seconds() - c0,
                       "command": command, "quick": quick,
                       "machine": machine_info(), "date": time.strftime("%Y-%m-%d %H:%M")}
        write_json_atomic(store_path, jsonable(store))  # after each part: a long run keeps what it has done
    if "table1" in store:
        plot_table1(store["table1"]["data"], os.path.join(fig_dir, "table1_error_vs_samples.png"))
    if "table2" in store:
        plot_bench(store["table2"]["data"], os.path.join(fig_dir, "table2_speed.png"))
    quick_store = None
    qpath = os.path.join(out, "quick", "results.json")
    if not quick and os.path.exists(qpath):
        try:
            with open(qpath) as f:
                quick_store = _unjson(json.load(f))
        except (OSError, json.JSONDecodeError):
            quick_store = None
    page = os.path.join(out, "results.md")
    with open(page, "w") as f:
        f.write(page_markdown(store, quick_store))
    return {"page": page, "seconds": seconds}


def _cpu_seconds() -> float:
    """CPU time (user + system) of this process and its finished children: on a shared machine, the wall time a
    quiet single-threaded run would take (everything here runs on one thread)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _machine_line(m: dict) -> str:
    la = m.get("load_average")
    return (f"{m.get('cpu', 'unknown CPU')}, {m.get('cpus')} logical CPUs, load average {la} at the end of the run, "
            f"torch {m.get('torch')} ({m.get('torch_threads')} thread), numpy {m.get('numpy')}, Python {m.get('python')}")


def _header(entry: dict) -> str:
    cpu = entry.get("cpu_seconds")
    return (f"Command: `{entry['command']}` - run {entry['date']}, took **{entry['seconds']:.0f} s** wall"
            + (f" ({cpu:.0f} s CPU)" if cpu is not None else "")
            + f", {'quick variant' if entry['quick'] else 'full variant'}.  \nMachine: {_machine_line(entry['machine'])}.")


def ablation_notes(t: dict) -> str:
    """Facts about the ablations, computed from the table (so the page never contradicts its numbers)."""
    lines = []
    rows = t["rows"]
    for env in t["config"]["envs"]:
        for N in t["config"]["sizes"]:
            fl = _row(rows, env, N, "true")
            if fl is None:
                continue
            parts = []
            for m in ("nofull", "onlyfull", "dvs"):
                r = _row(rows, env, N, m)
                if r is None:
                    continue
                rat = [a["test"] / b["test"] for a, b in zip(r["per_cell"], fl["per_cell"])]
                bad = sum(1 for x in rat if not x <= 2.0)
                span = f"{rat[0]:.2f}x" if len(rat) == 1 else f"{min(rat):.2f}-{max(rat):.2f}x"
                parts.append(f"{LABELS_T1[m]} {span} the floor"
                             + (f", **{bad}/{len(rat)} cells > 2x**" if bad else ""))
            lines.append(f"- {env}, {N} samples: " + "; ".join(parts))
    return "\n".join(lines)


def _ratios(t: dict, env: str, N: int, method: str) -> list:
    r, fl = _row(t["rows"], env, N, method), _row(t["rows"], env, N, "true")
    if r is None or fl is None:
        return []
    return [a["test"] / b["test"] for a, b in zip(r["per_cell"], fl["per_cell"])]


def ablation_summary(t: dict) -> str:
    """What the ablations did, against what the paper says they do; every number computed from the table."""
    sizes, envs = t["config"]["sizes"], t["config"]["envs"]
    out = []
    fails = {N: [x for e in envs for x in _ratios(t, e, N, "onlyfull")] for N in sizes}
    if any(fails.values()):
        counts = ", ".join(f"{sum(1 for x in v if not x <= 2.0)}/{len(v)} cells at {N} samples" for N, v in fails.items() if v)
        out.append("**DVS-OnlyFull** (full-model learning only, from the default start: triangulated cameras and "
                   "structure, all-zero DH table) ends more than 2x above the floor (a local minimum) in " + counts +
                   ". The paper: it 'sometimes fails to learn accurate models, especially as we reduce the amount of "
                   "training data', and can match DVS at 75 or 100 samples.")
        lo, hi = min(s for s in fails if fails[s]), max(s for s in fails if fails[s])
        f_lo = sum(1 for x in fails[lo] if not x <= 2.0) / len(fails[lo])
        f_hi = sum(1 for x in fails[hi] if not x <= 2.0) / len(fails[hi])
        if hi > lo and f_hi >= 0.5:
            out.append(f"Where we differ: here more data helps DVS-OnlyFull little ({100 * f_lo:.0f} % of cells fail "
                       f"at {lo} samples, {100 * f_hi:.0f} % at {hi}), while the paper's OnlyFull reaches DVS's error "
                       "on the simulated xArm at 75 and 100 samples. Our OnlyFull runs Levenberg-Marquardt from the "
                       "all-zero DH table, where every joint axis is parallel to the first; which local minimum it "
                       "reaches depends on the cell more than on the amount of data. The conclusion of the ablation "
                       "is the same: without the first two stages, learning is unreliable.")
    nf = [x for e in envs for N in sizes for x in _ratios(t, e, N, "nofull")]
    if nf:
        better = total = 0
        for e in envs:
            for N in sizes:
                for a, b in zip(_ratios(t, e, N, "nofull"), _ratios(t, e, N, "dvs")):
                    total += 1
                    better += b < a
        out.append(f"**DVS-NoFull** (stages a and b, no full-model stage) is {min(nf):.2f}-{max(nf):.2f}x the floor, "
                   "much closer to it than in the paper (where it is 10-17x DVS): our kinematic stage identifies the "
                   "joint axes (product of exponentials) from the stage-a poses before refining the DH table, so what "
                   "is left without the full stage is mostly the error of the stage-a poses. The full stage still "
                   f"lowers the test error in {better} of {total} (environment, size, cell) cases.")
    d = [x for e in envs for N in sizes for x in _ratios(t, e, N, "dvs")]
    if d:
        out.append(f"**DVS** is {min(d):.3f}-{max(d):.3f}x the floor over every environment, size and cell.")
    nn = [(_row(t["rows"], e, N, m) or {}).get("test_px", {}).get("mean") for e in envs for N in sizes
          for m in ("nn1", "nn2", "nn3", "nn4")]
    nn = [x for x in nn if x is not None]
    if nn:
        out.append(f"**Neural baselines**: {min(nn):.1f}-{max(nn):.1f} px mean test error. They are stronger than "
                   "the paper's (input/output normalisation, early stopping, restarts) and still far from DVS.")
    return "\n\n".join(out)


def at_a_glance(store: dict) -> str:
    """The issue's must-show claims, each with its measured number (or 'not run')."""
    yn = lambda b: "yes" if b else "**no**"  # noqa: E731
    L = ["| claim | measured | holds |", "|---|---|---|"]
    if "table1" in store:
        ch = store["table1"]["data"]["checks"]
        for c in ch:
            L.append(f"| DVS within 1.1x the floor at {c['samples']} samples, {c['env']} | "
                     f"{_fmt(c.get('dvs_over_floor'), 3)}x (worst cell {_fmt(c.get('dvs_over_floor_worst_cell'), 3)}x) | "
                     f"{yn(c.get('dvs_within_1.1x_floor'))} |")
        for c in ch:
            L.append(f"| DVS >= 5x lower than the best neural baseline at {c['samples']} samples, {c['env']} | "
                     f"{LABELS_T1.get(c.get('best_nn'), 'n/a')} / DVS = {_fmt(c.get('best_nn_over_dvs'), 1)}x | "
                     f"{yn(c.get('dvs_5x_better_than_best_nn'))} |")
    if "table2" in store:
        b = store["table2"]["data"]
        q, r = b["queries"].get("learn_50_samples", {}), b["reference"].get("learn_50_samples", {})
        if q.get("median_s") is not None:
            L.append(f"| learn from 50 samples <= 3 s | {q['median_s']:.2f} s | {yn(q['median_s'] <= 3)} |")
            if r.get("median_s") is not None:
                sp = r["median_s"] / q["median_s"]
                L.append(f"| learn from 50 samples >= 20x faster than L-BFGS (same run) | {sp:.1f}x "
                         f"({r['median_s']:.1f} s) | {yn(sp >= 20)} |")
        for row, v in b["vs_paper"].items():
            L.append(f"| {TABLE2[row][0]} >= 10x faster than the paper's figure (quoted, other machine) | "
                     f"{_fmt(v, 1)}x | {yn(v is not None and v >= 10)} |")
    return "\n".join(L)


def run_times(store: dict, quick_store: dict | None) -> str:
    L = ["| part | variant | command | wall (s) | CPU (s) | load average at the end |", "|---|---|---|---|---|---|"]
    for name, st in (("full", store), ("quick", quick_store or {})):
        es = [st[p] for p in PARTS if st.get(p)]
        for part in PARTS:
            e = st.get(part)
            if not e:
                continue
            L.append(f"| {part} | {'quick' if e['quick'] else 'full'} | `{e['command']}` | {e['seconds']:.0f} | "
                     f"{_fmt(e.get('cpu_seconds'), 0)} | {e['machine'].get('load_average')} |")
        if len(es) > 1:
            cpu = sum(e.get("cpu_seconds") or 0.0 for e in es)
            name = "quick" if all(e["quick"] for e in es) else name  # the quick page's own store
            L.append(f"| **all** | {name} | `dvs reproduce results{' --quick' if name == 'quick' else ' --sim'}` | "
                     f"**{sum(e['seconds'] for e in es):.0f}** | {cpu:.0f} | |")
    return "\n".join(L)


def page_markdown(store: dict, quick_store: dict | None = None) -> str:
    L = ["# Results: the paper's experiments, reproduced", "",
         "Generated by `dvs reproduce results` (`--quick` for the quick variants; `--parts table1,...` reruns only some "
         "parts and keeps the others from `docs/results.json`; `--parts ''` only rewrites this page and its figures). "
         "Each section names the command that regenerates it, how long it took and on which machine. Numbers quoted "
         "from the paper come from its own data and machine (a 2.40 GHz Intel i9 laptop): they are printed beside ours "
         "for orientation, not as the same experiment.", "",
         "**Timings on this page were measured on a shared 2-core machine** (load average in each section's header): "
         "medians are robust to that, but absolute times will be lower on a quiet machine, and the CPU time of each "
         "part (one thread) is the better estimate of its quiet wall time. Ratios to the references are measured in "
         "the same run, query after query, so they are affected much less.", "",
         "## At a glance", "", at_a_glance(store), "",
         "## Run times", "", run_times(store, quick_store), "",
         "The quick variants (`--quick`: Table I with 1 cell and 50 samples, the speed table with 20 repeats and one "
         "learning run each, one-trial online and 5-target servo evaluations) write their own page with "
         "`dvs reproduce results --quick --out docs/quick`.", ""]
    if "table1" in store:
        e = store["table1"]
        t = e["data"]
        L += ["## Table I: data efficiency", "", _header(e), "",
              f"Each cell (seed): *synthetic*: random cameras and intrinsics (2 cameras, 3 square markers = 12 "
              f"features, {t['config']['noise_px_synthetic']} px pixel noise, markers missing when out of view or "
              "facing away); *pybullet* (`--sim`): the PyBullet cell of `durablevs.sim.pybullet_cell` (rendered "
              "640 x 480 images, ArUco detection, 3 markers = 12 features, 2 cameras, nominal intrinsics a few % "
              "off). Training on the first N of one draw of random joint configurations, testing on "
              f"{t['config']['test_samples']} other samples of the same cell. Error = mean pixel distance over the "
              "observed test features. *true model* = the cell's true geometry on the same test samples (the floor set "
              "by the noise). Neural baselines: `durablevs.baselines` (input/output normalisation, masked MSE, Adam "
              "full batch, early stopping on a 20 % validation split, 4 restarts, best on validation).", "",
              table1_markdown(t), "",
              "![error vs samples](figures/table1_error_vs_samples.png)", "",
              "### The claims, checked", "", checks_markdown(t["checks"]), "",
              "### Ablations, per cell", "", ablation_notes(t), "",
              *([("PyBullet cells: the *floor* there is the true geometry (analytic projection of the true marker "
                  "corners) against the detections, so it contains the detector's systematic corner offsets; a learned "
                  "model absorbs part of them into its feature structure and can go below it (ratio < 1).") , ""]
                if any(ENVIRONMENTS[e][0] == "pybullet" for e in t["config"]["envs"]) else []),
              ablation_summary(t), ""]
    if "table2" in store:
        e = store["table2"]
        b = e["data"]
        L += ["## Table II: speed", "", _header(e), "",
              f"One query at a time on a 6-DoF UR5 model with {b['setup']['m']} features in {b['setup']['c']} cameras, "
              f"median over {b['setup']['repeats']} calls after 3 warm-up calls ({b['setup']['reference_inference_repeats']} "
              "for the L-BFGS inference references; learning: median of the runs). *Ours* is the fastest implementation "
              "in the package for the query (every candidate is in `bench.json` under `variants`, with its gradient "
              "checked against autograd); the *reference* is the paper's way, timed in the same run: the `nn.Module` "
              "with parameters requiring grad and `loss.backward()`, L-BFGS (`torch.optim.LBFGS`, strong Wolfe) for "
              "inference and `learn(method='lbfgs')` for learning. Inference queries start one servo step away "
              "(true joints + N(0, 0.05^2) rad); pose from image needs none (its warm-start timing is listed "
              "below the table)." + _probe_text(b.get("setup", {})), "",
              bench_markdown(b), "", "![speed](figures/table2_speed.png)", "", "### Targets, checked", ""]
        L += [_speed_checks(b), ""]
        pr = b["queries"].get("infer_pose_from_image", {})
        if pr.get("median_s") is not None:
            v = {k: x["median_s"] for k, x in pr.get("variants", {}).items()}
            noisy = [x for k, x in v.items() if "noise" in k]
            L += [f"- Infer Pose from Image: {pr['median_s'] * 1e3:.3f} ms (paper: 0.5 ms), with no start: a target "
                  "with >= 8 features over two cameras starts from a closed-form multi-camera pose "
                  "(`infer._pose_dlt`: the algebraic error is linear in the 12 entries of [R | t], so one product of "
                  "the target's coefficients with a precomputed matrix gives its normal equations; one 12 x 12 "
                  "packed Cholesky solve, then the nearest rotation). The bench's targets are exact pixels (as for "
                  "every row), so that pose is exact, and the solver checks it before it returns (pixel residual "
                  "< 1e-6 px RMS, from one product of the pose with precomputed homogeneous-pixel coefficients, "
                  "no Jacobian; largest pose-matrix error to the truth over the targets: "
                  f"{pr.get('max_abs_error_to_truth', float('nan')):.1e}). The L-BFGS reference needs a start and "
                  "gets the warm one. Of all rows this one is the closest to its 10x target, and like every "
                  "single-query row it moves by about 2x with the machine's speed (see the probe): one run does "
                  "not settle it (README, *Speed*, lists the spread over repeated runs)."
                  + (f" Detected pixels are noisy: with 0.4 px noise the call takes {min(noisy) * 1e3:.3f}-"
                     f"{max(noisy) * 1e3:.3f} ms (Gauss-Newton until a step moves the pixels by < 0.001 px: 2-4 "
                     "steps from the warm start, the faster one there, 2-5 from the closed-form pose), "
                     f"{TABLE2['infer_pose_from_image'][1] / max(noisy):.1f}-"
                     f"{TABLE2['infer_pose_from_image'][1] / min(noisy):.1f}x faster than the paper's figure."
                     if noisy else ""),
                  ""]
        for row in ("gradient_full_model", "gradient_kinematics", "gradient_camera_feature"):
            q = b["queries"].get(row, {})
            if "variants" in q:
                v = ", ".join(f"{k}: {x['median_s'] * 1e3:.3f} ms" for k, x in q["variants"].items())
                L.append(f"- {TABLE2[row][0]}, every implementation timed: {v}.")
        L.append("")
    if "learning" in store:
        e = store["learning"]
        L += ["## Learning accuracy over many cells", "", _header(e), "",
              "Learned-model test error / true-model test error (the noise floor) on 100 held-out samples, per cell; "
              "`durablevs.experiments.learning_eval`.", "", learning_markdown(e["data"]), ""]
    for part, title in (("online", "Online learning (dvs online-eval)"), ("servo", "Servoing (dvs servo-eval)")):
        if part not in store:
            continue
        e = store[part]
        d = e["data"]
        L += [f"## {title}", ""]
        if d.get("status") == "not available":
            L += [f"`{d['command']}` is not in this build yet; the page includes it once it is.", ""]
            continue
        L += [_header(e), ""]
        for r in d.get("runs", []):
            L.append(f"`{r['command']}` (exit {r['rc']}, {r['seconds']:.0f} s)" + (f": {r['error']}" if r.get("error") else ""))
            L.append("")
            if r.get("stdout"):
                L += ["<details><summary>output</summary>", "", "```", r["stdout"], "```", "", "</details>", ""]
            if r.get("figure"):
                L += [f"![{part}](figures/{r['figure']})", ""]
        if part == "servo":
            L += ["The rendered PyBullet cells against the calibrated IBVS baseline (50 targets per cell, 8-12 min "
                  "each, so not part of this page's run): [servo.md](servo.md#pybullet-cells-rendered-images-aruco-"
                  "detection), `dvs servo-eval --env ur5|xarm6|panda --targets 50 --seed 1`.", ""]
    return "\n".join(L).rstrip() + "\n"


def _speed_checks(b: dict) -> str:
    q, r = b["queries"], b["reference"]
    out = []
    ln = q.get("learn_50_samples", {}).get("median_s")
    lr = r.get("learn_50_samples", {}).get("median_s")
    if ln is not None:
        out.append(f"- Learn from 50 samples: {ln:.2f} s (target <= 3 s: {'yes' if ln <= 3 else '**no**'}); "
                   + (f"L-BFGS reference {lr:.1f} s, {lr / ln:.1f}x (target >= 20x: {'yes' if lr / ln >= 20 else '**no**'}); "
                      if lr else "")
                   + f"test error {q['learn_50_samples'].get('test_error_px', float('nan')):.3f} px (ours) vs "
                     f"{r.get('learn_50_samples', {}).get('test_error_px', float('nan')):.3f} px (L-BFGS).")
    below = [TABLE2[k][0] for k, v in b["vs_paper"].items() if v is not None and v < 10]
    na = [TABLE2[k][0] for k in TABLE2 if k != "learn_50_samples" and q.get(k, {}).get("median_s") is None]
    out.append("- Every Table II row >= 10x faster than the paper's figure: "
               + ("yes" if not below and not na else
                  ("**no**: " + ", ".join(below) if below else "") + (f" (not timed: {', '.join(na)})" if na else "")))
    slow = [TABLE2[k][0] for k, v in b["speedup"].items() if k in TABLE2 and v is not None and v < 1]
    if slow:
        out.append(f"- Slower than the reference of the same run: {', '.join(slow)}")
    return "\n".join(out)
