import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from durablevs.core.geometry import np_dh
from durablevs.core.model import DVSModel, cameras, fk, predict, structure
from durablevs.sim.synthetic import ROBOTS, make_synthetic_cell

UR5 = ROBOTS["ur5"].dh


def test_ur5_fk_zero_configuration_hand_computed():
    # standard-DH UR5 at q = 0: x = a2 + a3, y = -(d4 + d6), z = d1 - d5, tool z along -y
    T = fk(torch.zeros(6), torch.eye(4, dtype=torch.float64), torch.as_tensor(UR5)).numpy()
    assert np.allclose(T[:3, 3], [-0.425 - 0.39225, -(0.10915 + 0.0823), 0.089159 - 0.09465], atol=1e-12)
    assert np.allclose(T[:3, 2], [0, -1, 0], atol=1e-12)


def test_ur5_fk_base_rotation_hand_computed():
    q = torch.tensor([np.pi / 2, 0, 0, 0, 0, 0])
    T = fk(q, torch.eye(4, dtype=torch.float64), torch.as_tensor(UR5)).numpy()
    x, y = -0.425 - 0.39225, -(0.10915 + 0.0823)
    assert np.allclose(T[:3, 3], [-y, x, 0.089159 - 0.09465], atol=1e-12)


def test_ur5_fk_shoulder_up_hand_computed():
    # q2 = -pi/2 lifts the upper arm and forearm straight up: z = d1 + |a2| + |a3| - d5? (d5 is along
    # the forearm direction after joint 4 twists); compare with the product of the static DH transforms
    q = np.array([0.0, -np.pi / 2, 0, 0, 0, 0])
    T = fk(torch.as_tensor(q), torch.eye(4, dtype=torch.float64), torch.as_tensor(UR5)).numpy()
    want = np.eye(4)
    for i in range(6):
        want = want @ np_dh(q[i] + UR5[i, 0], UR5[i, 1], UR5[i, 2], UR5[i, 3])
    assert np.allclose(T, want, atol=1e-12)
    assert np.isclose(T[2, 3], 0.089159 + 0.425 + 0.39225, atol=1e-12)


def test_fk_batched_equals_looped():
    dh = torch.as_tensor(ROBOTS["iiwa7"].dh)
    q = torch.as_tensor(np.random.default_rng(0).normal(size=(4, 3, 7)))
    Tb = fk(q, torch.eye(4, dtype=torch.float64), dh)
    for i in range(4):
        for j in range(3):
            assert torch.allclose(Tb[i, j], fk(q[i, j], torch.eye(4, dtype=torch.float64), dh), atol=1e-14)


def test_parameter_count():
    for robot, c in (("ur5", 2), ("iiwa7", 3)):
        model = make_synthetic_cell(robot, c, 0).true_model()
        assert model.num_parameters() == 6 + 4 * model.n + 3 * model.m + 10 * model.c


def _small_problem():
    cell = make_synthetic_cell("ur5", 2, 0)
    m = cell.true_model()
    q = torch.as_tensor(cell.sample_joints(3, np.random.default_rng(0)))
    return m, q


@pytest.mark.parametrize("group", ["dh", "base_rotvec", "base_trans", "p_ee", "K", "rotvec", "trans", "joints"])
def test_gradcheck_every_parameter_group(group):
    m, q = _small_problem()
    P = {
        "dh": m.kinematics.dh, "base_rotvec": m.kinematics.base_rotvec, "base_trans": m.kinematics.base_trans,
        "p_ee": m.features.p_ee, "K": m.cameras.K, "rotvec": m.cameras.rotvec, "trans": m.cameras.trans,
    }
    x0 = (q if group == "joints" else P[group]).detach().clone().requires_grad_(True)

    def f(x):
        with torch.no_grad():
            for v in P.values():
                v.requires_grad_(False)
        if group == "joints":
            uv, _ = m(x)
            return uv
        orig = P[group].data.clone()
        mod = {"dh": m.kinematics, "base_rotvec": m.kinematics, "base_trans": m.kinematics, "p_ee": m.features,
               "K": m.cameras, "rotvec": m.cameras, "trans": m.cameras}[group]
        name = group
        delattr(mod, name)
        setattr(mod, name, x)
        try:
            uv, _ = m(q)
        finally:
            delattr(mod, name)
            mod.register_parameter(name, torch.nn.Parameter(orig))
        return uv

    assert gradcheck(f, (x0,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_stage_functions_compose_to_predict():
    m, q = _small_problem()
    P = m.params()
    uv1, f1, _ = predict(q, *P.astuple())
    uv2, f2, _ = cameras(structure(fk(q, P.T_world_base, P.dh), P.p_ee), P.K, P.T_cam_world)
    uv3, f3 = m(q)
    assert torch.allclose(uv1, uv2) and torch.allclose(uv1, uv3)
    assert (f1 == f3).all()


def test_points_behind_camera_are_marked_not_visible():
    m, q = _small_problem()
    P = m.params()
    T_flip = P.T_cam_world.clone()
    T_flip[:, :3, :3] = -T_flip[:, :3, :3]  # a camera looking the other way (det -1 is fine for this check)
    T_flip[:, :3, 3] = -T_flip[:, :3, 3]
    uv, front, depth = predict(q, P.T_world_base, P.dh, P.p_ee, P.K, T_flip)
    assert not front.any()
    assert torch.isfinite(uv).all()
    m2 = DVSModel.from_params(P)
    assert np.isfinite(m2.predict_np(q.numpy())).all()
