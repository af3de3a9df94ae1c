"""Pose from image (durablevs.inference.pose): the closed-form multi-camera pose, the single-query Gauss-Newton
against the damped solver, PnP fallbacks."""

import numpy as np
import pytest

from durablevs.core.kernels import ModelArrays, fk, prepare, so3_exp
from durablevs.inference.pose import PoseResult, dlt_start_ok, infer_pose, pose_dlt, pose_gauss_newton, refine_poses


def _pfi(*a, **k):
    """infer_pose as (T_world_ee, rms_px), checking the result type."""
    r = infer_pose(*a, **k)
    assert isinstance(r, PoseResult) and r.explained.shape == r.rms_px.shape
    return r.T_world_ee, r.rms_px


def test_single_query_pose_solver_matches_the_damped_one_and_falls_back(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 6, 21)
    uv[0, 0, :2] = np.nan  # don't-care features
    T = fk(A, q)
    T0 = T @ infer_perturbation()
    for t in range(len(q)):
        fast = pose_gauss_newton(A, uv[t], T0[t])
        assert fast is not None  # a plain Gauss-Newton suffices from here
        np.testing.assert_allclose(fast[0], T[t], atol=1e-8)
        assert fast[1] < 1e-6
        Tp, rp = _pfi(A, uv[t:t + 1], T0[t:t + 1])  # the public call takes this path ...
        np.testing.assert_allclose(Tp[0], fast[0], atol=1e-12)
        w = np.isfinite(uv[t:t + 1]).all(-1).astype(float)
        Tl, _, _ = refine_poses(A, np.nan_to_num(uv[t:t + 1]), w, T0[t:t + 1].copy())
        np.testing.assert_allclose(Tp[0], Tl[0], atol=1e-8)  # ... and agrees with the damped solver
    # noisy targets: same pose as the damped solver and the same residual definition (RMS point distance)
    noisy = uv + np.random.default_rng(3).normal(0.0, 0.4, uv.shape)
    w = np.isfinite(noisy).all(-1).astype(float)
    Tl, rl, _ = refine_poses(A, np.nan_to_num(noisy), w, T0.copy())
    for t in range(len(q)):
        Tp, rp = _pfi(A, noisy[t:t + 1], T0[t:t + 1])
        np.testing.assert_allclose(Tp[0], Tl[t], atol=1e-5)  # both stop within ~1e-6 of the optimum
        np.testing.assert_allclose(rp[0], rl[t], rtol=1e-6)
        assert 0.2 < rp[0] < 0.9  # ~ 0.4 sqrt(2) per point
    # a start that puts the features behind a camera: no plain iteration, the damped solver answers
    T_behind = T[1].copy()
    cam_centre = -A.T_cam_world[0, :3, :3].T @ A.T_cam_world[0, :3, 3]
    T_behind[:3, 3] = cam_centre - 0.2 * A.T_cam_world[0, 2, :3]  # 20 cm behind camera 0
    assert pose_gauss_newton(A, uv[1], T_behind) is None
    Tb, rb = _pfi(A, uv[1:2], T_behind)
    assert np.isfinite(rb).all()


def _project(A, T, p_ee):
    """Exact pixels (c, m, 2) of features p_ee (m, 3) at T_world_ee (4, 4) under the cameras of A."""
    X = T[:3, :3] @ p_ee.T + T[:3, 3:]
    h = (np.einsum("cij,jm->cmi", A.K_mat @ A.T_cam_world[:, :3, :3], X)
         + (A.K_mat @ A.T_cam_world[:, :3, 3:])[..., 0][:, None])
    return h[..., :2] / h[..., 2:]


def _dlt(A, uv):
    """The closed-form pose of one target uv (c, m, 2), NaN = unobserved: (T, sv, rms if exact) or None."""
    return pose_dlt(A, uv.reshape(-1))


@pytest.mark.parametrize("cams", [1, 2, 3])
@pytest.mark.parametrize("planar", [False, True])
def test_closed_form_pose_is_exact_on_exact_pixels_for_any_camera_count(synthetic_cells, cams, planar):
    cell = synthetic_cells["ur5"]
    A0 = prepare(cell.true_model())
    rng = np.random.default_rng(cams + 10 * planar)
    p_ee = A0.p_ee.copy()
    if planar:  # one marker plate: every corner in the plane z = 0.03 of the end-effector frame
        p_ee[:, 2] = 0.03
    Tcw = np.concatenate([A0.T_cam_world, A0.T_cam_world[:1]])[:cams]
    if cams == 3:  # a third camera: the first one moved 20 cm sideways
        Tcw[2, 0, 3] += 0.2
    A = ModelArrays(A0.T_world_base, A0.dh, p_ee, np.concatenate([A0.K, A0.K[:1]])[:cams], Tcw)
    assert A.dlt is not None and A.dlt.k == (2 if planar else 3)
    q = cell.sample_joints(4, rng, min_features=8)
    for T in fk(A, q):
        uv = _project(A, T, p_ee)
        uv[0, rng.choice(A.m, 2, replace=False)] = np.nan  # two features missed in camera 0
        w = np.isfinite(uv).all(-1)
        fit = _dlt(A, uv)
        if cams == 1:  # one camera: the scale of the fitted motion is free, PnP's case (the cold path's start)
            assert fit is None or (fit[2] is None and not dlt_start_ok(A, *fit[:2], w.sum(1).tolist()))
        else:
            np.testing.assert_allclose(fit[0], T, atol=1e-9)
            assert dlt_start_ok(A, *fit[:2], w.sum(1).tolist())
            assert fit[2] < 1e-6  # exact, and checked
            bumped = uv.copy()
            bumped[1, np.flatnonzero(w[1])[0]] += [0.01, -0.01]  # one feature 0.01 px off: no longer exact
            assert _dlt(A, bumped)[2] is None
            fast = pose_gauss_newton(A, uv, None)  # no start needed, and no iteration: the fit is exact
            np.testing.assert_allclose(fast[0], T, atol=1e-9)
            assert fast[1] < 1e-6
        Tc, rc = _pfi(A, uv[None])
        np.testing.assert_allclose(Tc[0], T, atol=1e-8)


def test_closed_form_pose_refuses_too_few_features_and_noisy_starts_converge(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 6, 23)
    T = fk(A, q)
    few = np.full_like(uv[0], np.nan)
    few[0, :7] = uv[0, 0, :7]  # 7 features: fewer than the 8 the 12 unknowns need (with redundancy)
    w = np.isfinite(few).all(-1)
    fit = _dlt(A, few)
    assert fit is None or (fit[2] is None and not dlt_start_ok(A, *fit[:2], w.sum(1).tolist()))
    fast = pose_gauss_newton(A, few, None)  # one camera sees them all: PnP there is the start
    np.testing.assert_allclose(fast[0], T[0], atol=1e-8)
    assert fast[1] < 1e-6
    none = np.full_like(few, np.nan)
    none[0, :3], none[1, :3] = uv[0, 0, :3], uv[0, 1, :3]  # 3 + 3 features: no closed form, no PnP
    assert pose_gauss_newton(A, none, None) is None  # (the caller's multi-start decides)
    fast = pose_gauss_newton(A, few, T[0] @ infer_perturbation())  # with a start: T0 is used
    np.testing.assert_allclose(fast[0], T[0], atol=1e-5)  # one camera, 7 features: stops within 1e-3 px
    assert fast[1] < 1e-3
    # noisy pixels: the closed-form pose (an algebraic fit of 12 affine unknowns to 12 features spanning 12 cm)
    # is near, not at, the optimum; Gauss-Newton takes it there
    noisy = uv + np.random.default_rng(4).normal(0.0, 0.4, uv.shape)
    w = np.isfinite(noisy).all(-1)
    for t in range(len(q)):
        T_dlt, sv, rms = _dlt(A, noisy[t])
        assert dlt_start_ok(A, T_dlt, sv, w[t].sum(1).tolist())
        assert rms is None  # noisy: never taken as the answer
        Tl, rl, _ = refine_poses(A, np.nan_to_num(noisy[t:t + 1]), w[t:t + 1].astype(float), T[t:t + 1].copy())
        assert 1e-7 < np.abs(T_dlt - Tl[0]).max() < 0.15  # a start a few degrees and millimetres away
        fast = pose_gauss_newton(A, noisy[t], None)
        np.testing.assert_allclose(fast[0], Tl[0], atol=1e-5)
        np.testing.assert_allclose(fast[1], rl[0], rtol=1e-6)


def test_closed_form_exact_check_refuses_features_behind_a_camera(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A0 = prepare(cell.true_model())
    q, _ = targets(cell, 1, 5)
    T = fk(A0, q)[0]
    Tcw = A0.T_cam_world.copy()
    Tcw[0] = np.diag([-1.0, 1.0, -1.0, 1.0]) @ Tcw[0]  # camera 0 turned half round: the arm is behind it
    A = ModelArrays(A0.T_world_base, A0.dh, A0.p_ee, A0.K, Tcw)
    for model in (A0, A):
        uv = _project(model, T, model.p_ee)  # the pinhole formula, also for points behind the camera
        T_dlt, _, rms = _dlt(model, uv)
        np.testing.assert_allclose(T_dlt, T, atol=1e-9)  # the algebraic fit is exact either way
        if model is A0:
            assert rms < 1e-9
        else:  # the pixels match, but no camera sees what is behind it
            assert rms is None


def infer_perturbation():
    E = np.eye(4)
    E[:3, :3] = so3_exp(np.array([0.05, -0.03, 0.04]))
    E[:3, 3] = [0.01, -0.02, 0.015]
    return E


def test_pose_result_says_whether_it_explains_the_target(targets, synthetic_cells):
    cell = synthetic_cells["ur5"]
    A = prepare(cell.true_model())
    q, uv = targets(cell, 3, 31)
    uv[2] = np.nan  # nothing observed
    r = infer_pose(A, uv)
    assert r.explained.tolist() == [True, True, False] and r.tolerance_px == 1.0
    assert "1 of 3 targets not explained" in r.reason and np.isnan(r.rms_px[2])
    assert r.T_world_ee.shape == (3, 4, 4) and r.iterations.shape == (3,)
    strict = infer_pose(A, uv[:1] + 0.5, tol_px=1e-3)  # a half-pixel offset: explained by 1 px, not by 1e-3
    assert not strict.explained[0] and "residual above" in strict.reason
    A.noise_sigma_px = 0.2
    assert infer_pose(A, uv[:1]).tolerance_px == pytest.approx(0.6)
    A.noise_sigma_px = None
