"""Next-best samples: the joint configurations that most reduce a model's predicted held-out error, and active
collection (learn, suggest, observe, repeat).

Index letters: N candidates, K suggestions, Q workspace configurations, n joints, c cameras, m features,
p parameters, R pixel coordinates of one candidate's predicted-visible features.

Criterion: *expected error* (I-optimal / V-optimal design), not D-optimal. The goal is the held-out pixel error
over the workspace (``learning.accuracy``: predicted ratio = mean_w sqrt(1 + s_w^2 / sigma^2)), which to first
order is the mean predicted variance s_w^2 = tr(C M) / (2 N_vis), M = sum_w J_w^T J_w over the workspace's
predicted-visible coordinates. D-optimality (max log det of the information) weighs every parameter direction
alike, also the ones predictions do not depend on (the valleys where DH entries trade against each other or
against the features), and its ranking depends on the parameters' units (pixels, radians, model units); the
expected error is in pixels where the model will be used.

Greedy sequential selection with rank-R updates: observing candidate x (Jacobian J_x (R, p) over the features
it is predicted to show) changes C to C - C J_x^T G_x^-1 J_x C, G_x = sigma^2 I + J_x C J_x^T (Woodbury), so
the workspace variance drops by gain_x = tr(G_x^-1 J_x C M C J_x^T). Pick the best, update C, repeat K times.

Planning ahead (``plan_select``, ``horizon``): greedy picks are myopic, the best single sample is not the best
first sample of a good set (a sample that measures two things at once loses to two that measure one each).
Active collection plans the next ``HORIZON`` samples together (greedy, then exchange sweeps: each planned
sample replaced by the candidate that adds most to the others while tr(C M) drops) and takes the most
valuable of the plan (the one whose removal would cost the plan most); the next round plans again with the
model learned from it. On the zoo cells (``dvs active-eval``, docs/active.md) planning 4 ahead needs 0.5-1
sample fewer than greedy picks (median to 1.1x the floor); a design optimized as a whole with the model known
in advance (``experiments.active_bound``, docs/active_bound.md) needs 0-1 fewer again.

Candidates (``candidate_pool``): Gaussian draws with the training joints' moments (``core.support``) widened by
``SPREAD``, clipped to the support's widened range (training range + ``core.support.RANGE_MARGIN``) and to the
joint ``limits``; kept when the model predicts >= ``MIN_FEATURES`` features in view in >= min(2, c) cameras and
``accept(q)`` (a safety check, e.g. the end effector inside a box) allows it. With a ``Region`` (home, spread,
limits: where the model will be used, the box random collection around home draws from) both the candidates
and the criterion's workspace are uniform draws of that box that the model predicts in view: the criterion
then weighs the configurations the model will be asked about, not the ones it has already seen (after a few
samples the training joints' support is a small, poorly placed part of the box).

Active collection (``collect_active_on_cell``) starts from ``spread_design``: a few configurations spread over
the box without a model (greedy farthest point, starting from the draw farthest from home), then learns, suggests one
sample, observes, learns again (``collect_active``). On the zoo cells (``dvs active-eval``) a spread start
reaches a given error in fewer samples than a random one, and the suggestions in fewer than either.

Learning rounds (``round_learn``): with 7-8 samples the fresh learner's stage a sometimes lands in a wrong basin
that fits the few samples (a round at 2-4x the floor followed by one at 50-130x held out). A round after the
first therefore also refines the previous round's model on the grown dataset (``learning.refine``: stage c; the
model maps joints to pixels and has no per-sample parameters, so a new sample needs only its joints) and keeps
the fit that explains the data, between two that do the one of lower robust cost on the same pixels; the warm
refit costs a few stage-c iterations, the fresh learner is kept because a poor early model's basin must not
hold every later round.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.hardware.collection import collect
from durablevs.io.dataset import Dataset
from durablevs.learning.accuracy import (
    DEFAULT_TOL,
    DRAWS,
    META_KEY,
    AccuracyState,
    Prediction,
    covariance_from_information,
    pixel_jacobians,
    predict_accuracy,
    predicted_ratio,
    prediction_of,
    prior_information,
    record_prediction,
    state_from_model,
)
from durablevs.learning.learn import learn, with_support, with_uncertainty
from durablevs.learning.refine import refine, warm_refusal
from durablevs.solvers import RobustKernel

log = logging.getLogger(__name__)

SPREAD = 1.2  # candidate draws: the training covariance times SPREAD^2
MIN_FEATURES = 4
CHUNK = 64
ROUND_FITS = ("both", "warm", "fresh")  # collect_active's learners per round (see ``round_learn``)
HORIZON = 4  # active collection plans this many samples ahead (plan_select); dvs active-eval measured it


def candidate_pool(model, state: AccuracyState, pool: int, seed: int = 0, limits: np.ndarray | None = None,
                   accept: Callable | None = None, min_features: int = MIN_FEATURES) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``pool`` safe candidates -> (q (N, n), vis (N, c, m) predicted in view). limits: (n, 2) joint
    limits [lo, hi]; accept: ``accept(q (n,)) -> bool``."""
    sup = state.support
    n = sup.n
    lo, hi = sup.box_lo.copy(), sup.box_hi.copy()
    if limits is not None:
        lim = np.asarray(limits, dtype=np.float64)
        if lim.shape != (n, 2):
            raise DVSError(f"limits must have shape ({n}, 2) [lo, hi] per joint, found {lim.shape}")
        lo, hi = np.maximum(lo, lim[:, 0]), np.minimum(hi, lim[:, 1])
        if (lo > hi).any():
            raise DVSError("the joint limits do not overlap the training joints' range")
    rng = np.random.default_rng(seed)

    def propose(size: int) -> np.ndarray:
        return np.clip(rng.multivariate_normal(sup.mean, sup.cov * SPREAD**2, size=size, method="cholesky"), lo, hi)

    return draws_in_view(model, state, propose, pool, min_features, accept,
                         "no safe candidate shows enough features in the model's predicted views; widen the limits")


def draws_in_view(model, state: AccuracyState, propose: Callable[[int], np.ndarray], count: int,
                  min_features: int = MIN_FEATURES, accept: Callable | None = None,
                  none_seen: str = "no configuration shows enough features in the model's predicted views"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Rejection sampling of configurations the model predicts in view: ``propose(size) -> (size, n)`` draws,
    kept when >= ``min_features`` features are predicted in view in >= min(2, c) cameras and ``accept(q (n,))``
    allows it, at most 20 rounds -> (q (<= count, n), vis (<= count, c, m)); DVSError ``none_seen`` when none."""
    need = min(2, state.P.K.shape[0])
    out_q: list = []
    out_v: list = []
    for _ in range(20):
        z = propose(max(2 * count, 64))
        vis = state.view.visible(state.P, model.predict_np(z), z)
        ok = (vis.sum(-1) >= min_features).sum(-1) >= need
        if accept is not None:
            ok &= np.array([bool(accept(x)) for x in z])
        out_q.extend(z[ok])
        out_v.extend(vis[ok])
        if len(out_q) >= count:
            break
    if not out_q:
        raise DVSError(none_seen)
    return np.array(out_q[:count]), np.array(out_v[:count])


@dataclass
class Region:
    """Where the model will be used and samples may be taken: joints uniform in home +- spread (n,) (the box that
    random collection around home draws from), clipped to ``limits`` (n, 2) [lo, hi] when given. ``draw`` keeps
    the configurations where the model predicts >= ``min_features`` features in view in >= min(2, c) cameras
    (the held-out samples of a cell are the ones its cameras see)."""

    home: np.ndarray
    spread: np.ndarray
    limits: np.ndarray | None = None
    min_features: int = MIN_FEATURES

    def __post_init__(self):
        self.home = np.asarray(self.home, dtype=np.float64).reshape(-1)
        self.spread = np.broadcast_to(np.asarray(self.spread, dtype=np.float64), self.home.shape).copy()
        if self.limits is not None:
            self.limits = np.asarray(self.limits, dtype=np.float64)
            if self.limits.shape != (len(self.home), 2):
                raise DVSError(f"limits must have shape ({len(self.home)}, 2) [lo, hi] per joint, found "
                               f"{self.limits.shape}")

    def draw(self, model, state: AccuracyState, count: int, rng: np.random.Generator,
             accept: Callable | None = None) -> np.ndarray:
        """(<= count, n) configurations of the region predicted in view (DVSError when none is)."""
        return self.draw_in_view(model, state, count, rng, accept)[0]

    def draw_in_view(self, model, state: AccuracyState, count: int, rng: np.random.Generator,
                     accept: Callable | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``draw`` with the predicted view: (q (<= count, n), vis (<= count, c, m))."""
        n = len(self.home)
        if state.P.dh.shape[0] != n:
            raise DVSError(f"the region has {n} joints, the model {state.P.dh.shape[0]}")

        def propose(size: int) -> np.ndarray:
            z = self.home + rng.uniform(-1.0, 1.0, (size, n)) * self.spread
            return z if self.limits is None else np.clip(z, self.limits[:, 0], self.limits[:, 1])

        return draws_in_view(model, state, propose, count, self.min_features, accept,
                             "no configuration of the region shows enough features in the model's predicted views")


def spread_design(region: Region, count: int, seen: Callable, seed: int = 0, draws: int = 400) -> np.ndarray:
    """A model-free start: ``count`` configurations of the region spread out in joint space (greedy farthest
    point over ``draws`` uniform draws, distances in units of each joint's spread, the first one the draw
    farthest from home: the start leans on the box's edges, where a sample says most about the kinematics; the
    order they are visited in does not matter to learning). ``seen(q (n,)) -> bool`` says whether the cameras
    see the features there (move and detect; a configuration where they do not is skipped, as random collection
    skips it). -> (count, n); DVSError when fewer than count draws are seen."""
    rng = np.random.default_rng(seed)
    n = len(region.home)
    z = region.home + rng.uniform(-1.0, 1.0, (draws, n)) * region.spread
    if region.limits is not None:
        z = np.clip(z, region.limits[:, 0], region.limits[:, 1])
    u = (z - region.home) / np.where(region.spread > 0, region.spread, 1.0)
    left = np.ones(draws, bool)
    dist = np.linalg.norm(u, axis=1)  # first pick: the draw farthest from home
    chosen: list[int] = []
    while len(chosen) < count and left.any():
        i = int(np.argmax(np.where(left, dist, -np.inf)))
        left[i] = False
        if not seen(z[i]):
            continue
        d_i = np.linalg.norm(u - u[i], axis=1)
        dist = d_i if not chosen else np.minimum(dist, d_i)
        chosen.append(i)
    if len(chosen) < count:
        raise DVSError(f"only {len(chosen)} of {draws} configurations of the region are seen; need {count}")
    return z[chosen]


def _update(C: np.ndarray, J: np.ndarray, sigma2: float) -> np.ndarray:
    """C (p, p) after observing one sample with Jacobian J (R, p) (Woodbury, rank R)."""
    B = J @ C
    G = sigma2 * np.eye(len(J)) + B @ J.T
    C = C - B.T @ np.linalg.solve(G, B)
    return 0.5 * (C + C.T)


def _observed(C: np.ndarray, Jc: np.ndarray, idx, sigma2: float) -> np.ndarray:
    """C (p, p) after observing the candidates ``idx`` of Jc (N, R, p) in turn (``_update``)."""
    for j in idx:
        C = _update(C, Jc[j], sigma2)
    return C


def greedy_select(C: np.ndarray, M: np.ndarray, Jc: np.ndarray, sigma2: float,
                  k: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Sequential greedy expected-error design. C (p, p) parameter covariance, M (p, p) workspace matrix
    (sum of J_w^T J_w), Jc (N, R, p) candidate Jacobians (rows not observed zero), sigma2 the noise variance.
    Each step picks the candidate with the largest gain tr(G^-1 J C M C J^T), G = sigma2 I + J C J^T, and
    updates C <- C - C J^T G^-1 J C. Returns (chosen indices (K,), gains (K,) in px^2, the final C)."""
    N, R = Jc.shape[:2]
    eye = np.eye(R)
    step = max(1, int(2e7 // max(R * R, 1)))  # candidates per batch: G, A are (step, R, R)

    def gains_of(Cm: np.ndarray, idx: slice) -> np.ndarray:
        B = Jc[idx] @ Cm  # (b, R, p)
        G = sigma2 * eye + B @ Jc[idx].transpose(0, 2, 1)
        A = (B @ M) @ B.transpose(0, 2, 1)
        return np.einsum("nrr->n", np.linalg.solve(G, A))

    chosen: list[int] = []
    gains: list[float] = []
    for _ in range(min(k, N)):
        gain = np.concatenate([gains_of(C, slice(s, s + step)) for s in range(0, N, step)])
        gain[chosen] = -np.inf
        i = int(np.argmax(gain))
        chosen.append(i)
        gains.append(float(gain[i]))
        C = _update(C, Jc[i], sigma2)
    return chosen, np.array(gains), C


def plan_select(C: np.ndarray, M: np.ndarray, Jc: np.ndarray, sigma2: float, k: int, horizon: int = 1,
                sweeps: int = 3) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Expected-error design of the next ``horizon`` samples together, returning the k of them to take now.
    C, M, Jc, sigma2 as in ``greedy_select``. The plan of H = max(k, horizon) candidates starts from the
    greedy one and is improved by exchange sweeps (each planned sample in turn replaced by the candidate that
    adds most to the others, kept when the plan's workspace variance tr(C M) drops; at most ``sweeps``
    passes, stopping at the first without a change). Greedy picks are myopic: the first is the best single
    sample, not the best first sample of a good set of H (with few samples learned, the sets differ).
    Returns (the k chosen indices, most valuable first: the ones whose removal from the plan would cost most,
    their values in px^2, the C after observing the chosen)."""
    H = min(max(k, horizon), Jc.shape[0])
    plan, _, _ = greedy_select(C, M, Jc, sigma2, H)
    if H > 1:
        for _ in range(sweeps):
            changed = False
            for i in range(H):
                rest = plan[:i] + plan[i + 1:]
                Cr = _observed(C, Jc, rest, sigma2)
                masked = Jc.copy()
                masked[rest] = 0.0  # a candidate already planned adds nothing
                best, _, _ = greedy_select(Cr, M, masked, sigma2, 1)
                if best[0] != plan[i]:
                    old = np.trace(_update(Cr, Jc[plan[i]], sigma2) @ M)
                    new = np.trace(_update(Cr, Jc[best[0]], sigma2) @ M)
                    if new < old * (1.0 - 1e-9):
                        plan[i] = best[0]
                        changed = True
            if not changed:
                break
    total = np.trace(_observed(C, Jc, plan, sigma2) @ M)
    # what the plan loses without sample i
    value = [np.trace(_observed(C, Jc, plan[:i] + plan[i + 1:], sigma2) @ M) - total for i in range(H)]
    order = np.argsort(value)[::-1][:k]
    chosen = [plan[i] for i in order]
    return chosen, np.array([value[i] for i in order]), _observed(C, Jc, chosen, sigma2)


@dataclass
class Suggestion:
    """``joints`` (K, n) in the order chosen; ``gains`` (K,) the predicted workspace variance each removes
    (px^2, summed over coordinates; planned ahead: what the plan would lose without it); predicted ratio
    before / after (assuming each suggested sample shows the features predicted in view); ``pool`` candidates
    considered; ``reason``: one line."""

    joints: np.ndarray
    gains: np.ndarray
    ratio_before: float
    ratio_after: float
    pool: int
    reason: str = ""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"k": int(len(self.joints)), "pool": self.pool, "ratio_before": self.ratio_before,
                "ratio_after": self.ratio_after, "gains": self.gains.tolist(), "reason": self.reason}


def suggest(model, k: int = 5, pool: int = 500, seed: int = 0, state: AccuracyState | None = None,
            limits: np.ndarray | None = None, accept: Callable | None = None, draws: int = DRAWS,
            region: Region | None = None, horizon: int = 1, priors: bool = False) -> Suggestion:
    """The K configurations (greedy, expected-error criterion) that most reduce the predicted held-out error of
    ``model`` (its ``meta["predicted"]``, written by learning, unless ``state`` is given). region: where the
    model will be used and the robot may go (``Region``); default: around the training joints. horizon: plan
    the next max(k, horizon) samples together and return the k most valuable (``plan_select``); 1: greedy.
    priors: add the information of learning's priors (``learning.accuracy.prior_information``) to the
    samples' (the stored prediction counts the samples only)."""
    if k < 1 or pool < 1 or horizon < 1:
        raise DVSError(f"k, pool and horizon must be >= 1, found k={k}, pool={pool}, horizon={horizon}")
    state = state_from_model(model) if state is None else state
    sigma2 = state.sigma**2
    if region is None:
        qw = state.workspace(draws, seed + 1)
    else:
        qw = region.draw(model, state, draws, np.random.default_rng(seed + 1))
    Jw, visw = state.workspace_jacobians(qw, model)
    Jw = Jw.reshape(-1, Jw.shape[-1])
    n_vis = max(int(visw.sum()), 1)
    M = Jw.T @ Jw
    if priors:
        C = covariance_from_information(state.H + prior_information(state.P, model.image_size), state.mask,
                                        state.sigma)
    else:
        C = state.covariance
    if region is None:
        qc, visc = candidate_pool(model, state, pool, seed, limits, accept)
    else:
        qc, visc = region.draw_in_view(model, state, pool, np.random.default_rng(seed), accept)
    N = len(qc)
    Jc = np.concatenate([pixel_jacobians(state.P, qc[s:s + CHUNK]) for s in range(0, N, CHUNK)])
    Jc = (Jc * visc[..., None, None]).reshape(N, -1, Jc.shape[-1])  # (N, R_full, p), invisible rows zero

    def ratio_of(Cm: np.ndarray) -> float:
        s2 = ((Jw @ Cm) * Jw).sum(-1).reshape(-1, 2).sum(-1) / 2.0
        return predicted_ratio(s2[visw.reshape(-1)], state.sigma)

    before = ratio_of(C)
    if horizon > 1:
        chosen, gains, C = plan_select(C, M, Jc, sigma2, k, horizon)
    else:
        chosen, gains, C = greedy_select(C, M, Jc, sigma2, k)
    gains = gains / n_vis
    after = ratio_of(C)
    reason = (f"{len(chosen)} of {N} safe candidates: predicted held-out ratio {before:.3f} -> {after:.3f} "
              f"(expected-error criterion)")
    return Suggestion(qc[chosen], gains, before, after, N, reason)


@dataclass
class ActiveResult:
    """``dataset`` (all samples collected), ``model`` (the last one learned), ``prediction`` (its predicted
    accuracy), ``rounds``: [{samples, predicted_ratio, explains}] per learning round, ``stopped``: the stopping
    rule was met (else the sample budget ran out), ``reason``."""

    dataset: Dataset
    model: object
    prediction: Prediction
    rounds: list
    stopped: bool
    reason: str


def robust_cost(model, ds: Dataset, robust: str = "huber", robust_scale: float = 3.0) -> float:
    """The robust cost sum_o rho(|pred_o - pixels_o|) of ``model`` on ``ds`` over the observed features (the
    learner's kernel, ``solvers.RobustKernel``; no priors): the same number for any two models of one dataset.
    A prediction behind a camera counts as a residual of 10^3 px."""
    assert ds.joints is not None and ds.pixels is not None
    obs = np.isfinite(ds.pixels).all(-1)
    e = np.linalg.norm(model.predict_np(ds.joints) - ds.pixels, axis=-1)[obs]
    e = np.where(np.isfinite(e), e, 1e3)
    return float(RobustKernel(robust, robust_scale).rho(torch.as_tensor(e)).sum())


def round_learn(ds: Dataset, prev, seed: int = 0, learn_kw: dict | None = None, how: str = "both"):
    """One learning round of active collection on ``ds`` (the previous round's samples plus the new ones),
    ``prev`` the previous round's LearnResult (None: the first round). Returns (LearnResult, info).

    ``how``: "fresh": ``learn`` afresh (every stage, every start); "warm": stage c from ``prev``'s model on
    the grown dataset (``learning.refine``: the model maps joints to pixels, it has no per-sample parameters,
    so a new sample needs nothing but its joints), the fresh learner when the warm fit is refused
    (``warm_refusal``) or does not explain the data; "both": both, and the one that explains the data, between
    two that do (or two that do not) the one of lower robust cost (``robust_cost``) on the same pixels. A few
    samples can hold the fresh learner's stage a in a wrong basin that a round later fits the data as well as
    the right one; the previous round's model starts stage c in the right one.
    info: {"learner": "warm" / "fresh", "warm_cost", "fresh_cost" (None where not run), "reason"}."""
    kw = dict(learn_kw or {})
    info: dict = {"learner": "fresh", "warm_cost": None, "fresh_cost": None, "reason": ""}
    robust, scale = kw.get("robust", "huber"), kw.get("robust_scale", 3.0)
    warm = None
    if prev is not None and how != "fresh":
        why = warm_refusal(prev, kw.get("method", "dvs"), kw.get("snap_structure"))
        if why is None:
            try:
                opts = {o: kw[o] for o in ("robust", "robust_scale", "max_iter", "intrinsics_prior", "marker_prior",
                                           "noise_px") if o in kw}
                warm = refine(ds, prev, **opts)
                warm = with_uncertainty(with_support(warm, ds.joints), ds, ds.joints)
                info["warm_cost"] = robust_cost(warm.model, ds, robust, scale)
            except Exception as ex:  # a failed warm fit leaves the fresh learner
                warm, why = None, f"warm refit failed: {type(ex).__name__}: {ex}"[:200]
        info["reason"] = why or ""
    warm_ok = warm is not None and warm.fit is not None and bool(warm.fit.explains)
    if warm is not None and how == "warm" and warm_ok:
        info.update(learner="warm", reason="the warm refit explains the data")
        return warm, info
    fresh = learn(ds, seed=seed, **kw)
    info["fresh_cost"] = robust_cost(fresh.model, ds, robust, scale)
    if warm is None:
        return fresh, info
    fresh_ok = fresh.fit is None or bool(fresh.fit.explains)
    if how == "warm":
        info["reason"] = "the warm refit does not explain the data"
        return fresh, info
    if (warm_ok, -info["warm_cost"]) > (fresh_ok, -info["fresh_cost"]):
        info.update(learner="warm", reason=("only the warm fit explains the data" if warm_ok and not fresh_ok else
                                            "lower robust cost"))
        return warm, info
    info["reason"] = ("only the fresh fit explains the data" if fresh_ok and not warm_ok else
                      "lower or equal robust cost")
    return fresh, info


def collect_active(observe: Callable, initial: Dataset, k: int = 2, tol: float = DEFAULT_TOL,
                   max_samples: int = 60, pool: int = 300, seed: int = 0, limits: np.ndarray | None = None,
                   accept: Callable | None = None, min_samples: int = 0, learn_kw: dict | None = None,
                   on_round: Callable | None = None, region: Region | None = None,
                   horizon: int = HORIZON, fits: str = "both") -> ActiveResult:
    """Active collection: learn from ``initial`` (a few random samples, with joints), then repeat: suggest k
    samples, ``observe(q (k, n)) -> pixels (k, c, m, 2)`` (move there and detect), learn again, until the
    predicted held-out error is within ``tol`` of the noise floor (``Prediction.good_enough``; not before
    ``min_samples``) or ``max_samples`` are spent. on_round(round dict, model) after each learning round.
    fits: how a round after the first learns (``round_learn``: "both" warm from the previous round's model and
    fresh, the better fit taken; "warm"; "fresh"); each round's dict says which was taken ("learner")."""
    if initial.joints is None or initial.pixels is None:
        raise DVSError("active collection needs the initial samples' 'joints' and 'pixels'")
    if fits not in ROUND_FITS:
        raise DVSError(f"fits must be one of {', '.join(ROUND_FITS)}, found {fits!r}")
    ds = initial
    rounds: list = []
    prev = None
    while True:
        assert ds.joints is not None and ds.pixels is not None
        res, how = round_learn(ds, prev, seed, learn_kw, fits)
        prev = res
        if META_KEY not in res.model.meta:  # learning records it; a method that does not
            record_prediction(res.model, ds.joints, np.asarray(np.isfinite(ds.pixels).all(-1)), seed=seed)
        pred = prediction_of(res.model)
        explains = res.fit is None or bool(res.fit.explains)
        r = {"samples": int(ds.T), "predicted_ratio": pred.ratio, "predicted_heldout_px": pred.heldout_px,
             "explains": explains, **how}
        rounds.append(r)
        if on_round is not None:
            on_round(r, res.model)
        log.info(f"active: {ds.T} samples, predicted ratio {pred.ratio:.3f} ({how['learner']} fit)")
        if explains and pred.good_enough(tol) and ds.T >= min_samples:
            return ActiveResult(ds, res.model, pred, rounds, True,
                                f"predicted held-out error {pred.ratio:.3f} x the floor after {ds.T} samples")
        if ds.T >= max_samples:
            return ActiveResult(ds, res.model, pred, rounds, False,
                                f"sample budget {max_samples} spent; predicted ratio {pred.ratio:.3f}")
        kk = min(k, max_samples - ds.T)
        sug = suggest(res.model, kk, pool, seed + ds.T, limits=limits, accept=accept, region=region,
                      horizon=min(horizon, max_samples - ds.T))
        px = np.asarray(observe(sug.joints), dtype=np.float64)
        if px.shape != (len(sug.joints),) + ds.pixels.shape[1:]:
            raise DVSError(f"observe must return pixels of shape {(len(sug.joints),) + ds.pixels.shape[1:]}, "
                           f"found {px.shape}")
        ds = extended(ds, sug.joints, px)


def collect_active_on_cell(cell, max_samples: int, initial: int = 6, k: int = 1, tol: float = DEFAULT_TOL,
                           seed: int = 0, home=None, spread=0.3, on_sample: Callable | None = None,
                           on_round: Callable | None = None, pool: int = 300, start: str = "spread",
                           max_tries: int = 200, horizon: int = HORIZON) -> ActiveResult:
    """``collect_active`` on a ``durablevs.hardware.interfaces.Cell``: ``initial`` configurations around home
    (start "spread": ``spread_design`` over home +- spread, a configuration where fewer than min(2, c) cameras
    see >= MIN_FEATURES features skipped; "random": ``hardware.collection.collect``), then suggested ones over
    the same box (``Region``, within ``cell.joint_limits`` when it has them) until the stopping rule or
    ``max_samples``. on_sample(t, q, pixels) for every kept sample (truth, images)."""
    if not 1 <= initial <= max_samples:
        raise DVSError(f"the initial random samples must be between 1 and the budget {max_samples}, found {initial}")
    if start not in ("spread", "random"):
        raise DVSError(f"start must be 'spread' or 'random', found {start!r}")
    n = int(cell.n_joints)
    home = getattr(cell, "home", None) if home is None else home
    home = cell.read_joints() if home is None else home
    if home is None:
        raise DVSError("no home configuration: pass home=(n,) joints (the robot has no encoders to read it from)")
    lim = getattr(cell, "joint_limits", None)
    region = Region(np.asarray(home, float).reshape(n), spread, None if lim is None else np.asarray(lim, float))
    size = getattr(cell, "image_size", None)
    K_nom = getattr(cell, "nominal_intrinsics", None)
    count = [0]

    def observe(q: np.ndarray) -> np.ndarray:
        out = []
        for x in q:
            cell.command_joints(x)
            pix = np.asarray(cell.observe(), dtype=np.float64)
            if on_sample is not None:
                on_sample(count[0], x, pix)
            count[0] += 1
            out.append(pix)
        return np.stack(out)

    if start == "random":
        got = collect(cell, initial, home=region.home, spread=region.spread, seed=seed, on_sample=on_sample)
        q0, px0 = got.joints, got.pixels
        count[0] = initial
    else:
        kept: dict = {}

        def seen(q: np.ndarray) -> bool:
            cell.command_joints(q)
            pix = np.asarray(cell.observe(), dtype=np.float64)
            seen_cams = (np.isfinite(pix).all(-1).sum(-1) >= MIN_FEATURES).sum()
            if seen_cams < min(2, pix.shape[0]):
                return False
            if on_sample is not None:  # the robot is there now (a simulator's truth is read in on_sample)
                on_sample(len(kept), q, pix)
            kept[q.tobytes()] = pix
            return True

        q0 = spread_design(region, initial, seen, seed=seed, draws=max(max_tries, 4 * initial))
        px0 = np.stack([kept[q.tobytes()] for q in q0])
        count[0] = initial
    ds = Dataset(q0, px0, None if size is None else np.asarray(size, float),
                 None if K_nom is None else np.asarray(K_nom, float), np.diff(q0, axis=0))
    return collect_active(observe, ds, k=k, tol=tol, max_samples=max_samples, pool=pool, seed=seed,
                          limits=region.limits, on_round=on_round, region=region, horizon=horizon)


def extended(ds: Dataset, q: np.ndarray, pixels: np.ndarray) -> Dataset:
    """ds with samples q (K, n), pixels (K, c, m, 2) appended (actions recomputed from the joints)."""
    assert ds.joints is not None
    qq = np.concatenate([ds.joints, q])
    return replace(ds, joints=qq, pixels=np.concatenate([ds.pixels, pixels]), actions=np.diff(qq, axis=0),
                   extra={})


__all__ = ["ActiveResult", "Suggestion", "candidate_pool", "collect_active", "predict_accuracy", "suggest"]
