"""Predicted accuracy (durablevs.learning.accuracy) and next-best samples (durablevs.learning.suggest) against
known answers and against zoo cells (the independent generator), not against the model under test."""

import numpy as np
import pytest
import torch

from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.learning.accuracy import (
    MEAN_RADIUS,
    accuracy_state,
    information,
    parameter_names,
    pixel_jacobians,
    predict_accuracy,
    predicted_ratio,
    prediction_of,
    prior_information,
    state_from_model,
)
from durablevs.learning.learn import learn
from durablevs.learning.suggest import (
    Region,
    candidate_pool,
    collect_active,
    greedy_select,
    plan_select,
    spread_design,
    suggest,
)
from durablevs.sim.zoo import make_zoo_cell


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    cell = make_zoo_cell("ur5", 2, 1)
    tr = cell.dataset(20, 1001, 0.4)
    te = cell.dataset(100, 2001, 0.4)
    return cell, tr, te, learn(tr, seed=1).model


def test_ratio_formula_known_values():
    assert predicted_ratio(np.zeros(5), 0.4) == pytest.approx(1.0)
    assert predicted_ratio(np.full(3, 0.16), 0.4) == pytest.approx(np.sqrt(2.0))
    assert MEAN_RADIUS == pytest.approx(np.sqrt(np.pi / 2))
    # Monte Carlo: the mean length of a 2-D error with covariance (sigma^2 + s^2) I is MEAN_RADIUS sqrt(sigma^2 + s^2)
    rng = np.random.default_rng(0)
    e = rng.normal(0, np.sqrt(0.16 + 0.09), (200_000, 2))
    assert np.linalg.norm(e, axis=1).mean() == pytest.approx(MEAN_RADIUS * 0.5, rel=0.01)


def test_jacobian_columns_match_finite_differences(fitted):
    _, tr, _, model = fitted
    P = model.params()
    n, m, c = P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]
    names = parameter_names(n, m, c)
    q = tr.joints[:2]
    J = pixel_jacobians(P, q)
    assert J.shape == (2, c, m, 2, len(names))
    for name, group, idx in (("camera1.fx", "K", (1, 0)), ("feature5.y", "p_ee", (5, 1)), ("joint2.a", "dh", (2, 2))):
        h = 1e-6
        up, dn = P.clone(), P.clone()
        getattr(up, group)[idx] += h
        getattr(dn, group)[idx] -= h
        fd = (type(model).from_params(up).predict_np(q) - type(model).from_params(dn).predict_np(q)) / (2 * h)
        col = J[..., names.index(name)]
        ok = np.isfinite(fd)
        np.testing.assert_allclose(col[ok], fd[ok], atol=1e-5 * max(1.0, np.abs(fd[ok]).max()))


def test_information_is_independent_of_the_chunk_size(fitted):
    _, tr, _, model = fitted
    obs = np.isfinite(tr.pixels).all(-1)
    P = model.params()
    np.testing.assert_allclose(information(P, tr.joints, obs, chunk=3), information(P, tr.joints, obs, chunk=64),
                               rtol=1e-10, atol=1e-8)


def test_predicted_heldout_error_matches_the_zoo_measurement(fitted):
    cell, tr, te, model = fitted
    pred = prediction_of(model)  # recorded by learning
    measured = error_stats(model.predict_np(te.joints), te.pixels)["mean"]
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    assert abs(pred.heldout_px - measured) / measured < 0.2
    assert abs(pred.floor_px - floor) / floor < 0.2
    assert 1.0 < pred.ratio < 1.3
    # the view model predicts the truth's visibility on held-out joints
    st = state_from_model(model)
    vis = st.view.visible(st.P, model.predict_np(te.joints), te.joints)
    assert (vis == te.observed).mean() > 0.9
    assert "predicted held-out error" in pred.report()


def test_fewer_samples_predict_a_larger_error_and_weak_parameters(fitted):
    cell, tr, _, model = fitted
    obs = np.isfinite(tr.pixels).all(-1)
    full = predict_accuracy(model, accuracy_state(model, tr.joints, obs))
    few = predict_accuracy(model, accuracy_state(model, tr.joints[:7], obs[:7]))
    assert few.ratio > full.ratio
    assert few.pixel_std_px > 1.3 * full.pixel_std_px
    assert isinstance(few.weak, dict)
    with pytest.raises(DVSError, match="noise"):
        accuracy_state(model, tr.joints, obs, sigma=0.0)


def test_greedy_selection_known_answer():
    # two parameters, the workspace only cares about x0; candidate 1 measures x0, candidate 0 measures x1
    C = np.eye(2)
    M = np.diag([1.0, 0.0])
    Jc = np.array([[[0.0, 1.0]], [[1.0, 0.0]], [[0.5, 0.5]]])
    chosen, gains, C2 = greedy_select(C, M, Jc, 1.0, 1)
    assert chosen == [1]
    assert gains[0] == pytest.approx(0.5)  # var of x0: 1 -> 1 / (1 + 1)
    np.testing.assert_allclose(C2, np.linalg.inv(np.linalg.inv(C) + Jc[1].T @ Jc[1]))


def test_plan_select_finds_the_pair_greedy_misses():
    # x0, x1 both matter; candidate 0 measures x0 + x1 (the best single sample), 1 and 2 measure x0 and x1 alone
    # (the best pair: tr C after = 2 / (1 + 9) = 0.2, against 0.266 for greedy's pair {0, 1})
    C, M = np.eye(2), np.eye(2)
    Jc = np.array([[[3.0, 3.0]], [[3.0, 0.0]], [[0.0, 3.0]]])

    def after(idx):
        return np.trace(np.linalg.inv(np.linalg.inv(C) + sum(Jc[i].T @ Jc[i] for i in idx)) @ M)

    greedy = greedy_select(C, M, Jc, 1.0, 2)[0]
    assert greedy[0] == 0 and after(greedy) == pytest.approx(0.2660550458715596)
    chosen, values, C2 = plan_select(C, M, Jc, 1.0, 2, 2)
    assert sorted(chosen) == [1, 2] and after(chosen) == pytest.approx(0.2)
    np.testing.assert_allclose(C2, np.linalg.inv(np.linalg.inv(C) + Jc[1].T @ Jc[1] + Jc[2].T @ Jc[2]), atol=1e-12)
    assert (values > 0).all()
    first, _, _ = plan_select(C, M, Jc, 1.0, 1, 2)  # one sample now, planned as part of the best pair
    assert first[0] in (1, 2)
    assert plan_select(C, M, Jc, 1.0, 1, 1)[0] == greedy[:1]  # horizon 1: the greedy pick


def test_prior_information_of_the_marker_and_intrinsics_priors(fitted):
    _, tr, _, model = fitted
    P = model.params()
    n, m, c = P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]
    H = prior_information(P, tr.image_size)
    f = slice(6 + 4 * n, 6 + 4 * n + 3 * m)
    k = slice(f.stop, f.stop + 4 * c)
    # the square-marker prior fixes 5 of each marker's 12 coordinates (scale, pose and the square's size free)
    assert np.linalg.matrix_rank(H[f, f], tol=1e-6 * np.abs(H[f, f]).max()) == 5 * (m // 4)
    K = P.K.numpy()
    w = np.concatenate([1.0 / (0.03 * K[:, :2]), 1.0 / (0.02 * tr.image_size)], 1)
    np.testing.assert_allclose(np.diag(H[k, k]), w.reshape(-1) ** 2)
    rest = np.ones(len(H), bool)
    rest[f] = rest[k] = False
    assert not H[rest].any()
    assert not prior_information(P, tr.image_size, marker_prior=None, intrinsics_prior=None).any()


def test_suggest_plans_ahead_within_the_region(fitted):
    cell, tr, _, model = fitted
    region = Region(cell.arm.home, cell.arm.spread, cell.arm.limits)
    plain = suggest(model, k=1, pool=40, seed=0, region=region)
    ahead = suggest(model, k=1, pool=40, seed=0, region=region, horizon=3, priors=True)
    assert ahead.joints.shape == (1, cell.n)
    assert (np.abs(ahead.joints - region.home) <= region.spread + 1e-12).all()
    assert ahead.ratio_after < ahead.ratio_before
    assert ahead.ratio_before <= plain.ratio_before  # the priors' information only lowers the variance


def test_suggest_lowers_the_predicted_error_within_limits(fitted):
    cell, tr, _, model = fitted
    st = state_from_model(model)
    lim = np.stack([tr.joints.min(0), tr.joints.max(0)], 1)
    q, vis = candidate_pool(model, st, 50, seed=0, limits=lim)
    assert ((q >= lim[:, 0]) & (q <= lim[:, 1])).all()
    assert ((vis.sum(-1) >= 4).sum(-1) >= 2).all()
    sug = suggest(model, k=3, pool=60, seed=0, limits=lim)
    assert sug.joints.shape == (3, cell.n)
    assert sug.ratio_after < sug.ratio_before
    assert (np.diff(sug.gains) <= 1e-12).all()  # greedy gains do not grow
    with pytest.raises(DVSError, match="limits"):
        suggest(model, k=1, pool=10, limits=np.zeros((2, 2)))


def test_collect_active_stops_by_the_rule_or_the_budget(fitted):
    cell, tr, _, _ = fitted
    rng = np.random.default_rng(0)
    first = tr.__class__(tr.joints[:8], tr.pixels[:8], tr.image_size, tr.intrinsics, np.diff(tr.joints[:8], axis=0))
    res = collect_active(lambda q: cell.render(q, 0.4, rng), first, k=2, tol=-1.0, max_samples=10, pool=40)
    assert not res.stopped and res.dataset.T == 10 and [r["samples"] for r in res.rounds] == [8, 10]
    res = collect_active(lambda q: cell.render(q, 0.4, rng), first, k=2, tol=10.0, max_samples=10, pool=40)
    assert res.stopped and res.dataset.T == 8


def test_region_draws_stay_in_the_box_and_in_view(fitted):
    cell, _, _, model = fitted
    st = state_from_model(model)
    lim = cell.arm.limits.copy()
    lim[0] = [cell.arm.home[0] - 0.1, cell.arm.home[0] + 0.05]  # a limit inside the box clips it
    region = Region(cell.arm.home, cell.arm.spread, lim)
    q = region.draw(model, st, 80, np.random.default_rng(0))
    assert len(q) == 80
    assert (np.abs(q - cell.arm.home) <= cell.arm.spread + 1e-12).all()
    assert (q[:, 0] >= lim[0, 0]).all() and (q[:, 0] <= lim[0, 1]).all()
    vis = st.view.visible(st.P, model.predict_np(q), q)
    assert ((vis.sum(-1) >= 4).sum(-1) >= 2).all()
    sug = suggest(model, k=2, pool=60, seed=0, region=region)
    assert sug.ratio_after < sug.ratio_before
    assert (np.abs(sug.joints - cell.arm.home) <= cell.arm.spread + 1e-12).all()
    with pytest.raises(DVSError, match="limits"):
        Region(cell.arm.home, cell.arm.spread, np.zeros((2, 2)))


def test_spread_design_spreads_and_skips_unseen():
    region = Region(np.zeros(2), np.ones(2))
    q = spread_design(region, 4, lambda x: True, seed=0, draws=400)
    assert np.abs(q).max(-1).min() > 0.6  # all towards the edges of the box
    assert np.linalg.norm(q[0]) > 1.2  # the draw farthest from home first (a corner)
    d = np.linalg.norm(q[:, None] - q[None], axis=-1) + 9 * np.eye(4)
    rnd = np.random.default_rng(1).uniform(-1, 1, (200, 4, 2))
    d_rnd = (np.linalg.norm(rnd[:, :, None] - rnd[:, None], axis=-1) + 9 * np.eye(4)).min((1, 2))
    assert d.min() > np.quantile(d_rnd, 0.95)  # farther apart than 95 % of random draws of 4
    q2 = spread_design(region, 3, lambda x: bool(x[0] > 0), seed=0)
    assert (q2[:, 0] > 0).all()
    with pytest.raises(DVSError, match="seen"):
        spread_design(region, 3, lambda x: False, seed=0, draws=20)


def test_heldout_draws_cover_the_box_the_training_joints_came_from():
    from durablevs.core.support import JointSupport
    from durablevs.learning.accuracy import heldout_draws

    rng = np.random.default_rng(0)
    ends = []
    for _ in range(300):  # 10 uniform draws on [-1, 1]: min / max fall short; the widened ends do not, on average
        q = rng.uniform(-1.0, 1.0, (10, 2))
        sup = JointSupport.from_joints(q)
        w = heldout_draws(sup, 4000, rng)
        ends.append([w[:, 0].min(), w[:, 0].max(), q[:, 0].min(), q[:, 0].max()])
    lo, hi, qlo, qhi = np.mean(ends, 0)
    assert abs(lo + 1.0) < 0.03 and abs(hi - 1.0) < 0.03
    assert qlo > -0.9 and qhi < 0.9  # what the training range alone would give (E = -+9/11)
