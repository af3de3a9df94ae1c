import numpy as np
import pytest
import torch

from durablevs.core.errors import DVSError
from durablevs.core.gauge import dh_free_mask
from durablevs.core.metrics import error_stats
from durablevs.inference.tracking import image_branches, track_joints
from durablevs.io.dataset import Dataset
from durablevs.learning.deltas import (
    JOINT_CONVENTION,
    REWEIGHT_TOL,
    action_weight,
    chain_lm,
    integrate_actions,
    prefix_length,
    stage_d,
)
from durablevs.learning.learn import learn
from durablevs.learning.structure import structure_candidates
from durablevs.sim.synthetic import make_synthetic_cell
from durablevs.sim.walk import walk_dataset
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt


@pytest.fixture(scope="module")
def walk():
    cell = make_synthetic_cell("ur5", 2, 0)
    return cell, walk_dataset(cell, 60, 3, 0.4, 0.002)


def test_walk_data_is_an_imperfect_controller(walk):
    cell, ds = walk
    q = ds.extra["true_joints"]
    assert ds.joints is None and ds.actions.shape == (59, 6)
    err = np.diff(q, axis=0) - ds.actions
    assert 0.0015 < err.std() < 0.0025 and abs(err.mean()) < 5e-4
    assert (ds.observed.any(1).sum(1) >= 4).all()  # markers kept in view
    lo, hi = cell.robot.home - cell.robot.spread, cell.robot.home + cell.robot.spread
    assert (q > lo - 0.05).all() and (q < hi + 0.05).all()


def test_integration_and_prefix():
    a = np.arange(6.0).reshape(3, 2)
    q = integrate_actions(a)
    assert np.allclose(q[0], 0) and np.allclose(np.diff(q, axis=0), a)
    assert np.allclose(integrate_actions(a, np.array([1.0, 2.0]))[0], [1, 2])
    assert prefix_length(500, 6, 0.002) == 100  # (0.02 / 0.002)^2
    assert prefix_length(500, 6, 0.02) == 20  # at least MIN_PREFIX
    assert prefix_length(50, 6, 0.0001) == 50
    assert action_weight(0.4, 0.002) == pytest.approx(200.0)


def test_chain_lm_equals_dense_lm_with_joints_as_globals(walk):
    """The banded normal equations of chain_lm against the generic solver with every joint a global."""
    cell, ds = walk
    T = 8
    q_true = ds.extra["true_joints"][:T]
    a = ds.actions[: T - 1]
    sub = Dataset(q_true, ds.pixels[:T], ds.image_size, ds.intrinsics)
    P = cell.true_model().params()
    kick = np.random.default_rng(0).normal(0, 0.01, (T, 6)) * (np.arange(T) > 0)[:, None]
    start = integrate_actions(a, q_true[0]) + kick
    rk = RobustKernel("huber", 3.0)
    _, _, q_chain = stage_d(start, a, sub, P, 150.0, rk, 50, None, free_model=False)
    from durablevs.core.model import predict
    from durablevs.core.residuals import observation_tensors, pixel_residual

    uv, obs = observation_tensors(sub.pixels)
    free = torch.ones(T, 6, dtype=torch.bool)
    free[0] = False
    gl = {"q": Var(torch.as_tensor(start).clone(), free=free)}
    a_t = torch.as_tensor(a)

    def res(v):
        uvp, front, depth = predict(v["q"], *P.astuple())
        return pixel_residual(uvp, front, depth, uv, obs, P.K), 150.0 * (v["q"][1:] - v["q"][:-1] - a_t).reshape(-1)

    out = levenberg_marquardt(res, gl, None, robust=rk, max_iter=50, ftol=1e-12)
    assert np.abs(q_chain - out.values["q"].numpy()).max() < 1e-6
    assert np.allclose(q_chain[0], start[0])  # the gauge row is held


def test_chain_lm_penalty_alone_recovers_the_actions():
    """No pixels: the minimiser of weight^2 |Dq - a|^2 with q(0) held is the integral of the actions."""
    rng = np.random.default_rng(2)
    a = torch.as_tensor(rng.normal(0, 0.1, (5, 3)))
    q0 = torch.as_tensor(rng.normal(0, 0.1, (6, 3)))

    def res(v, q):
        return torch.zeros(6, 2, dtype=torch.float64) * q[:, :1], None

    out = chain_lm(res, {}, q0.clone(), a, 10.0)
    expect = integrate_actions(a.numpy(), q0[0].numpy())
    assert np.abs(out.q.numpy() - expect).max() < 1e-9 and out.cost < 1e-12


def test_learning_from_actions_recovers_joints_and_model(walk):
    cell, ds = walk
    q = ds.extra["true_joints"]
    res = learn(ds)  # no 'joints' -> learn_deltas.learn_from_actions
    assert res.joints.shape == q.shape and np.allclose(res.joints[0], 0.0)
    assert res.model.meta["joint_convention"] == JOINT_CONVENTION
    c = (res.joints - q).mean(0)
    err = res.joints - q - c
    assert np.abs(err).max() < 0.015 and np.sqrt((err ** 2).mean()) < 0.004
    # integrating the actions alone is worse
    drift = integrate_actions(ds.actions) - (q - q[0])
    assert np.abs(drift - drift.mean(0)).max() > np.abs(err).max()
    te = cell.dataset(60, 9, 0.4)
    floor = error_stats(cell.true_model().predict_np(te.joints), te.pixels)["mean"]
    assert error_stats(res.model.predict_np(te.joints + c), te.pixels)["mean"] / floor < 1.3
    # the pixel noise (0.4 px) is estimated from the solution, and lambda is the one that estimate gives
    sigma, w = res.model.meta["noise_sigma_px"], res.model.meta["action_weight_px_per_rad"]
    assert abs(sigma - 0.4) < 0.03
    assert abs(action_weight(sigma, 0.002) / w - 1) <= REWEIGHT_TOL
    # the UR5's structure (twists 0 / +-90 deg, zero lengths) is found and held exactly
    st = res.model.meta["kinematic_structure"]
    assert st["snapped"] and st["delta_chi2"] <= st["limit"]
    alpha = res.model.params().dh[:-1, 3].numpy()
    assert np.abs(alpha - np.round(alpha / (np.pi / 2)) * np.pi / 2).max() == 0.0


def test_structure_candidates():
    n = 4
    dh = torch.tensor([[0.0, 0.0, 0.004, np.pi / 2 + 0.01],   # a ~ 0 and a near-right twist: both candidates
                       [0.3, 0.3, 0.2, -np.pi / 2 - 0.2],     # 11 deg off: not a candidate; d, a too long
                       [0.1, -0.01, 0.5, 0.03],              # d ~ 0, twist ~ 0
                       [0.2, 0.001, 0.001, 0.02]], dtype=torch.float64)  # the gauge row: never touched
    out, snapped = structure_candidates(dh, dh_free_mask(n))
    assert snapped.tolist() == [[False, False, True, True], [False, False, False, False],
                                [False, True, False, True], [False, False, False, False]]
    assert out[0, 3] == np.pi / 2 and out[0, 2] == 0 and out[2, 1] == 0 and out[2, 3] == 0
    assert torch.equal(out[~snapped], dh[~snapped])
    out2, snapped2 = structure_candidates(dh, dh_free_mask(n), lengths=False)
    assert snapped2[:, 1:3].sum() == 0 and snapped2[:, 3].tolist() == [True, False, True, False]


def test_a_structure_the_data_contradict_is_not_held():
    """A UR5 whose second twist is 3 deg off 90 (a candidate, but wrong): the likelihood-ratio test rejects the
    snapped structure, and the learned twist stays near the true value."""
    import dataclasses

    cell = make_synthetic_cell("ur5", 2, 0)
    dh = cell.robot.dh.copy()
    dh[1, 3] += np.radians(3.0)
    cell.robot = dataclasses.replace(cell.robot, dh=dh)
    ds = walk_dataset(cell, 60, 3, 0.4, 0.002)
    res = learn(ds)
    st = res.model.meta["kinematic_structure"]
    assert not st["snapped"] and all(t["delta_chi2"] > t["limit"] for t in st["tried"])
    # ...where the true one would have been kept (the fixture's cell): see the test above
    learned = res.model.params().dh[:, 3].numpy()
    assert np.abs(np.abs(learned[1]) - np.abs(dh[1, 3])) < np.radians(1.0)


def test_learning_from_actions_checks_its_input(walk):
    _, ds = walk
    bad = Dataset(None, ds.pixels, ds.image_size, ds.intrinsics, ds.actions[:-3])
    from durablevs.learning.deltas import learn_from_actions

    with pytest.raises(DVSError, match="actions"):
        learn_from_actions(bad)
    with pytest.raises(DVSError, match="action_noise"):
        learn_from_actions(ds, action_noise=0.0)


@pytest.fixture(scope="module")
def track_case():
    cell = make_synthetic_cell("ur5", 2, 1)
    return cell, walk_dataset(cell, 12, 11, 0.4, 0.002)


def test_the_first_image_has_several_exact_branches(track_case):
    cell, ds = track_case
    q = ds.extra["true_joints"]
    B, sse = image_branches(cell.true_model(), ds.pixels[0], 24, 0, pixel_noise=0.4)
    assert len(B) >= 2
    d = np.abs((B - q[0] + np.pi) % (2 * np.pi) - np.pi).max(1)
    assert d.min() < 0.05 and np.sort(d)[1] > 0.5  # the truth, and a genuinely different branch


def test_solve_ik_numpy_equals_torch(track_case):
    """The batched numpy MAP inverse kinematics against the generic torch solver: same minimiser and costs."""
    from durablevs.inference.tracking import solve_ik

    cell, ds = track_case
    q = ds.extra["true_joints"]
    rng = np.random.default_rng(4)
    starts = q[2] + rng.normal(0, 0.02, (3, 6))
    prior = q[2] + rng.normal(0, 0.004, (3, 6))  # three hypotheses near the truth, each with its own prior
    out = {m: solve_ik(cell.true_model(), ds.pixels[2], starts, prior, 150.0, max_iter=50, ftol=1e-12, method=m)
           for m in ("numpy", "torch")}
    np.testing.assert_allclose(out["numpy"][0], out["torch"][0], atol=1e-6)
    for i in (1, 2):
        np.testing.assert_allclose(out["numpy"][i], out["torch"][i], rtol=1e-5)
    with pytest.raises(DVSError, match="method"):
        solve_ik(cell.true_model(), ds.pixels[2], starts, method="jax")


def test_image_branches_draws_starts_until_no_new_branch_appears():
    """One marker in one camera: the planar-pose ambiguity doubles the UR5's 8 branches; one batch of 64
    random starts misses some, the batches that follow (until one adds nothing) find more."""
    cell = make_synthetic_cell("ur5", 1, 0)
    ds = walk_dataset(cell, 3, 2, 0.4, 0.002)
    assert np.isfinite(ds.pixels[0]).all(-1).sum() == 4
    one, _ = image_branches(cell.true_model(), ds.pixels[0], 64, 0, pixel_noise=0.4, max_starts=64)
    many, _ = image_branches(cell.true_model(), ds.pixels[0], 64, 0, pixel_noise=0.4)
    assert len(many) > len(one) >= 8
    wrapped = (many - ds.extra["true_joints"][0] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(wrapped).max(1).min() < 0.15  # one marker pins the pose to ~0.07 rad at 0.4 px


def test_track_joints_follows_the_branch_the_actions_agree_with(track_case):
    cell, ds = track_case
    q = ds.extra["true_joints"]
    m = cell.true_model()
    res = track_joints(m, ds.pixels, ds.actions, None, pixel_noise=0.4, n_starts=24)
    assert (np.abs(res.joints - q).max(1) < 0.05).all()
    assert res.branches_at_start >= 2 and res.hypotheses[-1] <= res.hypotheses[0]
    # two hypotheses at the start, the wrong one first: the actions pick the true one
    B, _ = image_branches(m, ds.pixels[0], 24, 0, pixel_noise=0.4)
    d = np.abs((B - q[0] + np.pi) % (2 * np.pi) - np.pi).max(1)
    two = np.stack([B[np.argsort(d)[1]], q[0] + 0.01])
    res2 = track_joints(m, ds.pixels, ds.actions, two, pixel_noise=0.4)
    assert (np.abs(res2.joints - q).max(1) < 0.05).all()
    with pytest.raises(DVSError, match="actions"):
        track_joints(m, ds.pixels, ds.actions[1:], q[0])


def test_joint_error_up_to_an_offset_is_the_minimax_one():
    from durablevs.experiments.appendix_eval import joint_errors

    rng = np.random.default_rng(0)
    q = rng.normal(size=(30, 3))
    err = np.zeros((30, 3))
    err[:, 0] = 0.5  # a pure offset: no error up to it
    err[:, 1] = np.linspace(-0.002, 0.018, 30)  # spread 0.02: 0.01 from the midrange (0.008), 0.01 from the mean
    err[0, 2], err[1:, 2] = 0.03, 0.0  # one outlier: mean offset 0.001 leaves 0.029, the midrange 0.015
    e = joint_errors(q + err, q)
    assert abs(e["joint_err_minimax"] - 0.015) < 1e-12
    assert abs(e["joint_err_max"] - 0.029) < 1e-12
    assert e["joint_err_rms"] > 0
    assert joint_errors(q + 0.3, q)["joint_err_minimax"] < 1e-12


def test_appendix_eval_replots_the_joint_figure(tmp_path, capsys):
    import json

    from durablevs.experiments.appendix_eval import main

    rows = [{"robot": r, "seed": s, "joint_err_minimax": 0.006 + 0.001 * s,
             "oracle_joint_err_minimax": 0.006 + 0.0009 * s}
            for r in ("ur5", "iiwa7") for s in range(5)]
    f = tmp_path / "run.json"
    config = {"noise": 0.4, "delta_cameras": 2, "delta_samples": 100}
    f.write_text(json.dumps({"rows": {"deltas": rows}, "config": config}))
    png = tmp_path / "deltas.png"
    assert main(["--replot", str(f), str(f), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]  # written by rename
