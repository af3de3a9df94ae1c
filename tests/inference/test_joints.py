"""Joints from pose and from image (durablevs.inference.joints): recovery of known answers with the true model,
joint limits, redundancy, the numpy fast path against the generic torch paths, input errors."""

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.core.kernels import fk, image_jacobian, prepare, so3_exp
from durablevs.inference import joints as joints_mod
from durablevs.inference.joints import JointsResult, infer_joints, infer_joints_from_pose, wrap_near
from durablevs.inference.pose import infer_pose


def _jfi(*a, **k):
    """infer_joints as (q, rms_px), checking the result type."""
    r = infer_joints(*a, **k)
    assert isinstance(r, JointsResult) and r.rms_points is None and r.explained.shape == r.rms_px.shape
    return r.q, r.rms_px


def _jfp(*a, **k):
    """infer_joints_from_pose as (q, rms_points), checking the result type."""
    r = infer_joints_from_pose(*a, **k)
    assert isinstance(r, JointsResult) and r.rms_px is None
    return r.q, r.rms_points


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_joints_from_image_warm_recovers_the_true_joints(targets, synthetic_cells, robot):
    cell = synthetic_cells[robot]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 8, 3)
    guess = q + np.random.default_rng(0).normal(0, 0.05, q.shape)
    qh, res = _jfi(A, uv, guess, limits=cell.robot.limits)
    assert res.max() < 1e-3
    np.testing.assert_allclose(cell.render(qh), uv, atol=1e-3, equal_nan=True)
    if robot == "ur5":  # 6 joints: the pixels fix the joints
        np.testing.assert_allclose(qh, q, atol=1e-5)


def test_joints_from_image_cold_recovers_the_pixels_within_limits(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 6, 4)
    lim = cell.robot.limits
    qh, res = _jfi(A, uv, limits=lim, n_starts=12)
    assert res.max() < 1e-3
    assert (qh >= lim[:, 0]).all() and (qh <= lim[:, 1]).all()
    qp, resp = _jfi(A, uv, limits=lim, n_starts=12, prefer=cell.robot.home)
    np.testing.assert_allclose(qp, q, atol=1e-4)  # the branch nearest home is the one the targets came from


def test_nan_pixels_and_subsets_of_cameras_and_features(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 4, 5)
    guess = q + 0.03
    part = uv.copy()
    part[:, 1] = np.nan  # camera 1 sees nothing
    part[:, 0, ::2] = np.nan  # and camera 0 only every other feature
    qh, res = _jfi(A, part, guess)
    np.testing.assert_allclose(qh, q, atol=1e-5)
    # the same features as an explicit subset
    feats = np.arange(1, A.m, 2)
    qs, _ = _jfi(A, uv[:, [0]][:, :, feats], guess, cameras=[0], features=feats)
    np.testing.assert_allclose(qs, qh, atol=1e-8)
    # a target with nothing observed: residual NaN, the guess is returned unchanged
    empty = np.full_like(uv[:1], np.nan)
    qe, re = _jfi(A, empty, guess[:1])
    assert np.isnan(re[0]) and np.allclose(qe, guess[:1])


def test_joint_limits_are_never_exceeded(targets, synthetic_cells, monkeypatch):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 6, 6)
    lim = np.stack([q.mean(0) - 0.05, q.mean(0) + 0.05], 1)  # the targets are mostly outside this box
    T = fk(A, q)
    seen = []
    orig = joints_mod.frames_joint_major

    def spy(A_, x):
        seen.append(x.copy())
        return orig(A_, x)

    monkeypatch.setattr(joints_mod, "frames_joint_major", spy)
    qw, _ = _jfi(A, uv, q + 0.2, limits=lim)
    qc, _ = _jfi(A, uv, limits=lim, n_starts=4)
    qp, _ = _jfp(A, T, q + 0.2, limits=lim)
    monkeypatch.undo()
    for x in seen + [qw, qc, qp]:  # every iterate, not only the answers
        assert (x >= lim[:, 0] - 1e-12).all() and (x <= lim[:, 1] + 1e-12).all()
    assert np.isclose(qw, lim[:, 0]).any() or np.isclose(qw, lim[:, 1]).any()  # some limit is active


def test_redundant_arm_returns_the_solution_nearest_the_guess(targets, synthetic_cells):
    cell = synthetic_cells["iiwa7"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 4, 7)
    _, J, _ = image_jacobian(A, q)
    rng = np.random.default_rng(1)
    for k in range(len(q)):
        Jk = J[k].reshape(-1, A.n)
        null = np.linalg.svd(Jk)[2][-1]  # the self-motion direction (7 joints, 6 constraints)
        q0 = q[k] + 0.1 * null + rng.normal(0, 0.01, A.n)
        qh, res = _jfi(A, uv[k:k + 1], q0[None])
        assert res[0] < 1e-3
        # the answer moved along the self-motion with the guess, not back to where the target was made
        assert np.linalg.norm(qh[0] - q0) < 0.5 * np.linalg.norm(q[k] - q0)


def test_fast_path_agrees_with_the_torch_paths(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 2, 8)
    uv = uv + np.random.default_rng(0).normal(0, 0.3, uv.shape)  # a nonzero-residual problem
    guess = q + np.random.default_rng(1).normal(0, 0.05, q.shape)
    qn, rn = _jfi(A, uv, guess)
    qt, rt = _jfi(A, uv, guess, method="torch")
    np.testing.assert_allclose(qn, qt, atol=1e-6)
    np.testing.assert_allclose(rn, rt, rtol=1e-6)
    ql, rl = _jfi(A, uv[:1], guess[:1], method="lbfgs")
    np.testing.assert_allclose(ql, qn[:1], atol=1e-4)


def test_pose_from_image_and_joints_from_pose(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 5, 9)
    T = fk(A, q)
    cold = infer_pose(A, uv)  # cold: PnP / triangulation starts
    Tc, rc = cold.T_world_ee, cold.rms_px
    np.testing.assert_allclose(Tc, T, atol=1e-6)
    assert rc.max() < 1e-6
    Tw = infer_pose(A, uv, T @ infer_perturbation()).T_world_ee
    np.testing.assert_allclose(Tw, T, atol=1e-6)
    qw, rw = _jfp(A, T, q + 0.05)
    np.testing.assert_allclose(qw, q, atol=1e-6)
    qc, r = _jfp(A, T, limits=cell.robot.limits)
    assert r.max() < 1e-8
    np.testing.assert_allclose(fk(A, qc), T, atol=1e-7)


def infer_perturbation():
    E = np.eye(4)
    E[:3, :3] = so3_exp(np.array([0.05, -0.03, 0.04]))
    E[:3, 3] = [0.01, -0.02, 0.015]
    return E


def test_wrap_near_keeps_pixels():
    q = np.array([[3.0, -3.0, 6.0]])
    ref = np.zeros(3)
    w = wrap_near(q, ref)
    assert np.allclose(np.cos(w), np.cos(q)) and np.allclose(np.sin(w), np.sin(q))
    assert (np.abs(w) <= np.pi).all()
    lim = np.array([[-7.0, 7.0]] * 3)
    assert np.allclose(wrap_near(q, np.full(3, 6.0), lim[:, 0], lim[:, 1])[0, 0], 3.0)  # 3 + 2 pi > 7


def test_bad_input_raises_one_line_errors(synthetic_cells):
    A = prepare(synthetic_cells["ur5"].true_model())
    uv = np.zeros((2, A.c, A.m, 2))
    with pytest.raises(DVSError, match=r"shape \(T, 2, 12, 2\)"):
        _jfi(A, np.zeros((2, 3, A.m, 2)))
    with pytest.raises(DVSError, match="starting joints"):
        _jfi(A, uv, np.zeros((3, A.n)))
    with pytest.raises(DVSError, match="limits"):
        _jfi(A, uv, np.zeros((2, A.n)), limits=np.zeros((A.n, 3)))
    with pytest.raises(DVSError, match="method"):
        _jfi(A, uv, np.zeros((2, A.n)), method="newton")
    with pytest.raises(DVSError, match="camera indices"):
        _jfi(A, uv[:, :1], cameras=[5])
    with pytest.raises(DVSError, match="durablevs model"):
        prepare(object())


def test_huber_inference_resists_an_outlier(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 3, 11)
    bad = uv.copy()
    for t in range(3):
        i, j = np.argwhere(np.isfinite(bad[t]).all(-1))[0]
        bad[t, i, j] += 40.0  # a detector glitch
    q_l2, _ = _jfi(A, bad, q + 0.03)
    q_hu, _ = _jfi(A, bad, q + 0.03, robust=2.0)
    assert np.abs(q_hu - q).max() < 0.2 * np.abs(q_l2 - q).max()


def test_joints_results_say_whether_they_explain_the_target(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 3, 32)
    uv[1] = np.nan
    r = infer_joints(A, uv, q + 0.02)
    assert r.explained.tolist() == [True, False, True] and "1 of 3" in r.reason and r.seconds > 0
    assert r.residual is r.rms_px and r.iterations.shape == (3,)
    rp = infer_joints_from_pose(A, fk(A, q), q + 0.02)
    assert rp.explained.all() and rp.reason == "" and rp.residual is rp.rms_points
    far = fk(A, q[:1]).copy()
    far[0, :3, 3] += 100.0  # out of reach
    assert not infer_joints_from_pose(A, far, q[:1]).explained[0]
