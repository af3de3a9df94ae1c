import numpy as np
import torch

from durablevs.core.geometry import matrix_from_rotvec, np_T, transform_points
from durablevs.solvers import RobustKernel, Var, lbfgs_minimize, levenberg_marquardt


def _rigid_problem(seed=0, T=6, k=5):
    """Per-sample rigid poses (blocks) + one shared point set (global): a known-answer bundle problem."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(k, 3))
    poses = np.stack([np_T(matrix_from_rotvec(rng.normal(size=3) * 0.5), rng.normal(size=3)) for _ in range(T)])
    obs = np.einsum("tij,kj->tki", poses[:, :3, :3], P) + poses[:, None, :3, 3]
    return P, poses, torch.as_tensor(obs)


def test_lm_recovers_known_poses_and_points_with_schur_blocks():
    P, poses, obs = _rigid_problem()
    rng = np.random.default_rng(1)
    # perturb everything; fix the first pose (gauge)
    P0 = P + rng.normal(0, 0.05, P.shape)
    poses0 = poses.copy()
    for t in range(1, len(poses)):
        poses0[t] = poses[t] @ np_T(matrix_from_rotvec(rng.normal(0, 0.1, 3)), rng.normal(0, 0.1, 3))
    gl = {"P": Var(torch.as_tensor(P0))}
    bl = {"T": Var(torch.as_tensor(poses0), "se3_right")}
    first = torch.zeros(len(poses), 1, 1)
    first[0] = 1.0

    def res(v):
        T = v["T"]
        T = first * torch.as_tensor(poses) + (1 - first) * T  # sample 0 held at the truth
        return (transform_points(T, v["P"]) - obs).reshape(len(poses), -1), None

    out = levenberg_marquardt(res, gl, bl, group=3, max_iter=50)
    assert out.converged
    assert out.cost < 1e-18
    assert np.allclose(out.values["P"].numpy(), P, atol=1e-8)
    assert np.allclose(out.values["T"].numpy()[1:], poses[1:], atol=1e-8)


def test_schur_step_equals_dense_step():
    # same problem, once with poses as blocks, once with them flattened into the globals
    P, poses, obs = _rigid_problem(2, T=4, k=4)
    rng = np.random.default_rng(3)
    P0 = torch.as_tensor(P + rng.normal(0, 0.05, P.shape))
    Tp = torch.as_tensor(np.stack([p @ np_T(matrix_from_rotvec(rng.normal(0, 0.05, 3)), rng.normal(0, 0.05, 3))
                                   for p in poses]))

    def res(v):
        return (transform_points(v["T"], v["P"]) - obs).reshape(len(poses), -1), (v["P"][0] - torch.as_tensor(P[0]))

    a = levenberg_marquardt(res, {"P": Var(P0.clone())}, {"T": Var(Tp.clone(), "se3_right")}, group=3, max_iter=1)
    b = levenberg_marquardt(res, {"P": Var(P0.clone()), "T": Var(Tp.clone(), "se3_right")}, None, group=3, max_iter=1)
    assert np.allclose(a.values["P"].numpy(), b.values["P"].numpy(), atol=1e-10)
    assert np.allclose(a.values["T"].numpy(), b.values["T"].numpy(), atol=1e-10)


def test_free_mask_keeps_fixed_coordinates():
    x0 = torch.tensor([1.0, 2.0, 3.0])
    free = torch.tensor([True, False, True])
    out = levenberg_marquardt(lambda v: ((v["x"] - 5.0).reshape(1, 3), None), {"x": Var(x0, free=free)}, group=1)
    assert np.allclose(out.values["x"].numpy(), [5.0, 2.0, 5.0])


def test_robust_kernel_rejects_an_outlier():
    rng = np.random.default_rng(4)
    y = torch.as_tensor(rng.normal(0, 0.1, (40, 2)) + np.array([1.0, -2.0]))
    y[0] = torch.tensor([50.0, 50.0])

    def res(v):
        return (v["mu"] - y).reshape(40, 2), None

    l2 = levenberg_marquardt(res, {"mu": Var(torch.zeros(2))}, group=2)
    hub = levenberg_marquardt(res, {"mu": Var(torch.zeros(2))}, group=2, robust=RobustKernel("huber", 0.3),
                              max_iter=100)
    cau = levenberg_marquardt(res, {"mu": Var(torch.zeros(2))}, group=2, robust=RobustKernel("cauchy", 0.3),
                              max_iter=100)
    truth = np.array([1.0, -2.0])
    assert np.linalg.norm(l2.values["mu"].numpy() - truth) > 0.5
    assert np.linalg.norm(hub.values["mu"].numpy() - truth) < 0.1
    assert np.linalg.norm(cau.values["mu"].numpy() - truth) < 0.05


def test_lbfgs_reference_reaches_the_same_minimum():
    P, poses, obs = _rigid_problem(5, T=3, k=5)
    rng = np.random.default_rng(6)
    P0 = torch.as_tensor(P + rng.normal(0, 0.05, P.shape))

    def res(v):
        return (transform_points(torch.as_tensor(poses), v["P"]) - obs).reshape(3, -1), None

    a = levenberg_marquardt(res, {"P": Var(P0.clone())}, group=3)
    b = lbfgs_minimize(res, {"P": Var(P0.clone())}, group=3)
    assert np.allclose(a.values["P"].numpy(), P, atol=1e-8)
    assert np.allclose(b.values["P"].numpy(), P, atol=1e-5)
