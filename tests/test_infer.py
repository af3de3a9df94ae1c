"""Inference: analytic Jacobians against central differences, recovery of known answers with the true model,
joint limits, redundancy, the numpy fast path against the generic torch paths, input errors."""

import numpy as np
import pytest
import torch

from durablevs.inference import infer
from durablevs.core.errors import DVSError
from durablevs.core.model import fk
from durablevs.sim.synthetic import make_cell


@pytest.fixture(scope="module")
def cells():
    return {r: make_cell(r, 2, 0) for r in ("ur5", "iiwa7")}


def _targets(cell, T, seed):
    q = cell.sample_joints(T, np.random.default_rng(seed), min_features=8)
    return q, cell.render(q)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_kernels_match_the_torch_model(cells, robot):
    cell = cells[robot]
    model = cell.true_model()
    A = infer.prepare(model)
    q = cell.sample_joints(5, np.random.default_rng(0))
    P = model.params()
    T_ref = fk(torch.as_tensor(q), P.T_world_base, P.dh).numpy()
    np.testing.assert_allclose(infer.fk_np(A, q), T_ref, atol=1e-12)
    uv, _, front = infer.image_jacobian_np(A, q)
    ref = model.predict_np(q)
    np.testing.assert_allclose(uv[front], ref[front], atol=1e-9)
    # batched equals looped
    for k in range(len(q)):
        np.testing.assert_allclose(infer.image_jacobian_np(A, q[k:k + 1])[1][0], infer.image_jacobian_np(A, q)[1][k],
                                   atol=1e-12)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_analytic_jacobians_against_central_differences(cells, robot):
    A = infer.prepare(cells[robot].true_model())
    q = cells[robot].sample_joints(3, np.random.default_rng(1))
    h = 1e-6
    _, J, _ = infer.image_jacobian_np(A, q)
    p, Jp = infer.points_and_jacobian_np(A, q)
    T, Jg = infer.geometric_jacobian_np(A, q)
    for i in range(A.n):
        d = np.zeros(A.n)
        d[i] = h
        num = (infer.image_jacobian_np(A, q + d)[0] - infer.image_jacobian_np(A, q - d)[0]) / (2 * h)
        np.testing.assert_allclose(J[..., i], num, atol=2e-6 * np.abs(J).max())
        nump = (infer.points_and_jacobian_np(A, q + d)[0] - infer.points_and_jacobian_np(A, q - d)[0]) / (2 * h)
        np.testing.assert_allclose(Jp[..., i], nump, atol=1e-8)
        Tp, Tm = infer.fk_np(A, q + d), infer.fk_np(A, q - d)
        np.testing.assert_allclose(Jg[:, :3, i], (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h), atol=1e-8)
        W = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h) @ np.swapaxes(T[:, :3, :3], -1, -2)  # [omega]x
        np.testing.assert_allclose(Jg[:, 3:, i], np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-8)


def test_pose_jacobian_against_central_differences_on_the_manifold(cells):
    A = infer.prepare(cells["ur5"].true_model())
    q, uv = _targets(cells["ur5"], 2, 2)
    T0 = infer.fk_np(A, q)
    w = np.ones(uv.shape[:-1])
    ev = infer._Img(A, np.zeros_like(uv), w)
    r0, cache = ev.res(T0)
    J = ev.jac(cache, infer.pose_twists_np(T0).reshape(2, 6, 12).transpose(0, 2, 1))
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h

        def moved(s):
            E = np.eye(4)
            E[:3, :3] = infer.so3_exp_np(s * d[3:])
            E[:3, 3] = s * d[:3]
            return ev.res(T0 @ E)[0]

        np.testing.assert_allclose(J[..., k], (moved(1) - moved(-1)) / (2 * h), atol=2e-6 * np.abs(J).max())


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_joints_from_image_warm_recovers_the_true_joints(cells, robot):
    cell = cells[robot]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 8, 3)
    guess = q + np.random.default_rng(0).normal(0, 0.05, q.shape)
    qh, res = infer.joints_from_image(A, uv, guess, limits=cell.robot.limits)
    assert res.max() < 1e-3
    np.testing.assert_allclose(cell.render(qh), uv, atol=1e-3, equal_nan=True)
    if robot == "ur5":  # 6 joints: the pixels fix the joints
        np.testing.assert_allclose(qh, q, atol=1e-5)


def test_joints_from_image_cold_recovers_the_pixels_within_limits(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 6, 4)
    lim = cell.robot.limits
    qh, res = infer.joints_from_image(A, uv, limits=lim, n_starts=12)
    assert res.max() < 1e-3
    assert (qh >= lim[:, 0]).all() and (qh <= lim[:, 1]).all()
    qp, resp = infer.joints_from_image(A, uv, limits=lim, n_starts=12, prefer=cell.robot.home)
    np.testing.assert_allclose(qp, q, atol=1e-4)  # the branch nearest home is the one the targets came from


def test_nan_pixels_and_subsets_of_cameras_and_features(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 4, 5)
    guess = q + 0.03
    part = uv.copy()
    part[:, 1] = np.nan  # camera 1 sees nothing
    part[:, 0, ::2] = np.nan  # and camera 0 only every other feature
    qh, res = infer.joints_from_image(A, part, guess)
    np.testing.assert_allclose(qh, q, atol=1e-5)
    # the same features as an explicit subset
    feats = np.arange(1, A.m, 2)
    qs, _ = infer.joints_from_image(A, uv[:, [0]][:, :, feats], guess, cameras=[0], features=feats)
    np.testing.assert_allclose(qs, qh, atol=1e-8)
    # a target with nothing observed: residual NaN, the guess is returned unchanged
    empty = np.full_like(uv[:1], np.nan)
    qe, re = infer.joints_from_image(A, empty, guess[:1])
    assert np.isnan(re[0]) and np.allclose(qe, guess[:1])


def test_joint_limits_are_never_exceeded(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 6, 6)
    lim = np.stack([q.mean(0) - 0.05, q.mean(0) + 0.05], 1)  # the targets are mostly outside this box
    T = infer.fk_np(A, q)
    seen = []
    orig = infer._frames

    def spy(A_, x):
        seen.append(x.copy())
        return orig(A_, x)

    infer._frames = spy
    try:
        qw, _ = infer.joints_from_image(A, uv, q + 0.2, limits=lim)
        qc, _ = infer.joints_from_image(A, uv, limits=lim, n_starts=4)
        qp, _ = infer.joints_from_pose(A, T, q + 0.2, limits=lim)
    finally:
        infer._frames = orig
    for x in seen + [qw, qc, qp]:  # every iterate, not only the answers
        assert (x >= lim[:, 0] - 1e-12).all() and (x <= lim[:, 1] + 1e-12).all()
    assert np.isclose(qw, lim[:, 0]).any() or np.isclose(qw, lim[:, 1]).any()  # some limit is active


def test_redundant_arm_returns_the_solution_nearest_the_guess(cells):
    cell = cells["iiwa7"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 4, 7)
    _, J, _ = infer.image_jacobian_np(A, q)
    rng = np.random.default_rng(1)
    for k in range(len(q)):
        Jk = J[k].reshape(-1, A.n)
        null = np.linalg.svd(Jk)[2][-1]  # the self-motion direction (7 joints, 6 constraints)
        q0 = q[k] + 0.1 * null + rng.normal(0, 0.01, A.n)
        qh, res = infer.joints_from_image(A, uv[k:k + 1], q0[None])
        assert res[0] < 1e-3
        # the answer moved along the self-motion with the guess, not back to where the target was made
        assert np.linalg.norm(qh[0] - q0) < 0.5 * np.linalg.norm(q[k] - q0)


def test_fast_path_agrees_with_the_torch_paths(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 2, 8)
    uv = uv + np.random.default_rng(0).normal(0, 0.3, uv.shape)  # a nonzero-residual problem
    guess = q + np.random.default_rng(1).normal(0, 0.05, q.shape)
    qn, rn = infer.joints_from_image(A, uv, guess)
    qt, rt = infer.joints_from_image(A, uv, guess, method="torch")
    np.testing.assert_allclose(qn, qt, atol=1e-6)
    np.testing.assert_allclose(rn, rt, rtol=1e-6)
    ql, rl = infer.joints_from_image(A, uv[:1], guess[:1], method="lbfgs")
    np.testing.assert_allclose(ql, qn[:1], atol=1e-4)


def test_pose_from_image_and_joints_from_pose(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 5, 9)
    T = infer.fk_np(A, q)
    Tc, rc = infer.pose_from_image(A, uv)  # cold: PnP / triangulation starts
    np.testing.assert_allclose(Tc, T, atol=1e-6)
    assert rc.max() < 1e-6
    Tw, _ = infer.pose_from_image(A, uv, T @ infer_perturbation())
    np.testing.assert_allclose(Tw, T, atol=1e-6)
    qw, rw = infer.joints_from_pose(A, T, q + 0.05)
    np.testing.assert_allclose(qw, q, atol=1e-6)
    qc, r = infer.joints_from_pose(A, T, limits=cell.robot.limits)
    assert r.max() < 1e-8
    np.testing.assert_allclose(infer.fk_np(A, qc), T, atol=1e-7)


def test_single_query_pose_solver_matches_the_damped_one_and_falls_back(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 6, 21)
    uv[0, 0, :2] = np.nan  # don't-care features
    T = infer.fk_np(A, q)
    T0 = T @ infer_perturbation()
    for t in range(len(q)):
        fast = infer._pose_gn1(A, uv[t], T0[t])
        assert fast is not None  # a plain Gauss-Newton suffices from here
        np.testing.assert_allclose(fast[0], T[t], atol=1e-8)
        assert fast[1] < 1e-6
        Tp, rp = infer.pose_from_image(A, uv[t:t + 1], T0[t:t + 1])  # the public call takes this path ...
        np.testing.assert_allclose(Tp[0], fast[0], atol=1e-12)
        w = np.isfinite(uv[t:t + 1]).all(-1).astype(float)
        Tl, _, _ = infer._pose_solve(A, np.nan_to_num(uv[t:t + 1]), w, T0[t:t + 1].copy())
        np.testing.assert_allclose(Tp[0], Tl[0], atol=1e-8)  # ... and agrees with the damped solver
    # noisy targets: same pose as the damped solver and the same residual definition (RMS point distance)
    noisy = uv + np.random.default_rng(3).normal(0.0, 0.4, uv.shape)
    w = np.isfinite(noisy).all(-1).astype(float)
    Tl, rl, _ = infer._pose_solve(A, np.nan_to_num(noisy), w, T0.copy())
    for t in range(len(q)):
        Tp, rp = infer.pose_from_image(A, noisy[t:t + 1], T0[t:t + 1])
        np.testing.assert_allclose(Tp[0], Tl[t], atol=1e-5)  # both stop within ~1e-6 of the optimum
        np.testing.assert_allclose(rp[0], rl[t], rtol=1e-6)
        assert 0.2 < rp[0] < 0.9  # ~ 0.4 sqrt(2) per point
    # a start that puts the features behind a camera: no plain iteration, the damped solver answers
    T_behind = T[1].copy()
    cam_centre = -A.T_cam_world[0, :3, :3].T @ A.T_cam_world[0, :3, 3]
    T_behind[:3, 3] = cam_centre - 0.2 * A.T_cam_world[0, 2, :3]  # 20 cm behind camera 0
    assert infer._pose_gn1(A, uv[1], T_behind) is None
    Tb, rb = infer.pose_from_image(A, uv[1:2], T_behind)
    assert np.isfinite(rb).all()


def _project(A, T, p_ee):
    """Exact pixels (c, m, 2) of features p_ee (m, 3) at T_world_ee (4, 4) under the cameras of A."""
    X = T[:3, :3] @ p_ee.T + T[:3, 3:]
    h = (np.einsum("cij,jm->cmi", A._Kmat @ A.T_cam_world[:, :3, :3], X)
         + (A._Kmat @ A.T_cam_world[:, :3, 3:])[..., 0][:, None])
    return h[..., :2] / h[..., 2:]


def _dlt(A, uv):
    """The closed-form pose of one target uv (c, m, 2), NaN = unobserved: (T, sv, rms if exact) or None."""
    return infer._pose_dlt(A, uv.reshape(-1))


@pytest.mark.parametrize("cams", [1, 2, 3])
@pytest.mark.parametrize("planar", [False, True])
def test_closed_form_pose_is_exact_on_exact_pixels_for_any_camera_count(cells, cams, planar):
    cell = cells["ur5"]
    A0 = infer.prepare(cell.true_model())
    rng = np.random.default_rng(cams + 10 * planar)
    p_ee = A0.p_ee.copy()
    if planar:  # one marker plate: every corner in the plane z = 0.03 of the end-effector frame
        p_ee[:, 2] = 0.03
    Tcw = np.concatenate([A0.T_cam_world, A0.T_cam_world[:1]])[:cams]
    if cams == 3:  # a third camera: the first one moved 20 cm sideways
        Tcw[2, 0, 3] += 0.2
    A = infer.ModelArrays(A0.T_world_base, A0.dh, p_ee, np.concatenate([A0.K, A0.K[:1]])[:cams], Tcw)
    assert A._dlt is not None and A._dlt.k == (2 if planar else 3)
    q = cell.sample_joints(4, rng, min_features=8)
    for T in infer.fk_np(A, q):
        uv = _project(A, T, p_ee)
        uv[0, rng.choice(A.m, 2, replace=False)] = np.nan  # two features missed in camera 0
        w = np.isfinite(uv).all(-1)
        fit = _dlt(A, uv)
        if cams == 1:  # one camera: the scale of the fitted motion is free, PnP's case (the cold path's start)
            assert fit is None or (fit[2] is None and not infer._dlt_start_ok(A, *fit[:2], w.sum(1).tolist()))
        else:
            np.testing.assert_allclose(fit[0], T, atol=1e-9)
            assert infer._dlt_start_ok(A, *fit[:2], w.sum(1).tolist())
            assert fit[2] < 1e-6  # exact, and checked
            bumped = uv.copy()
            bumped[1, np.flatnonzero(w[1])[0]] += [0.01, -0.01]  # one feature 0.01 px off: no longer exact
            assert _dlt(A, bumped)[2] is None
            fast = infer._pose_gn1(A, uv, None)  # no start needed, and no iteration: the fit is exact
            np.testing.assert_allclose(fast[0], T, atol=1e-9)
            assert fast[1] < 1e-6
        Tc, rc = infer.pose_from_image(A, uv[None])
        np.testing.assert_allclose(Tc[0], T, atol=1e-8)


def test_closed_form_pose_refuses_too_few_features_and_noisy_starts_converge(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 6, 23)
    T = infer.fk_np(A, q)
    few = np.full_like(uv[0], np.nan)
    few[0, :7] = uv[0, 0, :7]  # 7 features: fewer than the 8 the 12 unknowns need (with redundancy)
    w = np.isfinite(few).all(-1)
    fit = _dlt(A, few)
    assert fit is None or (fit[2] is None and not infer._dlt_start_ok(A, *fit[:2], w.sum(1).tolist()))
    fast = infer._pose_gn1(A, few, None)  # one camera sees them all: PnP there is the start
    np.testing.assert_allclose(fast[0], T[0], atol=1e-8)
    assert fast[1] < 1e-6
    none = np.full_like(few, np.nan)
    none[0, :3], none[1, :3] = uv[0, 0, :3], uv[0, 1, :3]  # 3 + 3 features: no closed form, no PnP
    assert infer._pose_gn1(A, none, None) is None  # (the caller's multi-start decides)
    fast = infer._pose_gn1(A, few, T[0] @ infer_perturbation())  # with a start: T0 is used
    np.testing.assert_allclose(fast[0], T[0], atol=1e-5)  # one camera, 7 features: stops within 1e-3 px
    assert fast[1] < 1e-3
    # noisy pixels: the closed-form pose (an algebraic fit of 12 affine unknowns to 12 features spanning 12 cm)
    # is near, not at, the optimum; Gauss-Newton takes it there
    noisy = uv + np.random.default_rng(4).normal(0.0, 0.4, uv.shape)
    w = np.isfinite(noisy).all(-1)
    for t in range(len(q)):
        T_dlt, sv, rms = _dlt(A, noisy[t])
        assert infer._dlt_start_ok(A, T_dlt, sv, w[t].sum(1).tolist())
        assert rms is None  # noisy: never taken as the answer
        Tl, rl, _ = infer._pose_solve(A, np.nan_to_num(noisy[t:t + 1]), w[t:t + 1].astype(float), T[t:t + 1].copy())
        assert 1e-7 < np.abs(T_dlt - Tl[0]).max() < 0.15  # a start a few degrees and millimetres away
        fast = infer._pose_gn1(A, noisy[t], None)
        np.testing.assert_allclose(fast[0], Tl[0], atol=1e-5)
        np.testing.assert_allclose(fast[1], rl[0], rtol=1e-6)


def test_closed_form_exact_check_refuses_features_behind_a_camera(cells):
    cell = cells["ur5"]
    A0 = infer.prepare(cell.true_model())
    q, _ = _targets(cell, 1, 5)
    T = infer.fk_np(A0, q)[0]
    Tcw = A0.T_cam_world.copy()
    Tcw[0] = np.diag([-1.0, 1.0, -1.0, 1.0]) @ Tcw[0]  # camera 0 turned half round: the arm is behind it
    A = infer.ModelArrays(A0.T_world_base, A0.dh, A0.p_ee, A0.K, Tcw)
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
    E[:3, :3] = infer.so3_exp_np(np.array([0.05, -0.03, 0.04]))
    E[:3, 3] = [0.01, -0.02, 0.015]
    return E


def test_wrap_near_keeps_pixels():
    q = np.array([[3.0, -3.0, 6.0]])
    ref = np.zeros(3)
    w = infer.wrap_near(q, ref)
    assert np.allclose(np.cos(w), np.cos(q)) and np.allclose(np.sin(w), np.sin(q))
    assert (np.abs(w) <= np.pi).all()
    lim = np.array([[-7.0, 7.0]] * 3)
    assert np.allclose(infer.wrap_near(q, np.full(3, 6.0), lim[:, 0], lim[:, 1])[0, 0], 3.0)  # 3 + 2 pi > 7


def test_bad_input_raises_one_line_errors(cells):
    A = infer.prepare(cells["ur5"].true_model())
    uv = np.zeros((2, A.c, A.m, 2))
    with pytest.raises(DVSError, match=r"shape \(T, 2, 12, 2\)"):
        infer.joints_from_image(A, np.zeros((2, 3, A.m, 2)))
    with pytest.raises(DVSError, match="starting joints"):
        infer.joints_from_image(A, uv, np.zeros((3, A.n)))
    with pytest.raises(DVSError, match="limits"):
        infer.joints_from_image(A, uv, np.zeros((2, A.n)), limits=np.zeros((A.n, 3)))
    with pytest.raises(DVSError, match="method"):
        infer.joints_from_image(A, uv, np.zeros((2, A.n)), method="newton")
    with pytest.raises(DVSError, match="camera indices"):
        infer.joints_from_image(A, uv[:, :1], cameras=[5])
    with pytest.raises(DVSError, match="durablevs model"):
        infer.prepare(object())


def test_benchmark_queries_reports_every_query(cells):
    cell = cells["ur5"]
    q = cell.sample_joints(4, np.random.default_rng(10), min_features=8)
    out = infer.benchmark_queries(cell.true_model(), repeats=4, joints=q, lbfgs_repeats=2, include_cold=False)
    for key in ("pose_from_image", "joints_from_pose", "joints_from_image", "joints_from_image_torch",
                "joints_from_image_lbfgs"):
        assert out[key]["median_ms"] > 0 and out[key]["repeats"] >= 2
    assert out["joints_from_image"]["residual_px_median"] < 1e-3
    assert out["speedup_vs_lbfgs"] > 1
    assert out["setup"]["n"] == 6


def test_huber_inference_resists_an_outlier(cells):
    cell = cells["ur5"]
    A = infer.prepare(cell.true_model())
    q, uv = _targets(cell, 3, 11)
    bad = uv.copy()
    for t in range(3):
        i, j = np.argwhere(np.isfinite(bad[t]).all(-1))[0]
        bad[t, i, j] += 40.0  # a detector glitch
    q_l2, _ = infer.joints_from_image(A, bad, q + 0.03)
    q_hu, _ = infer.joints_from_image(A, bad, q + 0.03, robust=2.0)
    assert np.abs(q_hu - q).max() < 0.2 * np.abs(q_l2 - q).max()
