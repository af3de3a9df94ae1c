"""Which lens distortion each camera needs: a per-camera BIC choice between none, radial (k1, k2), plumb_bob
(k1, k2, p1, p2, k3) and rational (all 8 of OpenCV's coefficients), made after stage c.

Index letters: T samples, c cameras, m features.

The models are nested, so the choice is a likelihood-ratio test with the BIC's penalty (Schwarz 1978): with
N_k observed pixel coordinates of camera k and RSS_k(M) its residual sum of squares under model M (Gaussian
noise of unknown variance), BIC_k(M) = N_k ln(RSS_k(M) / N_k) + p_M ln N_k, p_M the number of coefficients M
frees. All cameras are fitted together (they share the kinematics), so RSS_k(M) is camera k's part of a joint
fit in which every camera has model M; the chosen per-camera models are then fitted once more together.

Cost on data that need no distortion (the common case): one LM iteration of stage c, warm-started, with
every camera rational (a score test of zero distortion: ``GATE_STEPS``, ``GATE_MARGIN``); only when a camera's
gain reaches half the radial model's penalty does the converged all-rational fit follow, and when no camera
gains enough over none for even the radial model's penalty, the search stops there and the pinhole model is
kept (its cameras then cost exactly what a model without distortion costs).

With the dataset's nominal ``distortion`` (c, 5) or (c, 8) the prior is centred on it, stage c starts from it,
and the nominal also undistorts the pixels that the stage-a starts see (:func:`undistorted_pixels`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import cv2
import numpy as np
import torch

from durablevs.core.geometry import DIST_MODEL_ORDER, DIST_MODELS, N_DIST
from durablevs.core.model import Params, predict
from durablevs.learning.stages import DistSpec

log = logging.getLogger(__name__)
META_KEY = "distortion"
MODES = ("auto", "none", "radial", "plumb_bob", "rational")
# The gate's score test: GATE_STEPS LM iterations from the pinhole fit with every camera rational (0: none,
# always the converged refit). Its gain underestimates the converged refit's by up to ~4 (BIC units; the
# rational coefficients' nearly collinear valley converges slowly) and overestimates it by up to ~1 on 16
# undistorted zoo cells (ur5, iiwa7, random6; dvs dist-eval's cells, seeds 0-5), where the radial model's
# penalty is ~14; a camera whose test gain reaches GATE_MARGIN x the penalty (~7) calls for the converged refit.
GATE_STEPS = 1
GATE_MARGIN = 0.5


def undistorted_pixels(pixels: np.ndarray, K: np.ndarray, dist8: np.ndarray) -> np.ndarray:
    """pixels (T, c, m, 2) with NaN, K (c, 4), dist8 (c, 8) -> the pixels an ideal pinhole with the same K would
    see (``cv2.undistortPoints`` with a termination criterion: OpenCV 4's
    ``undistortPointsIter``), NaN kept. For the starts only; the model fits the raw pixels."""
    out = pixels.copy()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    for k in range(pixels.shape[1]):
        if not np.any(dist8[k]):
            continue
        ok = np.isfinite(pixels[:, k]).all(-1)
        if not ok.any():
            continue
        Km = np.array([[K[k, 0], 0, K[k, 2]], [0, K[k, 1], K[k, 3]], [0, 0, 1.0]])
        pts = pixels[:, k][ok].reshape(-1, 1, 2).astype(np.float64)
        und = cv2.undistortPoints(pts, Km, dist8[k], None, None, Km, crit)  # OpenCV 5: criteria argument
        out[:, k][ok] = und.reshape(-1, 2)
    return out


def camera_rss(P: Params, q: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera residual sum of squares (c,) of the model P at q (T, n) against pixels (T, c, m, 2), and the
    number of observed coordinates (c,). A feature predicted behind its camera counts as a 100 px error."""
    with torch.no_grad():
        uv, front, _ = predict(torch.as_tensor(q), P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world, P.joint_types,
                               P.dist, P.camera_mount, P.feature_mount)
    uv = uv.numpy()
    obs = np.isfinite(pixels).all(-1)
    e2 = ((uv - np.nan_to_num(pixels)) ** 2).sum(-1)
    e2 = np.where(front.numpy(), e2, 2 * 100.0 ** 2)
    e2 = np.where(obs, e2, 0.0)
    return e2.sum((0, 2)), 2 * obs.sum((0, 2)).astype(float)


def bic(rss: np.ndarray, N: np.ndarray, model: str) -> np.ndarray:
    """BIC per camera (c,) of ``model`` from its rss (c,) and observed coordinates N (c,)."""
    N = np.maximum(N, 1.0)
    return N * np.log(np.maximum(rss, 1e-300) / N) + len(DIST_MODELS[model]) * np.log(N)


def choose_distortion(P0: Params, start_models: list[str], q: np.ndarray, pixels: np.ndarray,
                      fit: Callable[[Params, DistSpec, int], Params], centre: np.ndarray | None = None,
                      mode: str = "auto", max_iter: int = 40, score_test: bool = True) -> tuple[Params, dict]:
    """The per-camera BIC choice after a stage-c fit ``P0`` whose cameras have ``start_models`` (c names).

    ``fit(P, spec, max_iter) -> P'`` is stage c from P with the distortion ``spec`` (the caller binds the data,
    solver and priors). ``centre`` (c, 8) the prior's centre (the nominal distortion; None: zeros). ``mode``:
    "auto" (the BIC choice), or one model name for every camera (fitted, no choice).
    ``score_test``: the one-step gate before the all-rational refit (``GATE_STEPS``; for a Gauss-Newton
    solver only: one L-BFGS iteration predicts nothing). Returns the chosen fit and
    the report for ``model.meta["distortion"]``: {"mode", "models" (c names), "coefficients" (c, 8),
    "bic" {model: (c,) or None}, "rss" {model: (c,)}, "observations" (c,), "fits" (stage-c fits made)}."""
    c = P0.K.shape[0]
    cen = np.zeros((c, N_DIST)) if centre is None else np.asarray(centre, float)
    base = P0.dist.numpy() if P0.dist is not None else cen.copy()
    report: dict = {"mode": mode, "bic": {}, "rss": {}, "fits": 0}
    if mode != "auto":
        P = fit(P0, DistSpec(base, [mode] * c, cen), max_iter) if mode != "none" or P0.dist is not None else P0
        report["fits"] = int(mode != "none" or P0.dist is not None)
        report["models"] = [mode] * c
        return _finish(P, [mode] * c, report)
    fits: dict[str, Params] = {}
    if len(set(start_models)) == 1:
        fits[start_models[0]] = P0
    rss0, N = camera_rss(P0, q, pixels)
    report["observations"] = N.tolist()
    threshold = len(DIST_MODELS["radial"]) * np.log(np.maximum(N, 1.0))

    def gain_of(P_rat: Params) -> tuple[np.ndarray, np.ndarray]:
        rss_r = camera_rss(P_rat, q, pixels)[0]
        return N * np.log(np.maximum(rss0, 1e-300) / np.maximum(rss_r, 1e-300)), rss_r

    def no_lens(rss_rat: np.ndarray, gate: str) -> tuple[Params, dict]:
        report["rss"] = {"none": rss0.tolist(), "rational": rss_rat.tolist()}
        report["bic"] = {"none": bic(rss0, N, "none").tolist(), "rational": bic(rss_rat, N, "rational").tolist()}
        report["gate"] = gate
        log.info("  distortion: none selected (no camera gains enough with the rational model)")
        return _finish(P0, ["none"] * c, report)

    pinhole_start = set(start_models) == {"none"} and "rational" not in fits
    if pinhole_start and GATE_STEPS and score_test:
        # the score test: a few Gauss-Newton steps from the pinhole optimum with all 8 coefficients free
        # predict the full refit's gain (on data with no lens the problem is close to linear in them); only a
        # gain above GATE_MARGIN x the threshold pays for the converged refit below
        gain1, rss1 = gain_of(fit(P0, DistSpec(base, ["rational"] * c, cen), GATE_STEPS))
        report["fits"] += 1
        report["gate_gain"] = gain1.tolist()
        if not (gain1 > GATE_MARGIN * threshold).any():
            return no_lens(rss1, f"no camera gains {GATE_MARGIN:g} x the radial model's BIC penalty after "
                                 f"{GATE_STEPS} Gauss-Newton step(s) with all 8 coefficients free")
    # the gate: every camera rational, warm from P0
    if "rational" not in fits:
        fits["rational"] = fit(P0, DistSpec(base, ["rational"] * c, cen), max_iter)
        report["fits"] += 1
    gain, rss_rat = gain_of(fits["rational"])
    need = gain > threshold
    if set(start_models) == {"none"} and not need.any():
        return no_lens(rss_rat, "no camera gains the radial model's BIC penalty with all 8 coefficients free")
    for mo in DIST_MODEL_ORDER:
        if mo in fits:
            continue
        if mo == "none":  # the pinhole refit from P0 with the coefficients dropped
            fits[mo] = fit(_with_dist(P0, None, None), DistSpec(np.zeros((c, N_DIST)), ["none"] * c, cen), max_iter)
        else:
            fits[mo] = fit(P0, DistSpec(base, [mo] * c, cen), max_iter)
        report["fits"] += 1
    table = {}
    for mo in DIST_MODEL_ORDER:
        rss = camera_rss(fits[mo], q, pixels)[0]
        report["rss"][mo] = rss.tolist()
        table[mo] = bic(rss, N, mo)
        report["bic"][mo] = table[mo].tolist()
    B = np.stack([table[mo] for mo in DIST_MODEL_ORDER])  # (4, c)
    models = [DIST_MODEL_ORDER[i] for i in B.argmin(0)]
    if len(set(models)) == 1:
        P = fits[models[0]]
    else:  # a mixed choice: one joint fit with each camera's own model, from the fullest fit
        start_d = fits["rational"].dist.numpy() if fits["rational"].dist is not None else base
        P = fit(fits["rational"], DistSpec(start_d, models, cen), max_iter)
        report["fits"] += 1
    log.info(f"  distortion: per camera {', '.join(models)} (BIC)")
    return _finish(P, models, report)


def _with_dist(P: Params, dist, models) -> Params:
    Q = P.clone()
    Q.dist, Q.dist_models = dist, models
    return Q


def _finish(P: Params, models: list[str], report: dict) -> tuple[Params, dict]:
    c = P.K.shape[0]
    d = np.zeros((c, N_DIST)) if P.dist is None else P.dist.detach().numpy().copy()
    for k, mo in enumerate(models):  # coefficients outside a camera's model are zero by construction
        keep = np.zeros(N_DIST, bool)
        keep[list(DIST_MODELS[mo])] = True
        d[k, ~keep] = 0.0
    Q = P.clone()
    Q.dist = torch.as_tensor(d) if d.any() else None
    Q.dist_models = None if set(models) == {"none"} else list(models)
    report["models"] = list(models)
    report["coefficients"] = d.tolist()
    return Q, report
