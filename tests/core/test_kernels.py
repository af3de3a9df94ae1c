"""The numpy kernel (durablevs.core.kernels): forward kinematics, pixels and their joint and pose Jacobians
against the torch model, autograd and central differences, in float64."""

import numpy as np
import pytest
import torch

from durablevs.core.geometry import se3_exp
from durablevs.core.kernels import (
    ModelArrays,
    PixelResidual,
    fk,
    geometric_jacobian,
    image_jacobian,
    pixels,
    pose_pixel_jacobian,
    pose_twists,
    predict,
    prepare,
    so3_exp,
)
from durablevs.core.model import DVSModel, Params, cameras, structure
from durablevs.core.model import fk as torch_fk
from durablevs.core.model import predict as torch_predict


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_kernels_match_the_torch_model(synthetic_cells, robot):
    cell = synthetic_cells[robot]
    model = cell.true_model()
    A = prepare(model)
    q = cell.sample_joints(5, np.random.default_rng(0))
    P = model.params()
    T_ref = torch_fk(torch.as_tensor(q), P.T_world_base, P.dh).numpy()
    np.testing.assert_allclose(fk(A, q), T_ref, atol=1e-12)
    uv, _, front = image_jacobian(A, q)
    ref = model.predict_np(q)
    np.testing.assert_allclose(uv[front], ref[front], atol=1e-9)
    # batched equals looped
    for k in range(len(q)):
        np.testing.assert_allclose(image_jacobian(A, q[k:k + 1])[1][0], image_jacobian(A, q)[1][k],
                                   atol=1e-12)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_analytic_jacobians_against_central_differences(synthetic_cells, robot, joint_jacobians_match_differences):
    A = prepare(synthetic_cells[robot].true_model())
    q = synthetic_cells[robot].sample_joints(3, np.random.default_rng(1))
    joint_jacobians_match_differences(A, q)


def test_pose_jacobian_against_central_differences_on_the_manifold(targets, synthetic_cells):
    A = prepare(synthetic_cells["ur5"].true_model())
    q, uv = targets(synthetic_cells["ur5"], 2, 2)
    T0 = fk(A, q)
    w = np.ones(uv.shape[:-1])
    ev = PixelResidual(A, np.zeros_like(uv), w)
    r0, cache = ev.residual(T0)
    J = ev.jacobian(cache, pose_twists(T0).reshape(2, 6, 12).transpose(0, 2, 1))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h

        def moved(s, d=d):
            E = np.eye(4)
            E[:3, :3] = so3_exp(s * d[3:])
            E[:3, 3] = s * d[:3]
            return ev.residual(T0 @ E)[0]

        np.testing.assert_allclose(J[..., k], (moved(1) - moved(-1)) / (2 * h), atol=2e-6 * np.abs(J).max())


# ---------------------------------------------------------------------------------------------------
# the kernel functions the benchmark times agree with autograd (were the benchmark's own numpy copies)


def _pose_setup(ur5_cell):
    model = ur5_cell.true_model()
    P = model.params()
    q = torch.as_tensor(ur5_cell.robot.home)
    with torch.no_grad():
        T = model.kinematics(q)
    return prepare(model), P, T


def test_pixels_match_the_model(ur5_cell):
    A, P, T = _pose_setup(ur5_cell)
    with torch.no_grad():
        uv = cameras(structure(T, P.p_ee), P.K, P.T_cam_world)[0].numpy()
    got, front = pixels(A, T.numpy()[None])
    assert front.all()
    np.testing.assert_allclose(got[0], uv, atol=1e-9)


def test_pose_pixel_jacobian_matches_jacfwd(ur5_cell):
    from torch.func import jacfwd

    A, P, T = _pose_setup(ur5_cell)
    f = lambda d: cameras(structure(T @ se3_exp(d), P.p_ee), P.K, P.T_cam_world)[0]  # noqa: E731
    J = jacfwd(f)(torch.zeros(6, dtype=torch.float64)).numpy()
    uv, Jn, _ = pose_pixel_jacobian(A, T.numpy()[None])
    np.testing.assert_allclose(uv[0], f(torch.zeros(6, dtype=torch.float64)).detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(Jn[0], J, rtol=1e-7, atol=1e-6)


def test_geometric_jacobian_gives_the_autograd_pose_loss_gradient(ur5_cell):
    """d/dq |R - R_g|^2 + |t - t_g|^2 from the geometric Jacobian J = [v; w] (a joint speed moves t at v and
    turns R at dR = [w]x R) equals autograd through the torch forward kinematics."""
    model = ur5_cell.true_model()
    A = prepare(model)
    P = model.params()
    q0 = ur5_cell.robot.home + 0.1
    with torch.no_grad():
        Tg = torch_fk(torch.as_tensor(ur5_cell.robot.home - 0.2), P.T_world_base, P.dh).numpy()
    q = torch.as_tensor(q0).requires_grad_()
    ((torch_fk(q, P.T_world_base, P.dh)[:3, :] - torch.as_tensor(Tg[:3, :])) ** 2).sum().backward()
    T, J = geometric_jacobian(A, q0[None])
    T, J = T[0], J[0]
    G = (T[:3, :3] - Tg[:3, :3]) @ T[:3, :3].T
    a = np.array([G[2, 1] - G[1, 2], G[0, 2] - G[2, 0], G[1, 0] - G[0, 1]])
    g = 2 * (J[:3].T @ (T[:3, 3] - Tg[:3, 3]) + J[3:].T @ a)
    np.testing.assert_allclose(g, q.grad.numpy(), rtol=1e-5, atol=1e-7)


def test_kinematics_only_arrays_need_no_camera(ur5_cell):
    model = ur5_cell.true_model()
    A = prepare(model)
    K = ModelArrays.kinematics_only(A.T_world_base, A.dh)
    assert K.m == 0 and K.c == 0 and K.dlt is None
    q = ur5_cell.sample_joints(3, np.random.default_rng(4))
    np.testing.assert_allclose(fk(K, q), fk(A, q), atol=1e-14)
    np.testing.assert_allclose(geometric_jacobian(K, q)[1], geometric_jacobian(A, q)[1], atol=1e-14)
    np.testing.assert_allclose(fk(ModelArrays.kinematics_only(None, A.dh), q)[:, 3, 3], 1.0)


def camera_among_the_features(model, q):
    """The model with camera 0 moved to the features' centroid at q[0] (same orientation): some features are
    then behind it, some in front (Params, and the DVSModel)."""
    P = model.params()
    with torch.no_grad():
        X = structure(torch_fk(torch.as_tensor(q[:1]), P.T_world_base, P.dh), P.p_ee)[0]
    Tc = P.T_cam_world.clone()
    Tc[0, :3, 3] = -Tc[0, :3, :3] @ X.mean(0)
    P = Params(P.T_world_base, P.dh, P.p_ee, P.K, Tc)
    return P, DVSModel.from_params(P)


def test_predict_matches_the_torch_model_behind_the_camera_too(ur5_cell):
    """kernels.predict: pixels, in_front and depth as core.model.predict / DVSModel.predict_np in float64, with
    features behind a camera (there in_front is False and predict_np's NaN; the kernel's uv stays finite)."""
    q = ur5_cell.sample_joints(6, np.random.default_rng(7))
    P, model = camera_among_the_features(ur5_cell.true_model(), q)
    A = ModelArrays.from_params(P)
    uv, front, depth = predict(A, q)
    with torch.no_grad():
        uv_t, front_t, depth_t = (x.numpy() for x in torch_predict(torch.as_tensor(q), *P.astuple()))
    assert uv.dtype == depth.dtype == np.float64 and uv.shape == uv_t.shape and front.shape == front_t.shape
    assert (~front[:, 0]).any() and front[:, 0].any() and front[:, 1].all()
    np.testing.assert_array_equal(front, front_t)
    np.testing.assert_allclose(depth, depth_t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(uv[front], uv_t[front], rtol=0, atol=1e-9)
    ref = model.predict_np(q)
    assert np.isnan(ref[~front]).all() and np.isfinite(uv).all()
    np.testing.assert_allclose(uv[front], ref[front], rtol=0, atol=1e-9)
    # from a DVSModel (prepare) and from its Params: the same arrays
    # (behind the camera the pixels reach 1e7-1e8: relative round-off of the two paths' arrays, not absolute)
    np.testing.assert_allclose(predict(prepare(model), q)[0], uv, rtol=1e-12, atol=1e-12)
