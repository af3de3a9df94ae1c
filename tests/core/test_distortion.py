"""Lens distortion (OpenCV plumb_bob / rational_polynomial) in the model: pixels equal ``cv2.projectPoints``,
the numpy kernel equals the torch model, analytic Jacobians match autodiff / central differences (float64)."""

import cv2
import numpy as np
import pytest
import torch
from torch.func import jacfwd

from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.geometry import dist_mask, distortion_terms, look_at, se3_exp
from durablevs.core.jacobians import full_model_jacobians, stage_a_jacobians
from durablevs.core.model import DVSModel, cameras, fk, pad_distortion, predict, structure
from durablevs.core.residuals import pixel_residual

DIST = np.array([[-0.3, 0.1, 0.001, -0.002, 0.02, 0.1, 0.02, 0.01],
                 [0.15, -0.12, 0.0008, 0.0015, 0.03, 0.0, 0.0, 0.0]])


def _model(dist=DIST, seed=0):
    rng = np.random.default_rng(seed)
    n, m = 6, 8
    dh = rng.normal(size=(n, 4)) * 0.3
    dh[:, 2] += 0.3
    p_ee = rng.normal(size=(m, 3)) * 0.05
    K = np.array([[900.0, 910.0, 640.0, 360.0], [1000.0, 1001.0, 600.0, 400.0]])
    Tc = np.stack([look_at([2, 0.5, 1], [0, 0, 0.3]), look_at([0, 2, 1.2], [0, 0, 0.3])])
    return DVSModel.from_arrays(np.eye(4), dh, p_ee, K, Tc, dist=dist), rng.normal(size=(5, n))


def test_pixels_equal_cv2_project_points():
    M, q = _model()
    uv = M.predict_np(q)
    with torch.no_grad():
        pw = structure(M.kinematics(torch.as_tensor(q)), M.features.p_ee).numpy().reshape(-1, 3)
    Tc = M.cameras.T_cam_world().detach().numpy()
    K = M.cameras.K.detach().numpy()
    for i in range(2):
        Km = np.array([[K[i, 0], 0, K[i, 2]], [0, K[i, 1], K[i, 3]], [0, 0, 1]])
        ref = cv2.projectPoints(pw, cv2.Rodrigues(Tc[i, :3, :3])[0], Tc[i, :3, 3], Km, DIST[i])[0]
        assert np.abs(ref.reshape(5, -1, 2) - uv[:, i]).max() < 1e-9
        # plumb_bob's 5 coefficients as 5 or padded to 8: the same pixels
    assert M.cameras.dist_models == ["rational", "plumb_bob"]
    A = kernels.prepare(M)
    uv_np, front, depth = kernels.predict(A, q)
    assert np.abs(uv_np - uv).max() < 1e-9 and front.all()


def test_zero_distortion_is_the_pinhole_path():
    M0, q = _model(dist=None)
    Mz, _ = _model(dist=np.zeros((2, 5)))
    assert M0.params().dist is None and Mz.params().dist is None
    assert kernels.prepare(Mz).dist is None
    assert np.array_equal(M0.predict_np(q), Mz.predict_np(q))
    with pytest.raises(DVSError, match="distortion"):
        pad_distortion(np.zeros((2, 6)), 2)
    assert dist_mask("radial").sum() == 2 and dist_mask("plumb_bob").sum() == 5 and dist_mask("rational").all()


def test_kernel_jacobians_match_central_differences():
    M, q = _model()
    A = kernels.prepare(M)
    n, eps = q.shape[1], 1e-6
    _, J, _ = kernels.image_jacobian(A, q)
    Jn = np.stack([(kernels.predict(A, q + eps * np.eye(n)[k])[0] - kernels.predict(A, q - eps * np.eye(n)[k])[0])
                   / (2 * eps) for k in range(n)], -1)
    assert np.abs(J - Jn).max() < 1e-5 * np.abs(J).max()
    T = kernels.fk(A, q)
    _, Jp, _ = kernels.pose_pixel_jacobian(A, T)
    E = np.eye(6)
    Jn = np.stack([(kernels.pixels(A, kernels.pose_retract(T, np.tile(eps * E[k], (5, 1))))[0]
                    - kernels.pixels(A, kernels.pose_retract(T, np.tile(-eps * E[k], (5, 1))))[0]) / (2 * eps)
                   for k in range(6)], -1)
    assert np.abs(Jp - Jn).max() < 1e-5 * np.abs(Jp).max()
    # the residual path (inference, control) gives the same Jacobian as image_jacobian
    ev = kernels.PixelResidual(A, np.zeros((5, 2, A.m, 2)), np.ones((5, 2, A.m)))
    r, cache = ev.residual(T)
    F = kernels.frames_joint_major(A, q)
    assert np.allclose(ev.jacobian(cache, kernels.joint_twist_columns(F)).reshape(J.shape), J, atol=1e-9)


def test_distortion_partials_match_autodiff():
    x = torch.tensor([0.3, -0.5, 0.1], dtype=torch.float64)
    y = torch.tensor([-0.2, 0.4, 0.05], dtype=torch.float64)
    d = torch.as_tensor(DIST[0])
    out = distortion_terms(x, y, d.unbind(-1))
    Jx = jacfwd(lambda xx: torch.stack(distortion_terms(xx, y, d.unbind(-1))[:2]))(x)
    Jy = jacfwd(lambda yy: torch.stack(distortion_terms(x, yy, d.unbind(-1))[:2]))(y)
    assert torch.allclose(torch.diagonal(Jx[0]), out[2]) and torch.allclose(torch.diagonal(Jy[0]), out[3])
    assert torch.allclose(torch.diagonal(Jx[1]), out[4]) and torch.allclose(torch.diagonal(Jy[1]), out[5])


@pytest.mark.parametrize("model", ["radial", "plumb_bob", "rational"])
def test_full_model_jacobians_with_distortion_match_autodiff(model):
    M, qn = _model(DIST * dist_mask(model))
    P = M.params()
    q = torch.as_tensor(qn)
    uv_obs = torch.as_tensor(M.predict_np(qn)) + 0.5
    obs = torch.ones(uv_obs.shape[:-1], dtype=torch.float64)
    J = full_model_jacobians(q, P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world, obs, None, P.dist)

    def r_of(Tb, d, p, K, Tc, dist):
        uvp, front, depth = predict(q, Tb, d, p, K, Tc, None, dist)
        return pixel_residual(uvp, front, depth, uv_obs, obs, K)

    a = (P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world, P.dist)
    checks = {
        "dist": jacfwd(lambda x: r_of(*a[:5], x))(P.dist),
        "K": jacfwd(lambda x: r_of(*a[:3], x, *a[4:]))(P.K),
        "p_ee": jacfwd(lambda x: r_of(*a[:2], x, *a[3:]))(P.p_ee),
        "dh": jacfwd(lambda x: r_of(a[0], x, *a[2:]))(P.dh),
        "T_cam_world": jacfwd(lambda e: r_of(*a[:4], se3_exp(e) @ P.T_cam_world, a[5]))(torch.zeros(2, 6)),
        "T_world_base": jacfwd(lambda e: r_of(P.T_world_base @ se3_exp(e), *a[1:]))(torch.zeros(6)),
    }
    for k, want in checks.items():
        assert torch.allclose(J[k], want, atol=1e-7, rtol=1e-6), k
    # stage a: per-sample poses, cameras, structure and distortion
    T_ee = fk(q, P.T_world_base, P.dh)
    Jg, Jb = stage_a_jacobians(T_ee, P.p_ee, P.K, P.T_cam_world, obs, P.dist)

    def ra(Te, dist):
        uvp, front, depth = cameras(structure(Te, P.p_ee), P.K, P.T_cam_world, dist)
        return pixel_residual(uvp, front, depth, uv_obs, obs, P.K)

    assert torch.allclose(Jg["dist"], jacfwd(lambda x: ra(T_ee, x))(P.dist), atol=1e-7)
    assert torch.allclose(Jb["T_world_ee"], jacfwd(lambda e: ra(T_ee @ se3_exp(e), P.dist))(torch.zeros(6)),
                          atol=1e-7)
