import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from durablevs.core.geometry import (
    dh_transform,
    invert_T,
    kabsch,
    look_at,
    matrix_from_rotvec,
    np_T,
    project,
    rotvec_from_matrix,
    se3_exp,
    so3_exp,
    transform_points,
    triangulate_dlt,
)


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_so3_exp_is_a_rotation_and_matches_scipy(shape):
    phi = torch.as_tensor(np.random.default_rng(0).normal(size=shape))
    R = so3_exp(phi)
    eye = torch.eye(3).expand(R.shape)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert np.allclose(R.numpy(), matrix_from_rotvec(phi.numpy()), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 1.0, np.pi - 1e-6, np.pi])
def test_so3_exp_singular_points_and_log_roundtrip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    phi = torch.as_tensor(axis * angle, dtype=torch.float64)
    R = so3_exp(phi).numpy()
    assert np.isfinite(R).all()
    back = matrix_from_rotvec(rotvec_from_matrix(R))
    assert np.allclose(back, R, atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-5, 0.7, np.pi - 1e-3])
def test_so3_exp_gradcheck_including_identity(angle):
    axis = torch.tensor([0.2, 0.9, -0.4])
    phi = (axis / axis.norm() * angle).requires_grad_(True)
    assert gradcheck(so3_exp, (phi,), eps=1e-7, atol=1e-6)
    # no NaN gradient at exactly zero (kornia #4404)
    z = torch.zeros(3, requires_grad=True)
    so3_exp(z).sum().backward()
    assert torch.isfinite(z.grad).all()


def test_se3_compose_inverse_identity():
    xi = torch.as_tensor(np.random.default_rng(1).normal(size=(7, 6)))
    T = se3_exp(xi)
    I = T @ invert_T(T)
    assert torch.allclose(I, torch.eye(4).expand_as(I), atol=1e-12)
    p = torch.randn(7, 5, 3, dtype=torch.float64)
    q = transform_points(invert_T(T), transform_points(T, p))
    assert torch.allclose(p, q, atol=1e-12)


def test_dh_transform_matches_product_of_elementary_transforms():
    th, d, a, al = 0.3, 0.2, -0.4, 1.1
    Rz = np_T(matrix_from_rotvec(np.array([0, 0, th])), np.zeros(3))
    Tz = np_T(np.eye(3), np.array([0, 0, d]))
    Tx = np_T(np.eye(3), np.array([a, 0, 0]))
    Rx = np_T(matrix_from_rotvec(np.array([al, 0, 0])), np.zeros(3))
    want = Rz @ Tz @ Tx @ Rx
    got = dh_transform(*(torch.tensor(x, dtype=torch.float64) for x in (th, d, a, al))).numpy()
    assert np.allclose(got, want, atol=1e-14)


def test_dh_transform_gradcheck():
    args = tuple(torch.tensor(x, dtype=torch.float64, requires_grad=True) for x in (0.3, 0.2, -0.4, 1.1))
    assert gradcheck(dh_transform, args)


def test_project_unproject_roundtrip_and_behind_camera():
    K = torch.tensor([600.0, 610.0, 320.0, 240.0])
    rng = np.random.default_rng(2)
    uv = torch.as_tensor(rng.uniform(0, 640, (10, 2)))
    z = torch.as_tensor(rng.uniform(0.5, 3.0, 10))
    x = (uv[:, 0] - K[2]) / K[0] * z
    y = (uv[:, 1] - K[3]) / K[1] * z
    p = torch.stack([x, y, z], -1)
    uv2, front = project(K, p)
    assert front.all()
    assert torch.allclose(uv, uv2, atol=1e-10)
    behind = torch.tensor([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]])
    uvb, fb = project(K, behind)
    assert not fb.any()
    assert torch.isfinite(uvb).all()


def test_look_at_puts_the_target_on_the_optical_axis():
    T = look_at(np.array([1.0, 2.0, 1.5]), np.array([0.2, 0.1, 0.3]))
    p = T[:3, :3] @ np.array([0.2, 0.1, 0.3]) + T[:3, 3]
    assert abs(p[0]) < 1e-12 and abs(p[1]) < 1e-12 and p[2] > 0


def test_triangulate_dlt_recovers_a_known_point_from_three_pixel_views():
    X = np.array([0.1, -0.2, 1.5])
    K = np.array([[600.0, 0, 320], [0, 610.0, 240], [0, 0, 1]])
    P = []
    for eye in ([0.0, 0, 0], [0.4, 0, 0.1], [-0.2, 0.3, 0]):
        T_cam_world = look_at(np.array(eye), X + 0.05)
        P.append(K @ T_cam_world[:3])
    P = np.array(P)  # (3, 3, 4) K [R | t]
    h = P @ np.append(X, 1.0)
    x = h[:, :2] / h[:, 2:]  # pixels
    assert np.allclose(triangulate_dlt(P, x), X, atol=1e-9)
    assert np.allclose(triangulate_dlt(P[:2], x[:2]), X, atol=1e-9)  # two views suffice


def test_kabsch_recovers_a_known_transform():
    rng = np.random.default_rng(3)
    T = np_T(matrix_from_rotvec(rng.normal(size=3)), rng.normal(size=3))
    P = rng.normal(size=(6, 3))
    Q = P @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(kabsch(P, Q), T, atol=1e-10)
