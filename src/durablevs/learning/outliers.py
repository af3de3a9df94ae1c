"""Wrong detections: find the observations a fitted model cannot explain, exclude them and refit (issue 16,
item 3).

Index letters: T samples, c cameras, m features (K = m / 4 markers of 4 corners when m is a multiple of 4).

Marker detectors return a few wrong corners (a refinement that slid onto a neighbouring edge, a half-hidden
marker whose corners sit on the occluder's edge) and sometimes a wrong marker (two ids swapped, an orientation
misread): the latter moves all 4 corners of the marker together. Huber weights bound their pull on the fit but
do not remove it, and the goodness-of-fit verdict counts them against the model. So learning iterates:

1. fit (``learning.from_joints``);
2. per camera, the robust residual scale ``sigma`` (1.4826 x MAD of the residual coordinates, unmoved by a
   minority of outliers, floored at ``MIN_SIGMA_PX``);
3. per-observation test: a 2-D residual longer than ``OBS_SIGMAS`` sigmas is wrong. For Gaussian noise
   |r|^2 / sigma^2 is chi-square with 2 degrees of freedom, P(|r| > k sigma) = exp(-k^2 / 2): 4e-5 at 4.5, about
   0.2 false flags in a 50-sample, 2-camera, 12-feature dataset; and in both tests a residual must also be
   longer than ``MIN_WRONG_PX`` (real detectors' tails are heavier than a Gaussian's);
4. per-marker test: a marker (one sample, one camera) with at least ``MARKER_MIN_CORNERS`` of its 4 corners
   beyond ``MARKER_SIGMAS`` sigmas is a wrong marker (swapped id, misread orientation): all 4 are excluded;
5. refit on the pixels with the excluded observations set to NaN, and test every observation again (an
   excluded one may come back) until the mask stops changing (at most ``MAX_ROUNDS`` refits). The refit is
   the caller's: ``learning.learn`` refits warm (stage c from the previous round's model, ``learning.refine``)
   and runs the whole learner only when that does not explain the data or the previous fit was poor.

A model that is wrong everywhere (shuffled joints) has a large robust scale, so it flags few observations and
its verdict stays poor; if the tests would exclude more than ``MAX_EXCLUDED_SHARE`` of the observations the
exclusion stops and the verdict says so: beyond that the model, not the detector, is what is wrong. Exclusion
also stops ("hopeless") when a refit (round 1 on, the learner's alternative starts included) still leaves a
camera's robust scale above ``hopeless_px``: removing the tails beyond ``OBS_SIGMAS`` sigmas of a fit that far
off cannot bring it to the detector's noise, and each further round would refit the whole learner for nothing
(shuffled joints: 4 fits -> 2).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from durablevs.core.metrics import robust_scale

log = logging.getLogger(__name__)

OBS_SIGMAS = 4.5
MARKER_SIGMAS = 3.0
MARKER_MIN_CORNERS = 3
MIN_SIGMA_PX = 0.05  # a floor of the robust scale (noise-free synthetic data would flag rounding)
MIN_WRONG_PX = 2.0  # a detection within this many pixels of the prediction is never called wrong: real corner
# detectors have heavier tails than a Gaussian (rendered ArUco corners: p95 0.6 px, max 5 px at a 0.3 px
# scale), and excluding that tail shrinks the learned noise, which makes the online change test raise false
# alarms; the wrong detections this module is for move corners by 5 px or more
MAX_ROUNDS = 3
MAX_EXCLUDED_SHARE = 0.30
HOPELESS_FACTOR = 4.0  # learning.learn stops the rounds at this many times the verdict's largest robust scale


@dataclass
class OutlierTest:
    """The tests of one fit. ``mask`` (T, c, m) bool: observations judged wrong; ``sigma_px`` (c,): the robust
    residual scale per camera; ``by_observation`` / ``by_marker`` (T, c, m): which test flagged each."""

    mask: np.ndarray
    sigma_px: np.ndarray
    by_observation: np.ndarray
    by_marker: np.ndarray


def flag_outliers(pred: np.ndarray, pixels: np.ndarray, obs_sigmas: float = OBS_SIGMAS,
                  marker_sigmas: float = MARKER_SIGMAS, marker_min_corners: int = MARKER_MIN_CORNERS
                  ) -> OutlierTest:
    """The per-observation and per-marker tests (module docstring, steps 2-4) of predicted pixels ``pred``
    (T, c, m, 2) (NaN: behind a camera) against observed ``pixels`` (T, c, m, 2) (NaN: not observed).
    An observation predicted behind its camera is not judged here (the verdict counts it)."""
    T, c, m, _ = pixels.shape
    r = pred - pixels
    ok = np.isfinite(r).all(-1)  # (T, c, m) observed and predicted
    sigma = np.full(c, np.nan)
    z = np.zeros((T, c, m))
    dist = np.where(ok, np.linalg.norm(np.nan_to_num(r), axis=-1), 0.0)  # (T, c, m) pixels
    far = dist > MIN_WRONG_PX
    for k in range(c):
        rk = r[:, k][ok[:, k]]
        s = robust_scale(rk) if len(rk) else float("nan")
        sigma[k] = max(s, MIN_SIGMA_PX) if np.isfinite(s) else MIN_SIGMA_PX
        z[:, k] = np.where(ok[:, k], np.linalg.norm(np.nan_to_num(r[:, k]), axis=-1) / sigma[k], 0.0)
    by_obs = ok & far & (z > obs_sigmas)
    by_marker = np.zeros_like(by_obs)
    if m % 4 == 0:
        zk = z.reshape(T, c, m // 4, 4)
        okk = ok.reshape(T, c, m // 4, 4)
        bad = ((zk > marker_sigmas) & okk & far.reshape(T, c, m // 4, 4)).sum(-1) >= marker_min_corners  # (T, c, K)
        by_marker = np.repeat(bad, 4, axis=-1) & ok
    return OutlierTest(by_obs | by_marker, sigma, by_obs, by_marker)


@dataclass
class OutlierReport:
    """What exclusion did: ``mask`` (T, c, m) the observations excluded; ``rounds`` refits; ``sigma_px`` per
    camera at the last test; ``stopped`` why it stopped ("stable", "max_rounds", "too_many", "hopeless")."""

    mask: np.ndarray
    rounds: int
    sigma_px: list
    stopped: str
    history: list = field(default_factory=list)  # excluded count after each test
    # per refit, filled by the caller (``learning.learn``): {"round", "path": "warm" / "full", "reason"}
    refits: list = field(default_factory=list)

    def to_dict(self) -> dict:
        per_cam = self.mask.sum((0, 2))
        return {"excluded": int(self.mask.sum()), "per_camera": [int(x) for x in per_cam],
                "rounds": self.rounds, "sigma_px": self.sigma_px, "refits": self.refits,
                "warm": sum(r.get("path") == "warm" for r in self.refits),
                "stopped": self.stopped, "history": self.history, "obs_sigmas": OBS_SIGMAS,
                "marker_sigmas": MARKER_SIGMAS, "max_excluded_share": MAX_EXCLUDED_SHARE}


def masked(pixels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """pixels (T, c, m, 2) with the observations of ``mask`` (T, c, m) set to NaN (a copy)."""
    out = pixels.copy()
    out[mask] = np.nan
    return out


def exclude_outliers(pixels: np.ndarray, fit: Callable[[np.ndarray, int], tuple[np.ndarray, object]],
                     max_rounds: int = MAX_ROUNDS, hopeless_px: float = float("inf")
                     ) -> tuple[object, OutlierReport]:
    """Iterate fit / test / exclude / refit (module docstring). ``pixels`` (T, c, m, 2) the raw observations;
    ``fit(pixels_used, round) -> (pred (T, c, m, 2), result)`` fits a model to ``pixels_used`` (round 0: the
    raw ones) and predicts every observation. ``hopeless_px``: stop after a refit that leaves a camera's robust
    scale above this (pixels). Returns the last accepted fit's result and the report."""
    obs = np.isfinite(pixels).all(-1)
    n_obs = max(1, int(obs.sum()))
    pred, res = fit(pixels, 0)
    mask = np.zeros(obs.shape, bool)
    history: list = []
    stopped = "max_rounds"
    rounds = 0
    sigma: list = []
    for rnd in range(1, max_rounds + 2):
        test = flag_outliers(pred, pixels)
        sigma = [float(s) for s in test.sigma_px]
        history.append(int(test.mask.sum()))
        if test.mask.sum() > MAX_EXCLUDED_SHARE * n_obs:
            stopped = "too_many"
            log.info(f"  outliers: the tests would exclude {int(test.mask.sum())} of {n_obs} observations "
                     f"(> {100 * MAX_EXCLUDED_SHARE:.0f}%): the model, not the detections, is wrong; kept the fit")
            break
        if rnd > 1 and max(sigma) > hopeless_px:
            stopped = "hopeless"
            log.info(f"  outliers: robust scale {max(sigma):.3g} px after refitting (> {hopeless_px:.3g} px): "
                     "no exclusion of tails can explain the rest; kept the fit")
            break
        if np.array_equal(test.mask, mask):
            stopped = "stable"
            break
        if rnd > max_rounds:
            break
        mask = test.mask
        log.info(f"  outliers: round {rnd}: {int(mask.sum())} of {n_obs} observations excluded "
                 f"({int(test.by_marker.sum())} as whole markers); robust scale "
                 + ", ".join(f"{s:.3g}" for s in sigma) + " px; refitting")
        pred, res = fit(masked(pixels, mask), rnd)
        rounds = rnd
    return res, OutlierReport(mask, rounds, sigma, stopped, history)
