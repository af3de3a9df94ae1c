"""The analytic Jacobians (fast path) against forward-mode autodiff of the same residuals."""

import numpy as np
import pytest
import torch
from torch.func import jacfwd

import durablevs.learning.stages as stages
from durablevs.core.geometry import se3_exp
from durablevs.core.jacobians import full_model_jacobians, stage_a_jacobians
from durablevs.core.model import cameras, predict, structure
from durablevs.core.residuals import observation_tensors, pixel_residual, points_residual
from durablevs.learning.learn import learn
from durablevs.sim.synthetic import make_synthetic_cell


def _setup(robot="ur5", T=6):
    cell = make_synthetic_cell(robot, 2, 1)
    ds = cell.dataset(T, 3, 0.4)
    P = cell.true_model().params()
    uv, obs = observation_tensors(ds.pixels)
    return cell, ds, P, uv, obs, torch.as_tensor(ds.joints)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_full_model_jacobians_match_autodiff(robot):
    cell, ds, P, uv, obs, q = _setup(robot)
    # perturb so the check is not only at the truth
    dh = P.dh + 0.01 * torch.as_tensor(np.random.default_rng(0).normal(size=P.dh.shape))
    J = full_model_jacobians(q, P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world, obs)

    def r_of(Tb, d, p, K, Tc):
        uvp, front, depth = predict(q, Tb, d, p, K, Tc)
        return pixel_residual(uvp, front, depth, uv, obs, K)

    args = (P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world)
    checks = {
        "dh": jacfwd(lambda x: r_of(args[0], x, *args[2:]))(dh),
        "p_ee": jacfwd(lambda x: r_of(*args[:2], x, *args[3:]))(P.p_ee),
        "K": jacfwd(lambda x: r_of(*args[:3], x, args[4]))(P.K),
        "T_cam_world": jacfwd(lambda d: r_of(*args[:4], se3_exp(d) @ P.T_cam_world))(torch.zeros(2, 6)),
        "T_world_base": jacfwd(lambda d: r_of(P.T_world_base @ se3_exp(d), *args[1:]))(torch.zeros(6)),
    }
    for k, want in checks.items():
        assert torch.allclose(J[k], want, atol=1e-7, rtol=1e-6), k


def test_stage_a_jacobians_match_autodiff():
    cell, ds, P, uv, obs, q = _setup("xarm6")
    from durablevs.core.model import fk

    T_ee = fk(q, P.T_world_base, P.dh)
    Jg, Jb = stage_a_jacobians(T_ee, P.p_ee, P.K, P.T_cam_world, obs)

    def r_of(Te, p, K, Tc):
        uvp, front, depth = cameras(structure(Te, p), K, Tc)
        return pixel_residual(uvp, front, depth, uv, obs, K)

    assert torch.allclose(Jg["p_ee"], jacfwd(lambda x: r_of(T_ee, x, P.K, P.T_cam_world))(P.p_ee), atol=1e-7)
    assert torch.allclose(Jg["K"], jacfwd(lambda x: r_of(T_ee, P.p_ee, x, P.T_cam_world))(P.K), atol=1e-7)
    Jc = jacfwd(lambda d: r_of(T_ee, P.p_ee, P.K, se3_exp(d) @ P.T_cam_world))(torch.zeros(2, 6))
    assert torch.allclose(Jg["T_cam_world"], Jc, atol=1e-7)
    # block Jacobian: sample t's residuals w.r.t. its own pose, one shared direction pushed through all
    Jp = jacfwd(lambda d: r_of(T_ee @ se3_exp(d), P.p_ee, P.K, P.T_cam_world))(torch.zeros(6))
    assert torch.allclose(Jb["T_world_ee"], Jp, atol=1e-7)


def test_behind_camera_cheirality_residual_jacobian():
    cell, ds, P, uv, obs, q = _setup("ur5", T=3)
    Tc = P.T_cam_world.clone()
    Tc[1, 2, 3] -= 5.0  # move camera 1 forward along its optical axis past the arm: all points behind it
    obs = torch.ones_like(obs)
    J = full_model_jacobians(q, P.T_world_base, P.dh, P.p_ee, P.K, Tc, obs)

    def r_of(K):
        uvp, front, depth = predict(q, P.T_world_base, P.dh, P.p_ee, K, Tc)
        assert not front[:, 1].any()
        return pixel_residual(uvp, front, depth, uv, obs, K)

    assert torch.allclose(J["K"], jacfwd(r_of)(P.K), atol=1e-7)


def test_learning_with_analytic_and_autodiff_jacobians_agree(monkeypatch):
    cell = make_synthetic_cell("ur5", 2, 2)
    ds = cell.dataset(25, 4, 0.4)
    a = learn(ds)
    monkeypatch.setattr(stages, "JACOBIANS", "autodiff")
    b = learn(ds)
    q = cell.dataset(20, 5, 0.0).joints
    assert np.allclose(a.model.predict_np(q), b.model.predict_np(q), atol=1e-3)


def test_kinematics_points_jacobians_match_autodiff():
    from durablevs.core.jacobians import kinematics_points_jacobians
    from durablevs.core.model import fk

    cell, ds, P, uv, obs, q = _setup("iiwa7")
    rng = np.random.default_rng(1)
    G = se3_exp(torch.as_tensor(rng.normal(0, 0.1, 6)))
    Tb = se3_exp(torch.as_tensor(rng.normal(0, 0.3, 6)))
    pts = P.p_ee[:5]
    T_obs = fk(q, P.T_world_base, P.dh)
    J = kinematics_points_jacobians(q, Tb, P.dh, G, pts)

    def r_of(Tb_, dh_, G_):
        return points_residual(fk(q, Tb_, dh_) @ G_, T_obs, pts)

    assert torch.allclose(J["dh"], jacfwd(lambda x: r_of(Tb, x, G))(P.dh), atol=1e-9)
    assert torch.allclose(J["G"], jacfwd(lambda d: r_of(Tb, P.dh, G @ se3_exp(d)))(torch.zeros(6)), atol=1e-9)
    J_ad = jacfwd(lambda d: r_of(Tb @ se3_exp(d), P.dh, G))(torch.zeros(6))
    assert torch.allclose(J["T_world_base"], J_ad, atol=1e-9)


def test_poe_points_jacobians_match_autodiff():
    from durablevs.core.jacobians import poe_points_jacobians
    from durablevs.learning.poe import poe_fk

    rng = np.random.default_rng(2)
    n, T = 6, 7
    dq = torch.as_tensor(rng.uniform(-0.5, 0.5, (T, n)))
    dq[0] = 0.0  # the reference sample: the small-angle branch
    w = torch.as_tensor(rng.normal(size=(n, 3)))
    p = torch.as_tensor(rng.normal(size=(n, 3)))
    M = se3_exp(torch.as_tensor(rng.normal(size=6)))
    pts = torch.as_tensor(rng.normal(size=(4, 3)))
    T_obs = se3_exp(torch.as_tensor(rng.normal(size=(T, 6))))
    J = poe_points_jacobians(dq, w, p, M, pts)

    def r_of(w_, p_, M_):
        return points_residual(poe_fk(dq, w_, p_, M_), T_obs, pts)

    assert torch.allclose(J["w"], jacfwd(lambda x: r_of(x, p, M))(w), atol=1e-9)
    assert torch.allclose(J["p"], jacfwd(lambda x: r_of(w, x, M))(p), atol=1e-9)
    assert torch.allclose(J["M"], jacfwd(lambda d: r_of(w, p, M @ se3_exp(d)))(torch.zeros(6)), atol=1e-9)
