"""Learning a DVSModel when the joints are observed: stages a, b, c (``learning.stages``) per method, then the
optional kinematic-structure step (``learning.structure``).

Index letters: T samples, n joints, m features, c cameras.

Methods: ``dvs`` (a, b, c), ``nofull`` (a, b), ``onlyfull`` (c from a default start: the triangulated
cameras and structure, and the paper code's all-zero DH table), ``lbfgs`` (a, b, c, each with the
paper's L-BFGS instead of Levenberg-Marquardt, from the same initialisations).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.gauge import to_base_gauge
from durablevs.core.metrics import error_stats, pixel_sigma
from durablevs.core.model import GAUGE, DVSModel
from durablevs.core.residuals import intrinsics_prior_weights
from durablevs.io.dataset import Dataset
from durablevs.learning.stages import default_params, stage_a, stage_b, stage_c
from durablevs.learning.structure import snap_kinematic_structure
from durablevs.solvers import RobustKernel, lbfgs_minimize, levenberg_marquardt

log = logging.getLogger(__name__)
METHODS = ("dvs", "nofull", "onlyfull", "lbfgs")


@dataclass
class LearnResult:
    """``joints``: the joints used for the training samples (inferred ones when learning from actions)."""

    model: DVSModel
    stages: list = field(default_factory=list)  # per stage: dict(name, cost, iterations, seconds)
    seconds: float = 0.0
    train_error: dict = field(default_factory=dict)
    joints: np.ndarray | None = None


def learn_from_joints(ds: Dataset, method: str = "dvs", seed: int = 0, robust: str = "huber",
                      robust_scale: float = 3.0, max_iter: int = 100,
                      intrinsics_prior: tuple[float, float] | None = (0.03, 0.02),
                      marker_prior: float | None = 400.0, lbfgs_max_iter: int = 5000,
                      snap_structure: bool | None = None) -> LearnResult:
    """Learn a DVSModel from a dataset with ``joints`` (T, n) and ``pixels`` (T, c, m, 2); see ``learn.learn``.

    Progress lines go to this module's logger (INFO)."""
    if method not in METHODS:
        raise DVSError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    torch.manual_seed(seed)
    rk = RobustKernel(robust, robust_scale)
    solver = lbfgs_minimize if method == "lbfgs" else levenberg_marquardt
    it_a = it_c = max_iter if method != "lbfgs" else lbfgs_max_iter
    it_b = 40 if method != "lbfgs" else lbfgs_max_iter
    t0 = time.perf_counter()
    stages = []
    q = ds.joints
    assert q is not None and ds.pixels is not None, "learning from joints needs joints and pixels"

    def record(name, out, t):
        stages.append({"stage": name, "cost": out.cost, "initial_cost": out.initial_cost, "iterations": out.iterations,
                       "seconds": time.perf_counter() - t, "stop": out.reason})
        log.info(f"stage {name}: cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations "
                 f"({time.perf_counter() - t:.2f} s, {out.reason})")

    if int(ds.observed.any(1).any(1).sum()) < 3:  # type: ignore[call-overload]  # numpy stubs: any(1) may be a scalar
        raise DVSError("fewer than 3 samples observe any feature; nothing to learn from")
    t = time.perf_counter()
    if marker_prior and ds.m % 4:
        log.info(f"  {ds.m} features are not groups of 4 marker corners: no square-marker prior")
        marker_prior = None
    out_a, init, _ = stage_a(ds, solver, rk, it_a, marker_prior=marker_prior)
    if method != "onlyfull":
        record("a (cameras + structure + poses)", out_a, t)
        va = out_a.values
        t = time.perf_counter()
        kin: dict = {}
        out_b = stage_b(q, va["T_world_ee"].numpy(), va["p_ee"].numpy(), init.sample_ok, solver, it_b,
                        joint_types=ds.joint_types, info=kin)
        record("b (kinematics from poses)", out_b, t)
        vb = out_b.values
        G = vb["G"].numpy()
        s = kin["scale"]  # stage-a units per metre (1 without slides)
        p_ee_n = (va["p_ee"].numpy() / s) @ G[:3, :3].T + G[:3, 3]
        T_cam = va["T_cam_world"].numpy().copy()
        T_cam[:, :3, 3] /= s
        types = kin["joint_types"]
        P = to_base_gauge(vb["T_world_base"].numpy(), vb["dh"].numpy(), p_ee_n, va["K"].numpy(), T_cam, types)
    else:
        types, kin = ds.types, {}
        P = default_params(ds.n, ds, init)
        if "P" in types:
            P.joint_types = types
    if method != "nofull":
        t = time.perf_counter()
        kp = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None
        out_c, P = stage_c(q, ds, P, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior)
        record("c (full model)", out_c, t)
    structure, held = None, 0
    if snap_structure and method != "nofull":
        def refit(P_s, dh_free):
            t = time.perf_counter()
            out, P2 = stage_c(q, ds, P_s, solver, rk, it_c, k_prior=kp, marker_prior=marker_prior, dh_free=dh_free)
            record("c (snapped kinematic structure)", out, t)
            return P2, None, out.cost

        sig = pixel_sigma(DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size), q, ds.pixels)
        P, _, structure = snap_kinematic_structure(P, out_c.cost, sig, refit, stages)
        held = structure.get("held", 0)
    model = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
    err = error_stats(model.predict_np(q), ds.pixels)
    sigma = pixel_sigma(model, q, ds.pixels, extra_dof=-held)
    secs = time.perf_counter() - t0
    model.meta = {"method": method, "seed": seed, "train_samples": int(ds.T), "train_error": err,
                  "noise_sigma_px": sigma, "seconds": secs, "stages": stages, "joint_types": model.kinematics.types,
                  "joint_types_source": "dataset" if ds.joint_types is not None
                  else ("detected" if method != "onlyfull" else "default")}
    if kin.get("poe_rms_by_types") and ds.joint_types is None:  # the detection's residual comparison
        model.meta["joint_types_poe_rms"] = kin["poe_rms_by_types"]
    if structure is not None:
        model.meta["kinematic_structure"] = structure
    log.info(f"learned in {secs:.2f} s: train error mean {err['mean']:.3f} px, median {err['median']:.3f}, "
             f"p95 {err['p95']:.3f}; noise sigma {sigma:.3f} px")
    return LearnResult(model, stages, secs, err)
