import logging

import numpy as np
import pytest
import torch

from durablevs.core.errors import DVSError
from durablevs.core.geometry import kabsch, np_inv, np_T
from durablevs.core.metrics import error_stats
from durablevs.learning.learn import learn
from durablevs.learning.sfm import initialise_by_sfm, mirror, register_view, sfm_one_camera
from durablevs.learning.triangulation_start import initialise_by_triangulation
from durablevs.sim.synthetic import make_synthetic_cell


def _rot_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))


def _true_T_cam_ee(cell, q, k=0):
    T_world_ee = cell.true_model().kinematics(torch.as_tensor(q)).detach().numpy()
    return np.einsum("ij,tjk->tik", cell.T_cam_world[k], T_world_ee)


@pytest.fixture(scope="module")
def one_camera():
    cell = make_synthetic_cell("ur5", 1, 1)  # incremental SfM lands on the depth-reversed twin first in this cell
    return cell, cell.dataset(40, 1001, 0.4)


def test_sfm_recovers_structure_and_poses_up_to_similarity(one_camera):
    cell, ds = one_camera
    r = sfm_one_camera(ds.pixels[:, 0], ds.intrinsics[0])
    fk = r.feature_ok
    assert fk.all()
    s, S = kabsch(r.p_obj[fk], cell.p_ee[fk], scale=True)
    R, t = S[:3, :3], S[:3, 3]
    assert np.linalg.norm(s * r.p_obj @ R.T + t - cell.p_ee, axis=1).max() < 0.004  # m, on a 13 cm structure
    # unambiguous poses agree with the truth once mapped by the same similarity
    S = np_T(R, t)
    Tt = _true_T_cam_ee(cell, ds.joints)
    ok = r.pose_ok
    assert ok.sum() >= 15
    for tt in np.flatnonzero(ok):
        Tp = r.T_cam_obj[tt].copy()
        Tp[:3, 3] *= s
        Tp = Tp @ np_inv(S)
        assert _rot_deg(Tp, Tt[tt]) < 6.0
        # depth trades with the nominal focal length (2 % off): a few % of the distance
        assert np.linalg.norm(Tp[:3, 3] - Tt[tt, :3, 3]) < 0.05 * np.linalg.norm(Tt[tt, :3, 3])
    # ambiguous views are exactly views that see one marker (one plane) of the structure
    one_marker = ds.observed[:, 0].sum(1) == 4
    assert not (r.ambiguous & ~one_marker).any()
    assert r.rms_px < 0.6


def test_mirror_twin_is_an_affine_invariant():
    """Under orthographic projection the twin has exactly the same image: the reason it must be tested."""
    rng = np.random.default_rng(0)
    F = rng.normal(0, 0.05, (12, 3))
    from durablevs.core.geometry import matrix_from_rotvec

    poses = np_T(matrix_from_rotvec(rng.normal(0, 0.5, (6, 3))), np.array([0, 0, 1.0]) + rng.normal(0, 0.05, (6, 3)))
    F2, P2 = mirror(F, poses)
    a = np.einsum("tij,mj->tmi", poses[:, :3, :3], F) + poses[:, None, :3, 3]
    b = np.einsum("tij,mj->tmi", P2[:, :3, :3], F2) + P2[:, None, :3, 3]
    assert np.allclose(a[..., :2], b[..., :2]) and not np.allclose(a[..., 2], b[..., 2])
    assert np.allclose(np.linalg.det(P2[:, :3, :3]), 1.0)


def test_register_view_flags_the_planar_ambiguity():
    k4 = np.array([600.0, 600, 320, 240])
    sq = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]], float) * 0.02
    from durablevs.core.geometry import matrix_from_rotvec

    T = np_T(matrix_from_rotvec(np.array([0.9, 0.2, 0.0])), np.array([0.05, -0.02, 1.2]))
    uv = (sq @ T[:3, :3].T + T[:3, 3])
    uv = uv[:, :2] / uv[:, 2:] * k4[:2] + k4[2:]
    _, amb, e = register_view(sq, uv + np.random.default_rng(1).normal(0, 0.3, uv.shape), k4)
    assert amb and e < 1.0
    # a second, tilted marker makes the same view unambiguous
    sq2 = sq @ matrix_from_rotvec(np.array([0, 1.0, 0])).T + np.array([0.08, 0, 0.02])
    X = np.concatenate([sq, sq2])
    uv2 = X @ T[:3, :3].T + T[:3, 3]
    uv2 = uv2[:, :2] / uv2[:, 2:] * k4[:2] + k4[2:]
    T2, amb2, _ = register_view(X, uv2, k4)
    assert not amb2 and _rot_deg(T2, T) < 0.1


def test_one_camera_learning_reaches_the_floor(one_camera, caplog):
    cell, ds = one_camera
    with caplog.at_level(logging.INFO, logger="durablevs"):
        res = learn(ds)
    assert any("structure from motion" in r.getMessage() for r in caplog.records)
    te = cell.dataset(60, 7, 0.4)
    floor = error_stats(cell.true_model().predict_np(te.joints), te.pixels)["mean"]
    assert error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] / floor < 1.12


def test_two_cameras_that_never_see_a_feature_together():
    cell = make_synthetic_cell("xarm6", 2, 2)
    ds = cell.dataset(50, 3, 0.3)
    px = ds.pixels.copy()
    both = np.isfinite(px).all(-1).all(1)  # (T, m): seen by both cameras at the same sample
    even = (np.arange(len(px)) % 2 == 0)[:, None]
    px[:, 1][both & even] = np.nan  # one of the two loses each such observation: nothing to triangulate
    px[:, 0][both & ~even] = np.nan
    with pytest.raises(DVSError):
        initialise_by_triangulation(px, ds.intrinsics)
    init = initialise_by_sfm(px, ds.intrinsics)
    assert init.camera_ok.all(), init.log
    ref = init.ref_camera
    other = 1 - ref
    T_rel = init.T_cam_world[other] @ np_inv(init.T_cam_world[ref])
    T_rel_true = cell.T_cam_world[other] @ np_inv(cell.T_cam_world[ref])
    assert _rot_deg(T_rel, T_rel_true) < 3.0
    d, dt = T_rel[:3, 3], T_rel_true[:3, 3]  # the baseline, up to scale
    assert np.degrees(np.arccos(d @ dt / np.linalg.norm(d) / np.linalg.norm(dt))) < 5.0


def test_no_initial_pair_is_a_clear_error():
    cell = make_synthetic_cell("ur5", 1, 0)
    ds = cell.dataset(20, 0, 0.4)
    px = ds.pixels.copy()
    px[:, :, 4:] = np.nan  # one marker only: at most 4 shared features per pair
    with pytest.raises(DVSError, match="share"):
        initialise_by_sfm(px, ds.intrinsics)
