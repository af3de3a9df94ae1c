"""Predicted accuracy of a learned model, from the Gauss-Newton covariance of its parameters.

Index letters: T training samples, Q workspace configurations, n joints, m features, c cameras, p parameters
(6 base + 4n DH + 3m features + 10c cameras, in that order; ``parameter_names``), R = c m 2 pixel residuals.

Noise model: each observed pixel coordinate = truth + N(0, sigma^2), sigma the fitted noise level
(``model.meta["noise_sigma_px"]``: the training residual corrected for the fitted degrees of freedom). Near the
optimum the learned parameters are off by e ~ N(0, C), C = sigma^2 H^+ with H = sum_t J_t^T J_t over the
training observations (``information``; accumulated over chunks of samples, never one (T R, p) matrix), the
gauge fixed as learning fixes it (base pose held, the DH entries of ``core.gauge.dh_free_mask``) and the
remaining scale gauge projected out (pseudo-inverse, relative cut ``core.covariance.GAUGE_RCOND``).

Held-out error, defined as the zoo evaluation defines it (``experiments.zoo_eval.run_cell``): the mean, over the
observed features of held-out samples drawn like the training ones, of the Euclidean pixel distance between the
model's prediction and the (noisy) observation; the *floor* is the same mean for a perfect model, i.e. the mean
|noise| = sigma sqrt(pi / 2) (a 2-D Gaussian's mean radius); the *ratio* is error / floor (zoo: ratio <= 1.05
passes). Prediction minus observation is (model error) + (noise), 2-D Gaussian with covariance
sigma^2 I + J_w C J_w^T; with s_w^2 = tr(J_w C J_w^T) / 2 its mean length is ~ sqrt(pi / 2) sqrt(sigma^2 + s_w^2)
(exact when isotropic), so

    held-out error = mean_w sqrt(pi / 2) sqrt(sigma^2 + s_w^2),  ratio = mean_w sqrt(1 + s_w^2 / sigma^2)

over workspace configurations w drawn like new samples (``heldout_draws``: uniform over the training joints'
range, widened by the expected shortfall of T draws' min and max) and the features predicted in view there
(``ViewModel``). It counts only the variance of the parameters: a
model stuck in a wrong minimum or missing a physical effect is not seen by it (the fit verdict is).

Weakly determined parameters: knowing parameter i exactly would lower C by C e_i e_i^T C / C_ii (Gaussian
conditioning), so the workspace prediction variance by (C M C)_ii / C_ii, M the sum of J_w^T J_w over the
predicted-visible coordinates. A parameter whose value of knowing exceeds (``WEAK_REL`` sigma)^2 per coordinate
is listed, per module (base, joint i, marker g, camera k). (Marginal variances would flag the pairs that trade
against each other, a camera's translation and rotation, whose sum the data pin down.)

Stopping rule (``good_enough``): the predicted ratio is within ``tol`` of 1 (default 10 %).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from durablevs.core.covariance import GAUGE_RCOND, prediction_std
from durablevs.core.errors import DVSError
from durablevs.core.gauge import dh_free_mask
from durablevs.core.jacobians import full_model_jacobians
from durablevs.core.model import Params, fk
from durablevs.core.residuals import intrinsics_prior_weights, square_marker_residual
from durablevs.core.support import JointSupport, model_support

META_KEY = "predicted"  # model.meta key
GROUPS = ("T_world_base", "dh", "p_ee", "K", "T_cam_world")
CHUNK = 32  # samples per Jacobian chunk (memory: CHUNK x R x p floats)
DRAWS = 200  # workspace configurations
WEAK_REL = 0.25  # a parameter is weak when knowing it would remove > (WEAK_REL sigma)^2 of prediction variance
MEAN_RADIUS = float(np.sqrt(np.pi / 2.0))  # E|x| / sigma for x ~ N(0, sigma^2 I_2)
VIEW_QUANTILE = 0.02  # the facing limit: this quantile of the training observations' cos(view angle)
DEFAULT_TOL = 0.10


def parameter_names(n: int, m: int, c: int) -> list[str]:
    """The p names in the order of ``pixel_jacobians``' columns."""
    out = [f"base.{a}" for a in ("tx", "ty", "tz", "rx", "ry", "rz")]
    out += [f"joint{i}.{a}" for i in range(n) for a in ("theta", "d", "a", "alpha")]
    out += [f"feature{j}.{a}" for j in range(m) for a in "xyz"]
    out += [f"camera{k}.{a}" for k in range(c) for a in ("fx", "fy", "cx", "cy")]
    out += [f"camera{k}.pose_{a}" for k in range(c) for a in ("tx", "ty", "tz", "rx", "ry", "rz")]
    return out


def free_mask(P: Params, base_fixed: bool = True) -> np.ndarray:
    """(p,) bool: the parameters learning frees (the gauge-held ones False)."""
    n, m, c = P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]
    dh_free = dh_free_mask(n, P.joint_types, P.dh).numpy().reshape(-1)
    return np.concatenate([np.full(6, not base_fixed), dh_free, np.ones(3 * m, bool), np.ones(10 * c, bool)])


def pixel_jacobians(P: Params, q: np.ndarray) -> np.ndarray:
    """q (T, n) -> (T, c, m, 2, p): d pixel / d parameter of every feature (seen or not), float64."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, P.dh.shape[0])
    m, c = P.p_ee.shape[0], P.K.shape[0]
    with torch.no_grad():
        J = full_model_jacobians(torch.as_tensor(q), P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world,
                                 torch.ones(len(q), c, m, dtype=torch.float64), P.joint_types,
                                 camera_mount=P.camera_mount, feature_mount=P.feature_mount)
        return torch.cat([J[k].flatten(2) for k in GROUPS], -1).numpy().reshape(len(q), c, m, 2, -1)


def information(P: Params, q: np.ndarray, obs: np.ndarray, chunk: int = CHUNK) -> np.ndarray:
    """q (T, n), obs (T, c, m) bool -> H (p, p) = sum over observed coordinates of J^T J (px^2 per unit^2),
    accumulated over chunks of ``chunk`` samples (memory independent of T)."""
    q = np.asarray(q, dtype=np.float64)
    obs = np.asarray(obs, dtype=bool)
    if obs.shape[0] != q.shape[0]:
        raise DVSError(f"obs must have shape (T, c, m) with T = {q.shape[0]}, found {obs.shape}")
    H = None
    for s in range(0, len(q), chunk):
        J = pixel_jacobians(P, q[s:s + chunk]) * obs[s:s + chunk, :, :, None, None]
        J = J.reshape(-1, J.shape[-1])
        H = J.T @ J if H is None else H + J.T @ J
    if H is None:
        raise DVSError("information needs at least one sample")
    return H


def covariance_from_information(H: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """H (p, p), mask (p,) free parameters, sigma px -> C (p, p) = sigma^2 H_ff^+ (zeros on held parameters;
    directions with relative information below GAUGE_RCOND, the scale gauge, projected out)."""
    C = np.zeros_like(H)
    C[np.ix_(mask, mask)] = float(sigma) ** 2 * np.linalg.pinv(H[np.ix_(mask, mask)], rcond=GAUGE_RCOND,
                                                               hermitian=True)
    return C


def prior_information(P: Params, image_size=None, marker_prior: float | None = 400.0,
                      intrinsics_prior: tuple[float, float] | None = (0.03, 0.02)) -> np.ndarray:
    """(p, p) the information of learning's priors (``learning.learn``'s defaults: the square-marker prior,
    ``core.residuals.square_marker_residual``, and the pull of K to the nominal intrinsics, weights of
    ``core.residuals.intrinsics_prior_weights`` with the model's K as the nominal), in the units of
    ``information`` (the priors' residuals are pixel-like). image_size (c, 2) or None."""
    n, m, c = P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]
    p = len(parameter_names(n, m, c))
    H = np.zeros((p, p))
    o_f = 6 + 4 * n
    if marker_prior and m and m % 4 == 0:
        Jm = torch.autograd.functional.jacobian(lambda x: square_marker_residual(x.reshape(m, 3), marker_prior),
                                                P.p_ee.detach().clone().reshape(-1)).numpy()
        H[o_f:o_f + 3 * m, o_f:o_f + 3 * m] += Jm.T @ Jm
    if intrinsics_prior:
        K = P.K.detach().numpy()
        w = intrinsics_prior_weights(K, None if image_size is None else np.asarray(image_size, float),
                                     *intrinsics_prior)
        if w is not None:
            o_k = o_f + 3 * m
            H[np.arange(o_k, o_k + 4 * c), np.arange(o_k, o_k + 4 * c)] += w.reshape(-1) ** 2
    return H


@dataclass
class ViewModel:
    """Which features a model predicts in view: in front of the camera, inside the image (when the model knows
    its image sizes) and, for markers (features in groups of 4 on a plane), facing the camera: cos(angle
    between the marker normal and the ray to the camera) > ``cos_min``, with the normal's sign and the limit
    learned from the training observations (``fit``). ``sign`` (m // 4,) +-1 (0: facing not checked)."""

    image_size: np.ndarray | None
    sign: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cos_min: float = -1.0

    def cosines(self, P: Params, q: np.ndarray) -> np.ndarray:
        """(Q, c, m // 4) cos of the view angle of each marker (normal from its corners' plane, unsigned)."""
        m = P.p_ee.shape[0]
        g = m // 4
        with torch.no_grad():
            T_world_ee = fk(torch.as_tensor(np.asarray(q, float)), P.T_world_base, P.dh, P.joint_types).numpy()
        corners = P.p_ee.numpy()[:4 * g].reshape(g, 4, 3)
        nrm = np.cross(corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 1])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-300)
        Tc = P.T_cam_world.numpy()
        eye = -np.einsum("cji,cj->ci", Tc[:, :3, :3], Tc[:, :3, 3])  # (c, 3) camera centres in the world
        ctr = np.einsum("tij,gj->tgi", T_world_ee[:, :3, :3], corners.mean(1)) + T_world_ee[:, None, :3, 3]
        n_w = np.einsum("tij,gj->tgi", T_world_ee[:, :3, :3], nrm)
        ray = eye[None, :, None] - ctr[:, None]  # (Q, c, g, 3)
        return (ray * n_w[:, None]).sum(-1) / np.maximum(np.linalg.norm(ray, axis=-1), 1e-300)

    def fit(self, P: Params, q: np.ndarray, obs: np.ndarray) -> ViewModel:
        """Learn the normals' signs and the facing limit from the training observations obs (T, c, m)."""
        m = P.p_ee.shape[0]
        if m < 4 or m % 4:
            return self
        cos = self.cosines(P, q)
        seen = np.asarray(obs, bool)[..., :4 * (m // 4)].reshape(*cos.shape, 4).all(-1)
        sign = np.sign((cos * seen).sum((0, 1)))
        sign[sign == 0] = 1.0
        sc = (cos * sign)[seen]
        self.sign = sign
        self.cos_min = float(np.quantile(sc, VIEW_QUANTILE)) if sc.size else -1.0
        return self

    def visible(self, P: Params, uv: np.ndarray, q: np.ndarray) -> np.ndarray:
        """uv (Q, c, m, 2) predicted pixels (NaN behind a camera) at q (Q, n) -> (Q, c, m) bool in view."""
        ok = np.isfinite(uv).all(-1)
        if self.image_size is not None:
            W, H = self.image_size[:, 0][None, :, None], self.image_size[:, 1][None, :, None]
            with np.errstate(invalid="ignore"):
                ok &= (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
        g = len(self.sign)
        if g:
            face = self.cosines(P, q) * self.sign > self.cos_min
            ok4 = ok[..., :4 * g].reshape(*ok.shape[:2], g, 4).all(-1) & face
            ok[..., :4 * g] = np.repeat(ok4, 4, axis=-1)
        return ok

    def to_dict(self) -> dict:
        return {"sign": self.sign.tolist(), "cos_min": self.cos_min}

    @classmethod
    def from_dict(cls, d: dict | None, image_size) -> ViewModel:
        d = d or {}
        return cls(None if image_size is None else np.asarray(image_size, float),
                   np.asarray(d.get("sign", []), float), float(d.get("cos_min", -1.0)))


def heldout_draws(support: JointSupport, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, n) configurations drawn like new samples of the training distribution: uniform per joint (as
    ``hardware.collection.collect`` draws around home) over the training range widened by range / (T - 1) at
    each end, the unbiased estimate of a uniform distribution's ends from T draws (their min and max fall short
    by that much on average). Correlations between joints are not kept (a trajectory's joints are predicted over
    their whole box: conservative)."""
    T = max(int(support.count), 2)
    w = (support.hi - support.lo) / (T - 1)
    return rng.uniform(support.lo - w, support.hi + w, (count, support.n))


def predicted_ratio(std2: np.ndarray, sigma: float) -> float:
    """std2 (...,) predicted variance per coordinate s^2 of each predicted-visible feature -> the predicted
    held-out ratio mean sqrt(1 + s^2 / sigma^2) (see the module docstring)."""
    std2 = np.asarray(std2, float)
    return float(np.sqrt(1.0 + std2 / float(sigma) ** 2).mean()) if std2.size else float("nan")


@dataclass
class AccuracyState:
    """What prediction and suggestion need: the parameters P, the information H (p, p) of the training
    samples, the free mask (p,), the noise sigma (px), the support and the view model."""

    P: Params
    H: np.ndarray
    mask: np.ndarray
    sigma: float
    support: JointSupport
    view: ViewModel
    samples: int

    @property
    def covariance(self) -> np.ndarray:
        return covariance_from_information(self.H, self.mask, self.sigma)

    def workspace(self, draws: int = DRAWS, seed: int = 0) -> np.ndarray:
        """(draws, n) configurations drawn like new samples (``heldout_draws``)."""
        return heldout_draws(self.support, draws, np.random.default_rng(seed))

    def workspace_jacobians(self, q_work: np.ndarray, model) -> tuple[np.ndarray, np.ndarray]:
        """q_work (Q, n) -> (J (Q, c, m, 2, p) with rows of features out of view zeroed, vis (Q, c, m))."""
        vis = self.view.visible(self.P, model.predict_np(q_work), q_work)
        J = np.concatenate([pixel_jacobians(self.P, q_work[s:s + CHUNK]) for s in range(0, len(q_work), CHUNK)])
        return J * vis[..., None, None], vis

    def to_dict(self) -> dict:
        """JSON-able: the information matrix (upper triangle kept exactly, as a full list), mask, view."""
        return {"information": self.H.tolist(), "free": self.mask.astype(int).tolist(), "samples": self.samples,
                "view": self.view.to_dict()}


def accuracy_state(model, q: np.ndarray, obs: np.ndarray, sigma: float | None = None) -> AccuracyState:
    """A learned DVSModel, its training joints q (T, n) and observation mask obs (T, c, m) -> AccuracyState.
    sigma: pixel noise (default ``model.meta["noise_sigma_px"]``)."""
    P = model.params()
    sigma = model.meta.get("noise_sigma_px") if sigma is None else sigma
    if sigma is None or not float(sigma) > 0:
        raise DVSError("predicted accuracy needs the model's noise level (meta 'noise_sigma_px' > 0)")
    q = np.asarray(q, dtype=np.float64)
    obs = np.asarray(obs, dtype=bool)
    ok = np.isfinite(q).all(-1)
    sup = model_support(model) or JointSupport.from_joints(q[ok])
    view = ViewModel(None if model.image_size is None else np.asarray(model.image_size, float)).fit(P, q[ok], obs[ok])
    return AccuracyState(P, information(P, q[ok], obs[ok]), free_mask(P), float(sigma), sup, view, int(ok.sum()))


def state_from_model(model) -> AccuracyState:
    """The AccuracyState stored by ``record_prediction`` in ``model.meta["predicted"]`` (a model file)."""
    d = (getattr(model, "meta", None) or {}).get(META_KEY)
    if not isinstance(d, dict) or "information" not in d:
        raise DVSError("the model has no stored information matrix (meta 'predicted'); learn it again with this "
                       "version of durablevs")
    P = model.params()
    p = len(parameter_names(P.dh.shape[0], P.p_ee.shape[0], P.K.shape[0]))
    H = np.asarray(d["information"], dtype=np.float64)
    mask = np.asarray(d.get("free", []), dtype=bool)
    if H.shape != (p, p) or mask.shape != (p,):
        raise DVSError(f"meta 'predicted': information must be ({p}, {p}) and free ({p},), found {H.shape}, "
                       f"{mask.shape}")
    sup = model_support(model)
    if sup is None:
        raise DVSError("the model has no joint support (meta 'joint_support'); learn it again")
    sigma = float(model.meta.get("noise_sigma_px") or 0.0)
    if not sigma > 0:
        raise DVSError("the model has no noise level (meta 'noise_sigma_px' > 0)")
    return AccuracyState(P, H, mask, sigma, sup, ViewModel.from_dict(d.get("view"), model.image_size),
                         int(d.get("samples", 0)))


@dataclass
class Prediction:
    """Predicted accuracy (px): sigma (fitted noise per coordinate), floor = sigma sqrt(pi / 2), heldout_px (the
    predicted held-out error, as the zoo evaluation measures it), ratio = heldout / floor, pixel_std_px (RMS
    model std per coordinate over the predicted-visible workspace features), per camera / marker std, weak:
    {module: [parameter names]}, visible_fraction, draws."""

    sigma_px: float
    floor_px: float
    heldout_px: float
    ratio: float
    pixel_std_px: float
    cameras: list
    markers: list
    weak: dict
    visible_fraction: float
    draws: int
    samples: int

    def good_enough(self, tol: float = DEFAULT_TOL) -> bool:
        """The stopping rule: predicted held-out error within ``tol`` (fraction) of the noise floor."""
        return bool(self.ratio <= 1.0 + tol)

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    def report(self) -> str:
        """A few lines for a person."""
        lines = [f"predicted held-out error {self.heldout_px:.3f} px = {self.ratio:.3f} x the noise floor "
                 f"{self.floor_px:.3f} px (noise sigma {self.sigma_px:.3f} px, model std {self.pixel_std_px:.3f} "
                 f"px, {self.samples} samples, {self.draws} workspace draws)",
                 "  per camera std px: " + ", ".join(f"{s:.3f}" for s in self.cameras)]
        if self.markers:
            lines.append("  per marker std px: " + ", ".join(f"{s:.3f}" for s in self.markers))
        if self.weak:
            lines.append("  weakly determined: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in self.weak.items()))
        else:
            lines.append("  no weakly determined parameter")
        return "\n".join(lines)


def module_of(name: str) -> str:
    """'joint2.d' -> 'joint2'; 'feature5.x' -> 'marker1' (features in groups of 4)."""
    head = name.split(".")[0]
    if head.startswith("feature"):
        return f"marker{int(head[7:]) // 4}"
    return head


def predict_accuracy(model, state: AccuracyState, draws: int = DRAWS, seed: int = 0,
                     q_work: np.ndarray | None = None) -> Prediction:
    """The predicted accuracy of ``model`` over ``q_work`` (Q, n) (default: ``draws`` configurations from the
    training support)."""
    q_work = state.workspace(draws, seed) if q_work is None else np.asarray(q_work, float)
    C = state.covariance
    # a chunk of draws at a time (the Jacobians of all draws, (Q, c, m, 2, p), are 1 GB at 8 cameras x 100
    # features): the stds s (Q, c, m), the view mask and M = sum of J^T J over the visible coordinates
    s_parts, vis_parts, M = [], [], np.zeros_like(C)
    for lo in range(0, len(q_work), CHUNK):
        J, v = state.workspace_jacobians(q_work[lo:lo + CHUNK], model)
        s_parts.append(prediction_std(J, C))
        vis_parts.append(v)
        Jv = J[v].reshape(-1, J.shape[-1])
        M += Jv.T @ Jv
    s, vis = np.concatenate(s_parts), np.concatenate(vis_parts)
    s2 = s[vis] ** 2
    ratio = predicted_ratio(s2, state.sigma)
    floor = MEAN_RADIUS * state.sigma
    rms = lambda a: float(np.sqrt(np.mean(a**2))) if a.size else float("nan")  # noqa: E731
    m, c = state.P.p_ee.shape[0], state.P.K.shape[0]
    cams = [rms(s[:, k][vis[:, k]]) for k in range(c)]
    marks = [rms(s[:, :, 4 * g:4 * g + 4][vis[:, :, 4 * g:4 * g + 4]]) for g in range(m // 4)] if m % 4 == 0 else []
    # the value of knowing each parameter: conditioning on x_i lowers C by C e_i e_i^T C / C_ii, so the
    # workspace prediction variance drops by (C M C)_ii / C_ii, M = sum of J^T J over the visible coordinates
    CM = C @ M
    d = np.diag(C)
    gain = np.where(d > 0, np.einsum("ij,ji->i", CM, C) / np.where(d > 0, d, 1.0), 0.0)
    eff = np.sqrt(np.maximum(gain, 0.0) / max(2 * int(vis.sum()), 1))  # px per coordinate
    names = parameter_names(state.P.dh.shape[0], m, c)
    weak: dict = {}
    for i in np.flatnonzero(eff > WEAK_REL * state.sigma):
        weak.setdefault(module_of(names[i]), []).append(names[i])
    return Prediction(state.sigma, floor, ratio * floor, ratio, rms(np.sqrt(s2)), cams, marks, weak,
                      float(vis.mean()) if vis.size else 0.0, len(q_work), state.samples)


def record_prediction(model, q: np.ndarray, obs: np.ndarray, draws: int = DRAWS, seed: int = 0) -> Prediction:
    """Predict the accuracy of a freshly learned model (training joints q (T, n), observations obs (T, c, m))
    and store it, with what ``dvs suggest`` needs (information, free mask, view model), in
    ``model.meta["predicted"]``."""
    state = accuracy_state(model, q, obs)
    pred = predict_accuracy(model, state, draws, seed)
    model.meta[META_KEY] = {**pred.to_dict(), **state.to_dict()}
    return pred


def prediction_of(model) -> Prediction:
    """The Prediction stored in ``model.meta["predicted"]`` (DVSError when there is none)."""
    d = stored_prediction(model)
    if d is None:
        raise DVSError("the model has no predicted accuracy (meta 'predicted'); learn it again")
    names = Prediction.__dataclass_fields__
    return Prediction(**{k: d[k] for k in names if k in d})


def stored_prediction(model) -> dict | None:
    """The stored prediction without the (large) information matrix, or None."""
    d = (getattr(model, "meta", None) or {}).get(META_KEY)
    if not isinstance(d, dict):
        return None
    return {k: v for k, v in d.items() if k not in ("information", "free", "view")}
