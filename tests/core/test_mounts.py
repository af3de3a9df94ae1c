"""Mounts (issue 20): hand cameras and world-fixed features in the torch model, the numpy kernels, the dataset and
model files. The reference pixels come from a plain numpy DH chain and ``cv2.projectPoints`` (not the model)."""

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from durablevs.core import kernels as kr
from durablevs.core.errors import DVSError
from durablevs.core.model import GAUGE, GAUGE_HAND, DVSModel, predict
from durablevs.core.mounts import motion_sign, parse_camera_mount, parse_feature_mount
from durablevs.io.dataset import Dataset, load_dataset
from durablevs.io.model_file import load_model, save_model

N, M, C = 6, 8, 3
CAM_MOUNT, FEAT_MOUNT = "HWH", "EEEWWWWE"


def _T(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def rig():
    rng = np.random.default_rng(0)
    dh = np.c_[rng.uniform(-1, 1, N), rng.uniform(0, 0.3, N), rng.uniform(0, 0.4, N),
               rng.choice([0, np.pi / 2, -np.pi / 2], N)]
    Tb = _T([0, 0, 0.3], [0.1, 0, 0])
    p = rng.normal(0, 0.1, (M, 3))
    K = np.array([[600.0, 610.0, 320.0, 240.0]] * C)
    Tc = np.stack([_T(rng.normal(0, 0.3, 3), [0, 0, 2.0]) for _ in range(C)])
    dist = np.zeros((C, 5))
    dist[1] = [-0.1, 0.02, 0.001, 0.0, 0.0]
    return dict(dh=dh, Tb=Tb, p=p, K=K, Tc=Tc, dist=dist, q=rng.normal(0, 0.3, (5, N)))


def _reference_pixels(r, q):
    """Plain numpy standard DH and cv2.projectPoints, camera/feature by camera/feature."""
    out = np.zeros((len(q), C, M, 2))
    for t, qq in enumerate(q):
        T = r["Tb"].copy()
        for (th, d, a, al), qi in zip(r["dh"], qq):
            th = th + qi
            T = T @ np.array([[np.cos(th), -np.sin(th) * np.cos(al), np.sin(th) * np.sin(al), a * np.cos(th)],
                              [np.sin(th), np.cos(th) * np.cos(al), -np.cos(th) * np.sin(al), a * np.sin(th)],
                              [0, np.sin(al), np.cos(al), d], [0, 0, 0, 1]])
        for k in range(C):
            T_cam_world = r["Tc"][k] @ np.linalg.inv(T) if CAM_MOUNT[k] == "H" else r["Tc"][k]
            Km = np.array([[r["K"][k, 0], 0, r["K"][k, 2]], [0, r["K"][k, 1], r["K"][k, 3]], [0, 0, 1]])
            for j in range(M):
                pw = T[:3, :3] @ r["p"][j] + T[:3, 3] if FEAT_MOUNT[j] == "E" else r["p"][j]
                uv, _ = cv2.projectPoints(pw[None], cv2.Rodrigues(T_cam_world[:3, :3])[0], T_cam_world[:3, 3], Km,
                                          r["dist"][k])
                out[t, k, j] = uv.ravel()
    return out


def _model(r, dist=True):
    return DVSModel.from_arrays(r["Tb"], r["dh"], r["p"], r["K"], r["Tc"], dist=r["dist"] if dist else None,
                                camera_mount=CAM_MOUNT, feature_mount=FEAT_MOUNT)


def test_parsers_and_signs():
    assert parse_camera_mount("hw", 2) == "HW" and parse_camera_mount("WW", 2) is None
    assert parse_feature_mount("EW", 2) == "EW" and parse_feature_mount(None, 2) is None
    for bad in ("HX", "H"):
        with pytest.raises(DVSError, match="camera_mount"):
            parse_camera_mount(bad, 2)
    assert motion_sign("HW", "EW", 2, 2).tolist() == [[0.0, -1.0], [1.0, 0.0]]


def test_model_and_kernels_match_cv2(rig):
    M_ = _model(rig)
    ref = _reference_pixels(rig, rig["q"])
    assert np.abs(M_.predict_np(rig["q"]) - ref).max() < 1e-8
    uv, front, _ = kr.predict(kr.prepare(M_), rig["q"])
    assert front.all() and np.abs(uv - ref).max() < 1e-8
    assert M_.gauge == GAUGE_HAND and M_.mounted and kr.prepare(M_).dlt is None


@pytest.mark.parametrize("dist", [False, True])
def test_kernel_jacobians_finite_differences(rig, dist):
    A = kr.prepare(_model(rig, dist))
    q = rig["q"]
    _, J, _ = kr.image_jacobian(A, q)
    h = 1e-6
    for i in range(N):
        dq = np.zeros(N)
        dq[i] = h
        Jn = (kr.predict(A, q + dq)[0] - kr.predict(A, q - dq)[0]) / (2 * h)
        assert np.abs(J[..., i] - Jn).max() < 1e-5 * max(1.0, np.abs(Jn).max())
    const = motion_sign(CAM_MOUNT, FEAT_MOUNT, C, M) == 0  # fixed camera on a world point, hand camera on the hand
    assert const.any() and np.abs(J[:, const]).max() == 0.0
    T = kr.fk(A, q)
    _, Jp, _ = kr.pose_pixel_jacobian(A, T)
    for i in range(6):
        d = np.zeros((len(q), 6))
        d[:, i] = h
        Jn = (kr.pixels(A, kr.pose_retract(T, d))[0] - kr.pixels(A, kr.pose_retract(T, -d))[0]) / (2 * h)
        assert np.abs(Jp[..., i] - Jn).max() < 1e-5 * max(1.0, np.abs(Jn).max())
    # the residual's Jacobian through joint twists is the same derivative
    ev = kr.PixelResidual(A, np.zeros((len(q), C, M, 2)), np.ones((len(q), C, M)))
    _, cache = ev.residual(T)
    F = kr.frames_joint_major(A, q)
    Jr = ev.jacobian(cache, kr.joint_twist_columns(F)).reshape(J.shape)
    assert np.abs(Jr - J).max() < 1e-9


def test_torch_gradcheck_mounted_parameters(rig):
    """float64 gradient check of the mounted camera stage with respect to p_ee (ee and world rows) and the
    cameras' T_cam_ee / T_cam_world."""
    M_ = _model(rig)
    P = M_.params()
    q = torch.as_tensor(rig["q"][:2])

    def f(p_ee, T_cam):
        return predict(q, P.T_world_base, P.dh, p_ee, P.K, T_cam, dist=P.dist, camera_mount=CAM_MOUNT,
                       feature_mount=FEAT_MOUNT)[0]

    assert torch.autograd.gradcheck(f, (P.p_ee.clone().requires_grad_(), P.T_cam_world.clone().requires_grad_()))


def test_files_round_trip(rig, tmp_path):
    M_ = _model(rig)
    save_model(M_, tmp_path / "m.json")
    M2 = load_model(tmp_path / "m.json")
    assert (M2.camera_mount, M2.feature_mount) == (CAM_MOUNT, FEAT_MOUNT)
    assert np.abs(M2.predict_np(rig["q"]) - M_.predict_np(rig["q"])).max() == 0.0
    plain = DVSModel.from_arrays(rig["Tb"], rig["dh"], rig["p"], rig["K"], rig["Tc"])
    assert plain.gauge == GAUGE and not plain.mounted
    px = _reference_pixels(rig, rig["q"])
    ds = Dataset(rig["q"], px, camera_mount=CAM_MOUNT, feature_mount=FEAT_MOUNT)
    ds.save(tmp_path / "d.npz")
    back = load_dataset(tmp_path / "d.npz")
    assert (back.camera_mount, back.feature_mount, back.camera_mounts) == (CAM_MOUNT, FEAT_MOUNT, CAM_MOUNT)
    assert back.subset([0, 1]).feature_mount == FEAT_MOUNT
    np.savez(tmp_path / "bad.npz", joints=rig["q"], pixels=px, camera_mount=np.array("HW"))
    with pytest.raises(DVSError, match="camera_mount.*one letter per camera"):
        load_dataset(tmp_path / "bad.npz")
    np.savez(tmp_path / "bad2.npz", joints=rig["q"], pixels=px, feature_mount=np.arange(3))
    with pytest.raises(DVSError, match="feature_mount' must be a string"):
        load_dataset(tmp_path / "bad2.npz")


@pytest.mark.parametrize("dist", [False, True])
def test_full_model_jacobians_with_mounts_match_autodiff(rig, dist):
    """Every parameter group of the stage-c residual of a mounted rig (hand cameras, world features): the analytic
    blocks of ``core.jacobians.full_model_jacobians`` against forward-mode autodiff, float64."""
    from torch.func import jacfwd

    from durablevs.core.geometry import se3_exp
    from durablevs.core.jacobians import full_model_jacobians
    from durablevs.core.residuals import observation_tensors, pixel_residual

    P = _model(rig, dist).params()
    q = torch.as_tensor(rig["q"])
    uv, obs = observation_tensors(_reference_pixels(rig, rig["q"]) + 0.3)
    dh = P.dh + 0.01 * torch.as_tensor(np.random.default_rng(1).normal(size=P.dh.shape))
    mounts = dict(camera_mount=CAM_MOUNT, feature_mount=FEAT_MOUNT)
    J = full_model_jacobians(q, P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world, obs, dist=P.dist, **mounts)

    def r_of(Tb, d, p, K, Tc, dd=P.dist):
        uvp, front, depth = predict(q, Tb, d, p, K, Tc, dist=dd, **mounts)
        return pixel_residual(uvp, front, depth, uv, obs, K)

    args = (P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world)
    checks = {
        "dh": jacfwd(lambda x: r_of(args[0], x, *args[2:]))(dh),
        "p_ee": jacfwd(lambda x: r_of(*args[:2], x, *args[3:]))(P.p_ee),
        "K": jacfwd(lambda x: r_of(*args[:3], x, args[4]))(P.K),
        "T_cam_world": jacfwd(lambda d: r_of(*args[:4], se3_exp(d) @ P.T_cam_world))(torch.zeros(C, 6)),
        "T_world_base": jacfwd(lambda d: r_of(P.T_world_base @ se3_exp(d), *args[1:]))(torch.zeros(6)),
    }
    if dist:
        checks["dist"] = jacfwd(lambda x: r_of(*args, dd=x))(P.dist)
    for k, want in checks.items():
        assert want.abs().max() > 0 and torch.allclose(J[k], want, atol=1e-7, rtol=1e-6), k
