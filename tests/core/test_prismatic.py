"""Prismatic joints (d = d_offset + q) in the torch model, the numpy kernel and the analytic Jacobians: known
answers, kernels against torch with mixed joint types, float64 gradient checks and central differences."""

import numpy as np
import pytest
import torch
from torch.func import jacfwd

from durablevs.core.errors import DVSError
from durablevs.core.geometry import look_at, se3_exp
from durablevs.core.jacobians import full_model_jacobians, kinematics_points_jacobians
from durablevs.core.kernels import ModelArrays, fk, geometric_jacobian, predict
from durablevs.core.model import DVSModel, Kinematics, check_joint_types
from durablevs.core.model import fk as torch_fk
from durablevs.core.model import predict as torch_predict
from durablevs.core.residuals import observation_tensors, pixel_residual, points_residual

TYPES = ["RRPR", "PPPR", "PRRP"]


def mixed_model(types: str, seed: int = 0) -> DVSModel:
    """A random arm with the given joint types, 8 features, 2 cameras looking at it (about 1.5 m away)."""
    rng = np.random.default_rng(seed)
    n = len(types)
    dh = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.05, 0.3, n),
                          rng.choice([0.0, np.pi / 2, -np.pi / 2], n) + rng.normal(0, 0.1, n)])
    p_ee = rng.uniform(-0.08, 0.08, (8, 3)) + [0, 0, 0.1]
    K = np.tile([600.0, 600.0, 320.0, 240.0], (2, 1))
    T_cam = np.stack([look_at([1.5, 0.3, 0.8], [0, 0, 0.2]), look_at([-0.4, 1.4, 1.0], [0, 0, 0.2])])
    return DVSModel.from_arrays(np.eye(4), dh, p_ee, K, T_cam, joint_types=types)


def joints(types: str, T: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.where(np.array(list(types)) == "P", rng.uniform(-0.15, 0.15, (T, len(types))),
                    rng.uniform(-1.0, 1.0, (T, len(types))))


def test_a_prismatic_joint_translates_along_its_axis():
    # known answer: one slide with a zero DH row moves the end effector by q along the base z axis
    q = torch.tensor([[0.0], [0.3], [-0.25]], dtype=torch.float64)
    T = torch_fk(q, torch.eye(4, dtype=torch.float64), torch.zeros(1, 4, dtype=torch.float64), "P")
    np.testing.assert_allclose(T[:, :3, 3].numpy(), [[0, 0, 0], [0, 0, 0.3], [0, 0, -0.25]], atol=1e-15)
    np.testing.assert_allclose(T[:, :3, :3].numpy(), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-15)
    # RP: a slide of 0.2 after a quarter turn with a = 0.5 and alpha = -pi/2 moves along the rotated axis
    dh = np.array([[0.0, 0.0, 0.5, -np.pi / 2], [0.0, 0.1, 0.0, 0.0]])
    A = ModelArrays.kinematics_only(None, dh, "RP")
    T_np = fk(A, np.array([[np.pi / 2, 0.2]]))[0]
    # frame 1: origin Rz(pi/2) (0.5, 0, 0) = (0, 0.5, 0), z1 = Rz(pi/2) Rx(-pi/2) e_z = (-1, 0, 0); d = 0.1 + 0.2
    np.testing.assert_allclose(T_np[:3, 3], [-0.3, 0.5, 0.0], atol=1e-12)
    _, J = geometric_jacobian(A, np.array([[np.pi / 2, 0.2]]))
    np.testing.assert_allclose(J[0, :, 1], [-1.0, 0, 0, 0, 0, 0], atol=1e-12)  # linear z1, no angular part


def test_joint_types_are_validated():
    with pytest.raises(DVSError, match="joint_types"):
        check_joint_types("RRX", 3)
    with pytest.raises(DVSError, match="joint_types"):
        Kinematics(np.zeros((3, 4)), joint_types="RP")
    assert check_joint_types("rrr", 3) is None and check_joint_types("rpr", 3) == "RPR"


@pytest.mark.parametrize("types", TYPES)
def test_kernels_match_torch_with_mixed_types(types):
    model = mixed_model(types)
    A = ModelArrays.from_model(model)
    assert A.joint_types == types and ModelArrays.from_params(model.params()).joint_types == types
    q = joints(types, 6)
    P = model.params()
    np.testing.assert_allclose(fk(A, q), torch_fk(torch.as_tensor(q), P.T_world_base, P.dh, types).numpy(),
                               atol=1e-12)
    uv, front, depth = predict(A, q)
    uv_t, front_t, depth_t = torch_predict(torch.as_tensor(q), *P.astuple(), types)
    assert (front == front_t.numpy()).all() and front.all()
    np.testing.assert_allclose(uv, uv_t.numpy(), atol=1e-9)
    np.testing.assert_allclose(depth, depth_t.numpy(), atol=1e-12)
    # the revolute reading of the same table differs (the test can fail)
    assert np.abs(fk(ModelArrays.kinematics_only(None, A.dh), q) - fk(A, q)).max() > 1e-3


@pytest.mark.parametrize("types", TYPES)
def test_joint_jacobians_against_central_differences(types, joint_jacobians_match_differences):
    A = ModelArrays.from_model(mixed_model(types, 2))
    q = joints(types, 3, 3)
    joint_jacobians_match_differences(A, q)
    _, Jg = geometric_jacobian(A, q)
    for i in range(A.n):  # a slide: linear part its unit axis, no angular part
        if types[i] == "P":
            assert np.abs(Jg[:, 3:, i]).max() < 1e-12 and np.allclose(np.linalg.norm(Jg[:, :3, i], axis=1), 1.0)


@pytest.mark.parametrize("types", ["RRPR", "PPPR"])
def test_torch_gradcheck_through_prismatic_rows(types):
    model = mixed_model(types, 4)
    P = model.params()
    q = torch.as_tensor(joints(types, 2, 5), dtype=torch.float64).requires_grad_(True)
    dh = P.dh.clone().requires_grad_(True)

    def f(q, dh):
        return torch_predict(q, P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world, types)[0]

    assert torch.autograd.gradcheck(f, (q, dh), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("types", ["RRPR", "PPPR"])
def test_analytic_learning_jacobians_with_prismatic_rows(types):
    model = mixed_model(types, 6)
    P = model.params()
    q = torch.as_tensor(joints(types, 5, 7))
    dh = P.dh + 0.01 * torch.as_tensor(np.random.default_rng(0).normal(size=P.dh.shape))
    uv_t, _, _ = torch_predict(q, *P.astuple(), types)
    uv, obs = observation_tensors(uv_t.numpy() + 0.5)
    J = full_model_jacobians(q, P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world, obs, types)

    def r_of(Tb, d, p, K, Tc):
        uvp, front, depth = torch_predict(q, Tb, d, p, K, Tc, types)
        return pixel_residual(uvp, front, depth, uv, obs, K)

    args = (P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world)
    assert torch.allclose(J["dh"], jacfwd(lambda x: r_of(args[0], x, *args[2:]))(dh), atol=1e-7, rtol=1e-6)
    Jb = jacfwd(lambda d: r_of(P.T_world_base @ se3_exp(d), *args[1:]))(torch.zeros(6, dtype=torch.float64))
    assert torch.allclose(J["T_world_base"], Jb, atol=1e-7, rtol=1e-6)
    # stage b: points of the chain against poses
    G = se3_exp(torch.tensor([0.01, 0.02, 0.03, 0.1, -0.1, 0.05], dtype=torch.float64))
    pts = P.p_ee[:4]
    T_obs = torch_fk(q, P.T_world_base, P.dh, types)
    Jk = kinematics_points_jacobians(q, P.T_world_base, dh, G, pts, types)
    want = jacfwd(lambda d: points_residual(torch_fk(q, P.T_world_base, d, types) @ G, T_obs, pts))(dh)
    assert torch.allclose(Jk["dh"], want, atol=1e-8)


def test_poe_points_jacobians_with_slides_match_autodiff():
    from durablevs.core.jacobians import poe_points_jacobians
    from durablevs.learning.poe import poe_fk

    rng = np.random.default_rng(3)
    n, T = 5, 6
    pm = np.array([False, True, False, True, True])
    dq = torch.as_tensor(rng.uniform(-0.5, 0.5, (T, n)))
    dq[0] = 0.0
    w = torch.as_tensor(rng.normal(size=(n, 3)))
    p = torch.as_tensor(rng.normal(size=(n, 3)))
    M = se3_exp(torch.as_tensor(rng.normal(size=6)))
    pts = torch.as_tensor(rng.normal(size=(4, 3)))
    T_obs = se3_exp(torch.as_tensor(rng.normal(size=(T, 6))))
    J = poe_points_jacobians(dq, w, p, M, pts, pm)

    def r_of(w_, p_, M_):
        return points_residual(poe_fk(dq, w_, p_, M_, pm), T_obs, pts)

    assert torch.allclose(J["w"], jacfwd(lambda x: r_of(x, p, M))(w), atol=1e-9)
    assert torch.allclose(J["p"], jacfwd(lambda x: r_of(w, x, M))(p), atol=1e-9)
    assert torch.allclose(J["M"], jacfwd(lambda d: r_of(w, p, M @ se3_exp(d)))(torch.zeros(6)), atol=1e-9)
    # a slide translates by w dq (known answer), whatever p says
    one = poe_fk(torch.tensor([[0.0, 0.3, 0.0, 0.0, 0.0]], dtype=torch.float64), w, p,
                 torch.eye(4, dtype=torch.float64), pm)
    np.testing.assert_allclose(one[0, :3, 3].numpy(), 0.3 * w[1].numpy(), atol=1e-12)


@pytest.mark.parametrize("family,seed", [("scara", 0), ("gantry", 1), ("gantry", 2)])
def test_model_and_kernel_render_zoo_prismatic_cells_like_the_independent_generator(family, seed):
    """The zoo (plain numpy DH chain with prismatic rows + cv2.projectPoints, no durablevs model code) is the
    reference: the torch model and the numpy kernel with the cell's true parameters give the same pixels."""
    from durablevs.sim.zoo import make_zoo_cell

    cell = make_zoo_cell(family, 2, seed)
    model = DVSModel.from_arrays(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world,
                                 joint_types=cell.joint_types)
    q = cell.sample_joints(6, np.random.default_rng(seed))
    want = cell.render(q)
    seen = np.isfinite(want).all(-1)
    assert seen.mean() > 0.3
    np.testing.assert_allclose(model.predict_np(q)[seen], want[seen], atol=1e-8)
    uv, front, _ = predict(ModelArrays.from_model(model), q)
    np.testing.assert_allclose(uv[seen], want[seen], atol=1e-8)
