"""Learning rigs with hand cameras and world-fixed features (issue 20): the mounted Jacobians against autodiff,
the hand-eye solver and the planar start on known answers, learning a zoo_hand cell, a mixed rig, and
``dvs learn`` refusing a shuffled hand dataset."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torch.func import jacfwd

from durablevs.cli.main import main as dvs_main
from durablevs.core.geometry import se3_exp
from durablevs.core.jacobians import full_model_jacobians
from durablevs.core.metrics import error_stats
from durablevs.core.model import predict
from durablevs.core.residuals import pixel_residual
from durablevs.experiments.hand_eval import hand_eye_error
from durablevs.io.model_file import load_model
from durablevs.learning.board_start import initialise_planar
from durablevs.learning.learn import learn
from durablevs.learning.mounted import Mounts, hand_eye, place_features
from durablevs.sim.zoo import shuffled
from durablevs.sim.zoo_hand import make_hand_cell


def _random_T(rng, scale=0.3):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, 3)).as_matrix()
    T[:3, 3] = rng.normal(0, scale, 3)
    return T


@pytest.mark.parametrize("cm,fm", [("HWH", "WWWWEEEE"), ("H", "WWWWWWWW"), ("WH", "EEEEWWWW")])
def test_mounted_jacobians_match_autodiff(cm, fm):
    rng = np.random.default_rng(1)
    T, n, m, c = 5, 5, 8, len(cm)
    f64 = torch.float64
    q = torch.as_tensor(rng.normal(size=(T, n)))
    dh = torch.as_tensor(rng.normal(0, 0.3, (n, 4)))
    Tb = torch.as_tensor(_random_T(rng))
    p = torch.as_tensor(rng.normal(0, 0.2, (m, 3)))
    K = torch.tensor([[500.0, 510.0, 320.0, 240.0]] * c, dtype=f64)
    Tc = torch.eye(4, dtype=f64).repeat(c, 1, 1)
    Tc[:, 2, 3] = 3.0
    dist = torch.as_tensor(rng.normal(0, 0.01, (c, 8)))
    obs = torch.ones(T, c, m, dtype=f64)
    uv0 = torch.zeros(T, c, m, 2, dtype=f64)

    def res(Tb_, dh_, p_, K_, Tc_, d_):
        return pixel_residual(*predict(q, Tb_, dh_, p_, K_, Tc_, None, d_, cm, fm), uv0, obs, K_)

    J = full_model_jacobians(q, Tb, dh, p, K, Tc, obs, None, dist, cm, fm)
    z6 = torch.zeros(6, dtype=f64)
    auto = {
        "T_world_base": jacfwd(lambda d: res(Tb @ se3_exp(d), dh, p, K, Tc, dist))(z6),
        "dh": jacfwd(lambda x: res(Tb, x, p, K, Tc, dist))(dh),
        "p_ee": jacfwd(lambda x: res(Tb, dh, x, K, Tc, dist))(p),
        "K": jacfwd(lambda x: res(Tb, dh, p, x, Tc, dist))(K),
        "T_cam_world": jacfwd(lambda d: res(Tb, dh, p, K, se3_exp(d) @ Tc, dist))(torch.zeros(c, 6, dtype=f64)),
        "dist": jacfwd(lambda x: res(Tb, dh, p, K, Tc, x))(dist),
    }
    for k, Ja in auto.items():
        assert torch.allclose(J[k], Ja, atol=1e-8, rtol=1e-7), k
    assert float(J["dh"].abs().max()) > 1.0  # the check is not vacuous


def test_hand_eye_known_answer():
    rng = np.random.default_rng(2)
    X, Y, lam = _random_T(rng, 0.1), _random_T(rng, 1.0), 0.37
    E = np.stack([_random_T(rng, 0.5) for _ in range(12)])
    # T_cam_board with its translation in units 1 / lam: E X = Y S inv(C) S^-1
    C = np.linalg.inv(np.linalg.inv(Y) @ E @ X)
    C[:, :3, 3] /= lam
    X2, Y2, lam2 = hand_eye(E, C, np.ones(12, bool))
    assert np.allclose(X2, X, atol=1e-8) and np.allclose(Y2, Y, atol=1e-8) and abs(lam2 - lam) < 1e-9


def test_planar_start_recovers_the_board_up_to_scale():
    cell = make_hand_cell("ur5", 3, "hand")
    ds = cell.dataset(20, 5, 0.0)  # noise-free pixels
    init = initialise_planar(ds.pixels, cell.K_true)  # the true intrinsics: an exact answer
    assert init.sample_ok.all() and init.feature_ok.all()
    X, Xt = init.p_ee, cell.p_world
    d, dt = np.linalg.norm(X[:, None] - X[None], axis=-1), np.linalg.norm(Xt[:, None] - Xt[None], axis=-1)
    s = np.median(dt[dt > 0] / d[dt > 0])
    assert np.abs(s * d - dt).max() < 1e-6 * dt.max()  # the board's shape


@pytest.fixture(scope="module")
def hand_fit():
    cell = make_hand_cell("iiwa7", 1, "hand")
    tr, te = cell.dataset(30, 1001, 0.4), cell.dataset(60, 2001, 0.4)
    return cell, tr, te, learn(tr, seed=1)


def test_learn_hand_cell_known_answer(hand_fit):
    cell, tr, te, res = hand_fit
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    ratio = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] / floor
    assert ratio < 1.1
    assert res.fit.explains and res.model.camera_mount == "H" and res.model.feature_mount == "W" * cell.m
    assert res.model.meta["mounts"]["hand_start"]["name"] == "planar board"
    assert res.model.meta["distortion"]["models"] == ["none"] and res.model.meta["outliers"]["excluded"] == 0
    # the gauge: world = base, the world features' centroid at distance 1
    P = res.model.params()
    assert torch.allclose(P.T_world_base, torch.eye(4, dtype=torch.float64))
    assert abs(float(P.p_ee.mean(0).norm()) - 1.0) < 1e-6
    # hand-eye: the camera's motion between samples (T_ee_cam through the kinematics) matches the truth
    he = hand_eye_error(res.model, cell, te.joints)
    assert he["rotation_deg"] < 0.1 and he["translation_rel"] < 0.01


def test_mixed_rig_smoke():
    cell = make_hand_cell("ur5", 2, "mixed")
    tr, te = cell.dataset(30, 1002, 0.4), cell.dataset(40, 2002, 0.4)
    res = learn(tr, seed=2, distortion="none")
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    assert error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] / floor < 1.2
    assert "hand_eye" in res.model.meta["mounts"] and res.model.camera_mount == "HW"


def test_dvs_learn_writes_a_hand_model_and_refuses_shuffled(hand_fit, tmp_path):
    cell, tr, te, _ = hand_fit
    tr.save(str(tmp_path / "h.npz"))
    sh = shuffled(tr, 0)
    assert sh.camera_mount == "H" and sh.feature_mount == tr.feature_mount  # the mounted learner refuses it
    sh.save(str(tmp_path / "s.npz"))
    assert dvs_main(["learn", str(tmp_path / "h.npz"), "--out", str(tmp_path / "h.json")]) == 0
    model = load_model(str(tmp_path / "h.json"))
    assert model.camera_mount == "H" and model.feature_mount == "W" * cell.m
    # --keep-outliers: one fit (the outlier rounds only make a hopeless fit slower to refuse)
    assert dvs_main(["learn", str(tmp_path / "s.npz"), "--out", str(tmp_path / "s.json"), "--keep-outliers",
                     "--distortion", "none"]) == 3
    assert not (tmp_path / "s.json").exists()


def test_place_features_triangulates_world_markers_of_fixed_cameras():
    """A world feature seen by two fixed cameras lands where it is; seen by one (a constant pixel), on its ray."""
    rng = np.random.default_rng(4)
    T, n = 6, 3
    q, dh = rng.normal(size=(T, n)), rng.normal(0, 0.3, (n, 4))
    K = np.array([[600.0, 600.0, 320.0, 240.0]] * 2)
    Tc = np.stack([_random_T(rng, 0.1) for _ in range(2)])
    Tc[:, 2, 3] += 3.0
    p_true = rng.normal(0, 0.3, (2, 3))
    mounts = Mounts(np.array([False, False]), np.array([True, True]))
    Y = np.einsum("kij,mj->kmi", Tc[:, :3, :3], p_true) + Tc[:, None, :3, 3]
    uv = Y[..., :2] / Y[..., 2:] * K[:, None, :2] + K[:, None, 2:]  # (c, m, 2)
    px = np.broadcast_to(uv, (T, 2, 2, 2)).copy()
    px[:, 1, 1] = np.nan  # feature 1: camera 0 only
    out = place_features(q, dh, None, np.zeros((2, 3)), np.array([False, False]), K, Tc, mounts, px)
    assert np.allclose(out[0], p_true[0], atol=1e-9)
    Y1 = Tc[0, :3, :3] @ out[1] + Tc[0, :3, 3]
    assert np.allclose(Y1[:2] / Y1[2] * K[0, :2] + K[0, 2:], uv[0, 1], atol=1e-6)
