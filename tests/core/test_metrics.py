import numpy as np
import pytest

from durablevs.core.metrics import fit_verdict, robust_scale


def _pixels(rng, T=40, c=3, m=8):
    px = rng.uniform(0, 600, (T, c, m, 2))
    px[rng.uniform(size=(T, c, m)) < 0.3] = np.nan  # not observed
    return px


def test_detection_noise_is_explained_and_its_scale_recovered():
    rng = np.random.default_rng(0)
    px = _pixels(rng)
    pred = px + rng.normal(0, 0.4, px.shape)
    v = fit_verdict(pred, px, noise_px=1.0)
    assert v.explains and v.sigma_px == pytest.approx(0.4, rel=0.1) and v.outlier_share == 0.0
    assert v.observations == int(np.isfinite(px).all(-1).sum())
    assert [d["camera"] for d in v.per_camera] == [0, 1, 2] and all(d["explains"] for d in v.per_camera)
    d = v.to_dict()
    assert d["explains"] is True and d["per_camera"][1]["sigma_px"] == v.per_camera[1]["sigma_px"]


def test_a_few_wrong_detections_do_not_move_the_robust_scale():
    rng = np.random.default_rng(1)
    r = rng.normal(0, 0.5, (2000, 2))
    r[:100] += 300.0  # 5 % wrong corners
    assert robust_scale(r) == pytest.approx(0.5, rel=0.1)
    px = _pixels(rng)
    pred = px + rng.normal(0, 0.5, px.shape)
    obs = np.flatnonzero(np.isfinite(px).all(-1).ravel())
    flat = pred.reshape(-1, 2)
    flat[obs[: len(obs) // 20]] += 50.0
    v = fit_verdict(pred, px)
    assert v.explains and 0.04 < v.outlier_share < 0.06


def test_one_camera_off_names_that_camera():
    rng = np.random.default_rng(2)
    px = _pixels(rng)
    pred = px + rng.normal(0, 0.4, px.shape)
    pred[:, 2] += rng.normal(0, 90.0, pred[:, 2].shape)
    v = fit_verdict(pred, px, noise_px=1.0)
    assert not v.explains
    assert v.reason.startswith("camera 2: robust residual scale") and "vs <= 2 px expected" in v.reason
    assert [d["explains"] for d in v.per_camera] == [True, True, False]
    assert v.per_camera[2]["sigma_px"] > 50 and v.per_camera[2]["outlier_share"] > 0.9


def test_noise_px_sets_the_threshold_and_behind_camera_counts_as_outlying():
    rng = np.random.default_rng(3)
    px = _pixels(rng, c=1)
    pred = px + rng.normal(0, 3.0, px.shape)
    assert not fit_verdict(pred, px, noise_px=1.0).explains  # 3 px against a 1 px detector
    assert fit_verdict(pred, px, noise_px=2.0).explains  # against a 2 px detector: within 2 x 2 px
    pred[:20] = np.nan  # predicted behind the camera, though observed
    v = fit_verdict(pred, px, noise_px=2.0)
    obs = np.isfinite(px).all(-1)
    assert v.outlier_share == pytest.approx(obs[:20].sum() / obs.sum(), abs=0.01) and not v.explains
    # a camera with no observations is reported, and judged on nothing
    px2 = np.concatenate([px, np.full_like(px, np.nan)], axis=1)
    v2 = fit_verdict(np.concatenate([px, px], axis=1), px2)
    assert v2.explains and v2.per_camera[1]["observations"] == 0
