"""Table II: the speed benchmark (``dvs bench``).

Every "ours" row times a code path the library itself runs: the numpy kernel (``durablevs.core.kernels``) for the
forward and gradient rows, the public inference functions (``durablevs.inference.pose.infer_pose``,
``durablevs.inference.joints.infer_joints`` / ``infer_joints_from_pose``) for the inference rows; the reference
is the paper's way (autograd on the nn.Module; L-BFGS for inference and learning), timed in the same run. A
start-up row times ``python -m durablevs.cli --help`` and ``... learn --help`` as subprocesses.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch
from torch.func import jacfwd

import durablevs.learning.learn as learning
from durablevs.core import residuals
from durablevs.core.geometry import make_T, rotvec_from_matrix, se3_exp, so3_exp
from durablevs.core.kernels import fk as np_fk
from durablevs.core.kernels import geometric_jacobian, image_jacobian, pixels, pose_pixel_jacobian, prepare
from durablevs.core.metrics import error_stats
from durablevs.core.model import DVSModel, fk, predict, structure
from durablevs.core.model import cameras as cam_fn
from durablevs.experiments.common import machine_info, pyplot, speed_probe, time_call
from durablevs.experiments.paper import PAPER_LEARN_TEXT, TABLE2
from durablevs.inference.joints import infer_joints, infer_joints_from_pose
from durablevs.inference.pose import infer_pose
from durablevs.io.jsonable import from_jsonable_number
from durablevs.sim.synthetic import make_synthetic_cell
from durablevs.sim.zoo import make_zoo_cell
from durablevs.solvers import Var, lbfgs_minimize

log = logging.getLogger(__name__)
STARTUP_TARGET_S = 0.3  # wall time of ``dvs --help`` we aim for
STARTUP_COMMANDS = {"cli_help": ["--help"], "cli_learn_help": ["learn", "--help"]}
ZOO_BENCH_CELL = ("random6", 2)  # the learning row's second cell: a random 6-DoF arm of the independent zoo
CLI_LEARN_TARGET_S = 2.5  # wall time of ``dvs learn`` on 50 samples, start-up included, we aim for

# ---------------------------------------------------------------------------------------------------
# Table II: the speed benchmark


def _bench_setup(seed: int = 0, R: int = 50):
    cell = make_synthetic_cell("ur5", 2, seed)  # 6-DoF UR5, 3 markers = 12 features, 2 cameras
    rng = np.random.default_rng(7000 + seed)
    q = cell.sample_joints(R, rng)
    target = cell.render(q)  # (R, c, m, 2) noise-free pixels, NaN where a marker is not detected
    warm = q + rng.normal(0.0, 0.05, q.shape)  # one servo step away: the guess of every warm query
    return cell, q, target, warm


def zoo_learn_row(repeats: int = 3, seed: int = 0) -> dict:
    """Learning on a cell of the independent zoo generator (``ZOO_BENCH_CELL``, 50 samples, 0.4 px): in-process
    time (``time_call``) and the wall time of ``python -m durablevs.cli learn`` on the same file as a fresh
    subprocess (start-up included; median of ``repeats``), with the test error / noise floor of the model."""
    family, cams = ZOO_BENCH_CELL
    cell = make_zoo_cell(family, cams, seed)
    tr, te = cell.dataset(50, 1000 + seed, 0.4), cell.dataset(100, 2000 + seed, 0.4)
    out: dict = {}

    def f(_i):
        res = learning.learn(tr, seed=seed)
        out["ratio"] = (error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
                        / error_stats(te.extra["true_pixels"], te.pixels)["mean"])

    row = {**time_call(f, repeats, warmup=1), "cell": f"zoo {family}, {cams} cameras, seed {seed}",
           "implementation": "durablevs.learning.learn.learn(method='dvs') on a zoo cell"}
    row["test_error_over_floor"] = out["ratio"]
    with tempfile.TemporaryDirectory() as d:
        data, model = os.path.join(d, "train.npz"), os.path.join(d, "model.json")
        tr.save(data)
        walls, rc = [], 0
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            rc = subprocess.run([sys.executable, "-m", "durablevs.cli", "learn", data, "--out", model],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False).returncode
            walls.append(time.perf_counter() - t0)
    row.update(cli_wall_s=float(np.median(walls)), cli_returncode=int(rc), cli_target_s=CLI_LEARN_TARGET_S)
    return row


def _best(variants: dict) -> tuple[str, dict]:
    ok = {k: v for k, v in variants.items() if v.get("median_s") is not None}
    k = min(ok, key=lambda k: ok[k]["median_s"])
    return k, ok[k]


def startup_times(repeats: int = 7) -> dict:
    """Wall time of ``python -m durablevs.cli --help`` and ``python -m durablevs.cli learn --help`` as fresh
    subprocesses (this interpreter, this environment): {name: {"median_s", "min_s", "repeats", "command",
    "returncode"}} plus "target_s" (``STARTUP_TARGET_S``)."""
    out: dict = {}
    for name, args in STARTUP_COMMANDS.items():
        cmd = [sys.executable, "-m", "durablevs.cli", *args]
        ts, rc = [], 0
        for _ in range(max(1, int(repeats))):
            t0 = time.perf_counter()
            rc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy(),
                                check=False).returncode
            ts.append(time.perf_counter() - t0)
        out[name] = {"median_s": float(np.median(ts)), "min_s": float(min(ts)), "repeats": len(ts),
                     "command": "python -m durablevs.cli " + " ".join(args), "returncode": int(rc)}
        log.info(f"  startup {out[name]['command']}: {out[name]['median_s'] * 1e3:.0f} ms")
    out["target_s"] = STARTUP_TARGET_S
    return out


def bench(repeats: int = 50, *, learn_repeats: int = 3, lbfgs_learn_repeats: int = 1, seed: int = 0,
          skip: tuple = (), startup_repeats: int = 7) -> dict:
    """Time every Table II query for one target at a time: ours (each candidate implementation; the fastest is
    "ours") and the reference (the paper's way: autograd on the nn.Module; L-BFGS for inference and learning).

    Returns ``{"queries": {row: {"median_s", "implementation", "variants", ...}}, "reference": {row:
    {"median_s", "implementation", ...}}, "speedup": {row: reference / ours}, "paper_s": {...},
    "vs_paper": {row: paper / ours}, "startup": {...}, "setup": {...}}``; "startup" is ``startup_times`` with
    min(startup_repeats, repeats) runs of each command. Rows in ``skip`` (keys of ``TABLE2`` or "learn" /
    "infer" / "startup") are left out of the timing and reported with ``"status": "skipped"`` (the start-up row
    is then absent). Progress lines go to this module's logger.
    """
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
    A = prepare(model)
    N = len(q_np)
    queries: dict = {}
    reference: dict = {}

    def skipped(row):
        return (row in skip or (row.startswith("learn") and "learn" in skip)
                or (row.startswith("infer") and "infer" in skip))

    def paper_module():
        """A fresh DVSModel whose parameters require grad (what the paper's code timed)."""
        return DVSModel.from_params(P)

    ref_model = paper_module()

    def sq_loss(uv, obs_i, tgt_i):
        return (((uv - tgt_i) ** 2).sum(-1) * obs_i).sum()

    # ---- forward rows
    rows: dict = {}
    rows["forward_kinematics"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(fk, q_t[i], Tb, dh),
         "numpy (durablevs.core.kernels.fk)": lambda i: np_fk(A, q_np[i:i + 1])},
        ("autograd nn.Module (Kinematics.forward, parameters requiring grad)", lambda i: ref_model.kinematics(q_t[i])),
    )
    rows["forward_camera_feature"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(lambda T: cam_fn(structure(T, p_ee), K, Tcw), Tee_t[i]),
         "numpy (durablevs.core.kernels.pixels)": lambda i: pixels(A, Tee_np[i:i + 1])},
        ("autograd nn.Module (Cameras(FeatureStructure(T)))",
         lambda i: ref_model.cameras(ref_model.features(Tee_t[i]))),
    )
    rows["forward_full_model"] = (
        {"torch (pure functions, no_grad)": lambda i: _nograd(predict, q_t[i], Tb, dh, p_ee, K, Tcw),
         "numpy (durablevs.core.kernels.fk + pixels)": lambda i: pixels(A, np_fk(A, q_np[i:i + 1]))},
        ("autograd nn.Module (DVSModel.forward)", lambda i: ref_model(q_t[i])),
    )

    # ---- gradient rows: gradient of the squared pixel (pose) error with respect to the query variable
    def grad_full_backward(i):
        q = q_t[i].clone().requires_grad_()
        uv, _, _ = predict(q, Tb, dh, p_ee, K, Tcw)
        return torch.autograd.grad(sq_loss(uv, obs[i], tgt_t[i]), q)[0]

    def grad_full_jacfwd(i):
        J = jacfwd(lambda q: predict(q, Tb, dh, p_ee, K, Tcw)[0])(q_t[i])  # (c, m, 2, n)
        with torch.no_grad():
            r = (predict(q_t[i], Tb, dh, p_ee, K, Tcw)[0] - tgt_t[i]) * obs[i][..., None]
        return 2 * torch.einsum("cmk,cmkn->n", r, J)

    def grad_full_numpy(i):
        uv, J, _ = image_jacobian(A, q_np[i:i + 1])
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
         "numpy analytic Jacobian (durablevs.core.kernels.image_jacobian, then 2 J^T r)": grad_full_numpy},
        ("autograd nn.Module, loss.backward() (all parameters require grad)", grad_full_ref),
    )

    T_goal = Tee_t.roll(1, 0)  # pose targets: another sample's pose

    def pose_loss(T, i):
        return ((T[:3, :] - T_goal[i, :3, :]) ** 2).sum()

    def grad_kin_backward(i):
        q = q_t[i].clone().requires_grad_()
        return torch.autograd.grad(pose_loss(fk(q, Tb, dh), i), q)[0]

    def grad_kin_jacfwd(i):
        J = jacfwd(lambda q: fk(q, Tb, dh))(q_t[i])  # (4, 4, n)
        with torch.no_grad():
            r = fk(q_t[i], Tb, dh)[:3, :] - T_goal[i, :3, :]
        return 2 * torch.einsum("ij,ijn->n", r, J[:3])

    Tg_np = T_goal.numpy()

    def grad_kin_numpy(i):
        """The chain rule on the geometric Jacobian J (6, n) = [v; w]: a joint speed moves t at v and turns R at
        dR = [w]x R, so d/dq_i = 2 (v_i . (t - t_g) + w_i . a), <G, [w]x> = w . a, G = (R - R_g) R^T."""
        T, J = geometric_jacobian(A, q_np[i:i + 1])  # (1, 6, n) [linear; angular] in the world
        T, J, Tg = T[0], J[0], Tg_np[i]
        G = (T[:3, :3] - Tg[:3, :3]) @ T[:3, :3].T
        a = np.array([G[2, 1] - G[1, 2], G[0, 2] - G[2, 0], G[1, 0] - G[0, 1]])
        return 2 * (J[:3].T @ (T[:3, 3] - Tg[:3, 3]) + J[3:].T @ a)

    def grad_kin_ref(i):
        q = q_t[i].clone().requires_grad_()
        ref_model.zero_grad(set_to_none=True)
        pose_loss(ref_model.kinematics(q), i).backward()
        return q.grad

    rows["gradient_kinematics"] = (
        {"torch autograd backward (d loss / d q)": grad_kin_backward,
         "torch.func.jacfwd (d T / d q, then the chain rule)": grad_kin_jacfwd,
         "numpy geometric Jacobian (durablevs.core.kernels.geometric_jacobian, 6 x n)": grad_kin_numpy},
        ("autograd nn.Module, loss.backward() (all parameters require grad)", grad_kin_ref),
    )

    z6 = torch.zeros(6, dtype=torch.float64)

    def cf_uv(delta, i):
        return cam_fn(structure(Tee_t[i] @ se3_exp(delta), p_ee), K, Tcw)[0]

    def grad_cf_backward(i):
        d = z6.clone().requires_grad_()
        return torch.autograd.grad(sq_loss(cf_uv(d, i), obs[i], tgt_t[i]), d)[0]

    def grad_cf_jacfwd(i):
        J = jacfwd(lambda d: cf_uv(d, i))(z6)  # (c, m, 2, 6)
        with torch.no_grad():
            r = (cf_uv(z6, i) - tgt_t[i]) * obs[i][..., None]
        return 2 * torch.einsum("cmk,cmkn->n", r, J)

    def grad_cf_numpy(i):
        uv, J, _ = pose_pixel_jacobian(A, Tee_np[i:i + 1])
        r = np.nan_to_num(uv[0] - target[i])
        return 2 * np.einsum("cmk,cmkn->n", r, J[0])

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
         "numpy analytic Jacobian (durablevs.core.kernels.pose_pixel_jacobian, then 2 J^T r)": grad_cf_numpy},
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
            queries[row]["max_abs_difference_to_autograd"] = {name: float(np.abs(o - first).max())
                                                              for name, o in outs.items()}
        reference[row] = {**time_call(lambda i, ref_fn=ref_fn: ref_fn(i % N), R), "implementation": ref_name}
        log.info(f"  {row}: ours {best['median_s'] * 1e3:.3f} ms ({best_name}), reference "
                 f"{reference[row]['median_s'] * 1e3:.3f} ms")

    # ---- inference rows
    def lbfgs_pose(i):
        obs_i, tgt_i = obs[i:i + 1], tgt_t[i:i + 1]
        T0 = torch.as_tensor(_fk_np_torch(warm[i:i + 1], Tb, dh))

        def res(v):
            uv, front, depth = cam_fn(structure(v["T"], p_ee), K, Tcw)
            return residuals.pixel_residual(uv, front, depth, tgt_i, obs_i, K), None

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
            return residuals.pixel_residual(uv, front, depth, tgt_i, obs_i, K), None

        out = lbfgs_minimize(res, {}, {"q": Var(torch.as_tensor(warm[i:i + 1]).clone())}, max_iter=500, ftol=1e-14)
        return out.values["q"]

    Tee_warm = _fk_np_torch(warm, Tb, dh)
    inf_rows = {
        "infer_pose_from_image": (
            lambda i: infer_pose(A, target[i:i + 1]),
            "durablevs.inference.pose.infer_pose, no start needed (closed-form multi-camera pose, checked by its "
            "pixel residual; Gauss-Newton when that is not exact)",
            lbfgs_pose, "autograd + L-BFGS over the pose (durablevs.solvers.lbfgs_minimize), from the warm start"),
        "infer_joints_from_pose": (
            lambda i: infer_joints_from_pose(A, Tee_np[i:i + 1], warm[i:i + 1]),
            "durablevs.inference.joints.infer_joints_from_pose (warm start)",
            lbfgs_ik, "autograd + L-BFGS over the joints (3-D feature residual), same start"),
        "infer_joints_from_image": (
            lambda i: infer_joints(A, target[i:i + 1], q0=warm[i:i + 1]),
            "durablevs.inference.joints.infer_joints (warm start)",
            lbfgs_joints_image, "autograd + L-BFGS over the joints (pixel residual), same start"),
    }
    R_ref = max(1, min(R, 20))  # L-BFGS queries take tens of ms each
    for row, (fn, name, ref_fn, ref_name) in inf_rows.items():
        if skipped(row):
            continue
        queries[row] = {**time_call(lambda i, fn=fn: fn(i % N), R), "implementation": name}
        reference[row] = {**time_call(lambda i, ref_fn=ref_fn: ref_fn(i % N), R_ref, warmup=1),
                          "implementation": ref_name}
        log.info(f"  {row}: ours {queries[row]['median_s'] * 1e3:.3f} ms, reference "
                 f"{reference[row]['median_s'] * 1e3:.3f} ms")
    if not skipped("infer_pose_from_image"):
        # the same query from the warm start, and both on noisy targets (exact pixels make the closed-form start
        # exact; detected pixels are not, and then a warm start one servo step away takes fewer steps)
        noisy = target + np.random.default_rng(8000 + seed).normal(0.0, 0.4, target.shape)
        row = queries["infer_pose_from_image"]
        # (the first variant on exact targets is the row's own call, timed again later in the run: it shows how
        # far the machine's phase moves a single-query median)
        calls = {"no start (closed-form pose)": lambda i, t: infer_pose(A, t[i:i + 1]),
                 "warm start (Gauss-Newton from the pose one servo step away)":
                     lambda i, t: infer_pose(A, t[i:i + 1], Tee_warm[i:i + 1])}
        row["variants"] = {}
        for px, tg in ((0.0, target), (0.4, noisy)):
            for name, f in calls.items():
                key = name if px == 0 else f"{name}, targets with {px} px noise"
                row["variants"][key] = {**time_call(lambda i, f=f, tg=tg: f(i % N, tg), R), "pixel_noise_px": px}
        Tp = np.concatenate([infer_pose(A, target[i:i + 1]).T_world_ee for i in range(N)])
        row["max_abs_error_to_truth"] = float(np.abs(Tp - Tee_np[:N]).max())
        log.info("  infer_pose_from_image variants: " + ", ".join(
            f"{k}: {v['median_s'] * 1e3:.3f} ms" for k, v in row["variants"].items()))
    if not skipped("infer_joints_from_image"):
        # accuracy of the timed answers (both must converge for the ratio to mean anything)
        qo = np.concatenate([infer_joints(A, target[i:i + 1], q0=warm[i:i + 1]).q for i in range(N)])
        qr = np.concatenate([lbfgs_joints_image(i).detach().numpy() for i in range(min(N, R_ref))])
        queries["infer_joints_from_image"]["residual_px_median"] = _px_rms(model, qo, target)
        reference["infer_joints_from_image"]["residual_px_median"] = _px_rms(model, qr, target[:len(qr)])
        # the cold query (no guess: multi-start), for servoing from an unknown state
        queries["infer_joints_from_image_cold"] = {
            **time_call(lambda i: infer_joints(A, target[i % N:i % N + 1]), max(1, min(R, 10)), warmup=1),
            "implementation": "durablevs.inference.joints.infer_joints without a guess (multi-start)"}

    # ---- learning
    if not skipped("learn_50_samples"):
        tr = cell.dataset(50, 1000 + seed, 0.4)
        te = cell.dataset(100, 2000 + seed, 0.4)
        errs = {}

        def run(method):
            def f(_i):
                res = learning.learn(tr, method=method, seed=seed)
                errs[method] = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"]
            return f

        queries["learn_50_samples"] = {**time_call(run("dvs"), learn_repeats, warmup=1),
                                       "implementation": "durablevs.learning.learn.learn(method='dvs'): "
                                                         "Levenberg-Marquardt"}
        queries["learn_50_samples"]["test_error_px"] = errs["dvs"]
        log.info(f"  learn_50_samples: ours {queries['learn_50_samples']['median_s']:.2f} s")
        reference["learn_50_samples"] = {**time_call(run("lbfgs"), lbfgs_learn_repeats, warmup=0),
                                         "implementation": "durablevs.learning.learn.learn(method='lbfgs'): "
                                                           "autograd + L-BFGS, same stages and starts"}
        reference["learn_50_samples"]["test_error_px"] = errs["lbfgs"]
        log.info(f"  learn_50_samples: reference {reference['learn_50_samples']['median_s']:.2f} s")
    if not skipped("learn_50_samples_zoo"):
        queries["learn_50_samples_zoo"] = zoo_learn_row(learn_repeats, seed)
        log.info(f"  learn_50_samples_zoo: ours {queries['learn_50_samples_zoo']['median_s']:.2f} s in process, "
                 f"dvs learn {queries['learn_50_samples_zoo']['cli_wall_s']:.2f} s wall")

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
    startup = None if "startup" in skip else startup_times(min(int(startup_repeats), R))
    return {"queries": queries, "reference": reference, "speedup": speedup,
            "paper_s": {k: v[1] for k, v in TABLE2.items()}, "vs_paper": vs_paper,
            **({} if startup is None else {"startup": startup}),
            "setup": {"robot": "ur5 (synthetic)", "n": cell.n, "m": cell.m, "c": cell.c, "repeats": R,
                      "reference_inference_repeats": R_ref, "learn_repeats": learn_repeats,
                      "lbfgs_learn_repeats": lbfgs_learn_repeats, "one_query_per_call": True,
                      "infer_available": True,
                      "numpy_small_matmul_us": {"before": probe_before, "after": speed_probe()}, **machine_info()}}


def _flat(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def _nograd(fn, *args):
    with torch.no_grad():
        return fn(*args)


def _rotvec(Rm: np.ndarray) -> np.ndarray:
    return rotvec_from_matrix(Rm)


def _fk_np_torch(q: np.ndarray, Tb, dh) -> np.ndarray:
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
        lines.append(f"| (extra) Infer Joints from Image, no guess | {ms(q['median_s'])} | | | | | "
                     f"{q['implementation']} |")
    if "learn_50_samples_zoo" in b["queries"]:
        q = b["queries"]["learn_50_samples_zoo"]
        lines.append(f"| (extra) Learn from 50 samples, {q['cell']} | {ms(q['median_s'], True)} | | | | | "
                     f"test error {q['test_error_over_floor']:.3f}x the floor; `dvs learn` on the same file "
                     f"{ms(q['cli_wall_s'], True)} wall with start-up (target {ms(q['cli_target_s'], True)}) |")
    for v in (b.get("startup") or {}).values():
        if isinstance(v, dict):
            lines.append(f"| (extra) Process start-up, `{v['command']}` | {ms(v['median_s'])} | | | | | "
                         f"target {ms(b['startup']['target_s'])}, median of {v['repeats']} subprocess runs |")
    return "\n".join(lines)


def plot_bench(b: dict, path: str) -> None:
    """Horizontal bars (log scale): ours, the reference of the same run, and the paper's figure (quoted)."""
    plt = pyplot()
    rows = [r for r in TABLE2 if b["queries"].get(r, {}).get("median_s") is not None
            or b["reference"].get(r, {}).get("median_s") is not None]
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(rows) + 1.2))
    y = np.arange(len(rows))
    h = 0.27
    get = lambda d, r: from_jsonable_number(d.get(r, {}).get("median_s"))  # noqa: E731
    ax.barh(y - h, [get(b["queries"], r) for r in rows], h, color="#31a354", label="ours (median)")
    ax.barh(y, [get(b["reference"], r) for r in rows], h, color="#bdbdbd",
            label="reference: autograd / L-BFGS (same run)")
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
