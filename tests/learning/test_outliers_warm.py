"""Warm outlier refits (``learning.refine``, issue 19 item 3): a refit after excluding a few planted wrong
detections is stage c from the previous round's model, lands on the model the whole learner lands on, and
gives way to the whole learner when it does not explain the data or the previous fit was poor."""

from __future__ import annotations

import numpy as np
import pytest

from durablevs.core.metrics import FitVerdict, fit_verdict
from durablevs.learning import learn as learn_mod
from durablevs.learning.from_joints import LearnResult
from durablevs.learning.refine import warm_refusal
from durablevs.sim.zoo import make_zoo_cell
from durablevs.sim.zoo_hand import make_hand_cell


def _plant(cell, seeds=(1000, 2000)):
    """30 training samples (0.4 px) with 6 corners moved 15-25 px, and 40 clean test samples:
    (dataset, mask of the moved corners, test set)."""
    ds, te = cell.dataset(30, seeds[0], 0.4), cell.dataset(40, seeds[1], 0.4)
    rng = np.random.default_rng(5)
    obs = np.argwhere(ds.observed)
    wrong = np.zeros(ds.observed.shape, bool)
    px = ds.pixels.copy()
    for t, k, j in obs[rng.choice(len(obs), 6, replace=False)]:
        px[t, k, j] += rng.uniform(15, 25) * np.array([np.cos(t), np.sin(t)])
        wrong[t, k, j] = True
    ds.pixels = px
    return ds, wrong, te


def _both(ds, seed=0):
    """The same learning with warm refits and with the whole learner every round: {True: (res, rounds), False:
    (res, rounds)}."""
    out = {}
    for warm in (True, False):
        learn_mod.WARM_REFITS = warm
        try:
            rounds: list = []
            out[warm] = (learn_mod.learn(ds, seed=seed, rounds=rounds), rounds)
        finally:
            learn_mod.WARM_REFITS = True
    return out


@pytest.fixture(scope="module")
def planted():
    """A clean 2-camera ur5 zoo cell with planted wrong detections (``_plant``)."""
    return _plant(make_zoo_cell("ur5", 2, 0))


@pytest.fixture(scope="module")
def both(planted):
    return _both(planted[0])


def test_a_refit_after_planted_wrong_detections_is_warm_and_lands_on_the_full_refit(planted, both):
    ds, wrong, te = planted
    (res, rounds), (full, _) = both[True], both[False]
    info, info_full = res.model.meta["outliers"], full.model.meta["outliers"]
    assert info["excluded"] == int(wrong.sum()) and np.array_equal(res.outliers, wrong)
    assert info["warm"] == info["rounds"] >= 1 and [r["path"] for r in info["refits"]] == ["warm"] * info["rounds"]
    assert info_full["warm"] == 0 and {r["path"] for r in info_full["refits"]} == {"full"}
    assert res.model.meta["refit"]["warm"] and res.model.meta["stages"][0]["stage"] == "c (warm refit)"
    assert len(rounds) == info["rounds"] + 1 and rounds[-1] is res  # one result per round, the last returned
    assert res.fit is not None and res.fit.explains and np.array_equal(res.outliers, full.outliers)
    a, b = res.model.predict_np(te.joints), full.model.predict_np(te.joints)
    assert np.nanmax(np.abs(a - b)) < 1e-3  # pixels, on held-out joints
    assert res.model.meta["noise_sigma_px"] == pytest.approx(full.model.meta["noise_sigma_px"], rel=1e-4)


def test_a_warm_refit_that_does_not_explain_the_data_gives_way_to_the_whole_learner(planted, both, monkeypatch):
    ds, wrong, te = planted
    calls = []

    def bad_refine(d, prev, **kw):  # a refit that lands 4 % off in focal length: far from the pixels
        calls.append(prev)
        P = prev.model.params()
        P.K[:, :2] *= 1.04
        model = type(prev.model).from_params(P, image_size=d.image_size)
        model.meta = dict(prev.model.meta)
        return LearnResult(model, [], 0.0, {}, fit=fit_verdict(model.predict_np(d.joints), d.pixels, kw["noise_px"]))

    monkeypatch.setattr(learn_mod, "refine", bad_refine)
    res = learn_mod.learn(ds, seed=0)
    info = res.model.meta["outliers"]
    assert calls and info["warm"] == 0 and info["refits"][0]["path"] == "full"
    assert info["refits"][0]["reason"].startswith("the warm refit does not explain the data")
    assert "refit" not in res.model.meta and res.fit is not None and res.fit.explains
    full = both[False][0]
    assert np.array_equal(res.outliers, full.outliers)
    assert np.nanmax(np.abs(res.model.predict_np(te.joints) - full.model.predict_np(te.joints))) < 1e-9


def _verdict(sigma_px: float) -> FitVerdict:
    return FitVerdict(sigma_px <= 0.8, "", sigma_px, 0.0, 100, 0.4, 0.8, 0.1,
                      [{"camera": 0, "observations": 50, "sigma_px": sigma_px, "outlier_share": 0.0, "explains": True},
                       {"camera": 1, "observations": 50, "sigma_px": 0.4, "outlier_share": 0.0, "explains": True}])


def test_no_warm_refit_from_a_poor_fit_or_another_method(both):
    res = both[True][0]
    good = LearnResult(res.model, fit=_verdict(0.45))
    assert warm_refusal(good, "dvs", None) is None
    assert str(warm_refusal(LearnResult(res.model, fit=_verdict(30.0)), "dvs", None)).startswith("previous fit poor")
    assert warm_refusal(good, "lbfgs", None) == "method lbfgs"
    assert warm_refusal(good, "dvs", True) == "kinematic structure snapped"
    assert warm_refusal(LearnResult(res.model), "dvs", None) == "no verdict of the previous fit"


def test_a_hand_camera_rig_refits_warm_too():
    ds, wrong, te = _plant(make_hand_cell("iiwa7", 1, "hand"), (1001, 2001))
    out = _both(ds, seed=1)
    res, full = out[True][0], out[False][0]
    assert res.model.camera_mount == "H" and res.model.meta["outliers"]["warm"] >= 1
    assert np.array_equal(res.outliers, wrong) and np.array_equal(full.outliers, wrong)
    assert "mounts" in res.model.meta and res.fit is not None and res.fit.explains
    a, b = res.model.predict_np(te.joints), full.model.predict_np(te.joints)
    assert np.nanmax(np.abs(a - b)) < 1e-3
