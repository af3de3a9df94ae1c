"""learning.outliers: the tests on residuals with a known answer, and learning through wrong detections
(zoo data, corrupted by sim.corrupt; the mask comes back from ``dvs learn --outliers-out``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from durablevs.cli.main import main as dvs_main
from durablevs.core.metrics import error_stats
from durablevs.io.model_file import load_model
from durablevs.learning.outliers import MIN_WRONG_PX, OBS_SIGMAS, exclude_outliers, flag_outliers
from durablevs.sim.corrupt import corrupt
from durablevs.sim.zoo import make_zoo_cell


def test_flags_are_exactly_the_planted_outliers_and_a_wrong_marker():
    rng = np.random.default_rng(0)
    T, c, m = 40, 2, 12
    pred = rng.uniform(0, 500, (T, c, m, 2))
    px = pred + rng.normal(0, 0.6, pred.shape)
    px[rng.random((T, c, m)) < 0.2] = np.nan
    obs = np.isfinite(px).all(-1)
    planted = np.zeros((T, c, m), bool)
    for t, k, j in np.argwhere(obs)[rng.choice(int(obs.sum()), 30, replace=False)]:
        px[t, k, j] += 8.0  # 13 sigmas
        planted[t, k, j] = True
    # a wrong marker whose corners are each only 4.2 sigmas off (below the per-observation test, above the
    # MIN_WRONG_PX floor)
    t, k = 5, 1
    px[t, k, 4:8] = pred[t, k, 4:8] + 2.5 * np.array([1.0, 0.0])
    obs = np.isfinite(px).all(-1)
    test = flag_outliers(pred, px)
    assert np.allclose(test.sigma_px, 0.6, rtol=0.1)
    np.testing.assert_array_equal(test.by_observation, planted & obs)
    assert test.by_marker[t, k, 4:8].all() and test.by_marker.sum() == 4
    assert not test.mask[~obs].any()


def test_exclusion_refits_until_stable_and_stops_when_everything_is_wrong():
    rng = np.random.default_rng(1)
    truth = rng.uniform(0, 100, (30, 1, 8, 2))
    px = truth + rng.normal(0, 0.3, truth.shape)
    px[::7, 0, 0] += 25.0
    fits = []

    def fit(p, rnd):  # a "model": the truth shifted by the mean offset of the pixels used (outliers pull it)
        fits.append(rnd)
        return truth + np.nanmean(p - truth, axis=(0, 1, 2)), rnd

    res, rep = exclude_outliers(px, fit)
    assert rep.stopped == "stable" and rep.mask[::7, 0, 0].all() and rep.mask.sum() == len(px[::7])
    assert res == rep.rounds >= 1 and fits == list(range(rep.rounds + 1))  # the last fit is the one returned
    assert rep.history[-1] == rep.history[-2] == len(px[::7])  # an excluded observation may come back
    res, rep = exclude_outliers(px, lambda p, rnd: (rng.uniform(0, 100, px.shape) * (rnd + 1), rnd))
    assert rep.stopped in ("too_many", "stable") and rep.mask.sum() <= 0.3 * px[..., 0].size


def test_exclusion_stops_when_a_refit_is_still_far_off():
    rng = np.random.default_rng(2)
    truth = rng.uniform(0, 100, (30, 1, 8, 2))
    px = truth + rng.normal(0, 0.3, truth.shape)
    px[::5, 0, 0] += 40.0  # a few planted outliers, so that round 1 has something to exclude
    fits = []

    def far_fit(p, rnd):  # a fit about 6 px off everywhere and 60 px off on a new 5 % each time
        fits.append(rnd)
        r = np.random.default_rng(rnd)
        return truth + r.normal(0, 6.0, truth.shape) + 60.0 * (r.random(truth.shape[:-1]) < 0.05)[..., None], rnd

    res, rep = exclude_outliers(px, far_fit, hopeless_px=4.0)
    assert rep.stopped == "hopeless" and fits == [0, 1] and res == 1 == rep.rounds
    fits.clear()
    res, rep = exclude_outliers(px, far_fit)  # no limit: the masks keep changing, the rounds go on
    assert rep.stopped == "max_rounds" and len(fits) == 4


@pytest.fixture(scope="module")
def corrupted(tmp_path_factory):
    cell = make_zoo_cell("ur5", 2, 0)
    tr, te = cell.dataset(40, 1000, 0.4), cell.dataset(60, 2000, 0.4)
    cr = corrupt(tr, 0)
    d = tmp_path_factory.mktemp("outliers")
    cr.dataset.save(str(d / "bad.npz"))
    return cr, te, d


def test_dvs_learn_excludes_wrong_detections_and_writes_the_mask(corrupted, capsys):
    cr, te, d = corrupted
    rc = dvs_main(["learn", str(d / "bad.npz"), "--out", str(d / "m.json"), "--outliers-out",
                   str(d / "mask.npz"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["explains"]
    mask = np.load(d / "mask.npz")["outliers"]
    assert mask.shape == cr.wrong.shape and mask.dtype == bool
    tp = (mask & cr.wrong).sum()
    assert tp >= 0.95 * cr.wrong.sum() and tp >= 0.95 * mask.sum()
    model = load_model(str(d / "m.json"))
    assert model.meta["outliers"]["per_camera"] == [int(x) for x in mask.sum((0, 2))]
    assert out["outliers"]["excluded"] == int(mask.sum())
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    assert error_stats(model.predict_np(te.joints), te.pixels)["mean"] < 1.05 * floor


def test_clean_data_excludes_nothing(tmp_path, capsys):
    make_zoo_cell("ur5", 2, 1).dataset(30, 7, 0.4).save(str(tmp_path / "clean.npz"))
    rc = dvs_main(["learn", str(tmp_path / "clean.npz"), "--out", str(tmp_path / "m.json"), "--outliers-out",
                   str(tmp_path / "mask.npz"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["outliers"]["excluded"] <= 1
    assert np.load(tmp_path / "mask.npz")["outliers"].sum() <= 1


def test_the_per_observation_threshold_is_rare_under_gaussian_noise():
    z = np.random.default_rng(2).normal(0, 1, (200_000, 2))
    assert np.mean(np.linalg.norm(z, axis=1) > OBS_SIGMAS) < 1e-4


def test_a_heavy_tail_within_the_floor_is_not_called_wrong():
    # a detector whose corners are 0.2 px good but now and then 1.5 px off: not wrong detections (7 sigmas, but
    # within MIN_WRONG_PX), and excluding them would shrink the learned noise below the detector's
    rng = np.random.default_rng(3)
    pred = rng.uniform(0, 500, (40, 2, 12, 2))
    px = pred + rng.normal(0, 0.2, pred.shape)
    tail = rng.random((40, 2, 12)) < 0.05
    px[tail] += np.array([1.5, 0.0])
    test = flag_outliers(pred, px)
    assert not test.mask.any()
    px[0, 0, 0] += MIN_WRONG_PX + 0.5  # beyond the floor and 4.5 sigmas: wrong
    assert flag_outliers(pred, px).mask[0, 0, 0]
