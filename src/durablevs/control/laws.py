"""The learned model's servo laws, for ``durablevs.control.loop.servo``.

Index letters: n joints, m features, c cameras.

* ``DVSInference`` (the paper, sec. "Inference"): infer the target joints from the target pixels, infer the
  current joints from each observation (warm-started from the encoders, or from the last estimate plus the
  last command), command the difference. Inferring the *current* joints from the image closes the loop on
  the model's own bias: the fixed point is where both images give the same inferred joints. At each step both
  are inferred from the features seen in both images, so that the model's error cancels there too, with a
  Huber kernel at 1.5x the model's learned pixel noise; near the target, with encoders, the bias of the current
  estimate (inferred - measured joints) is averaged over the last steps (detections near the target are
  noise-dominated).
* ``DVSGradient``: damped least squares on the learned model's image Jacobian at the current joints,
  dq = -gain (J^T J + mu I)^-1 J^T (s - s*), the gradient-based law of real-time servoing systems.

Both reach the model through ``durablevs.control.model_queries`` only. Pixels are (c, m, 2), NaN where not seen;
joints (n,) radians.
"""

from __future__ import annotations

import numpy as np

from durablevs.control import model_queries
from durablevs.control.loop import pixel_error
from durablevs.core.errors import DVSError

FINE_LAWS = ("average", "image")


class _ImageJointEstimate:
    """The current joints from the image, shared by both laws: the model's arrays, the joint limits of the
    inference and the fallback below ``min_features`` observed features."""

    def __init__(self, model, limits=None, min_features: int = 4, robust: float | None = None):
        self.A = model_queries.prepare(model)
        self.robust = robust
        self.limits = None if limits is None else np.asarray(limits, dtype=np.float64)
        self.min_features = int(min_features)
        self.q_est = None
        self._last_dq = None
        self.last = {}

    def estimate(self, obs: np.ndarray, q_meas: np.ndarray | None, q_base: np.ndarray | None = None):
        """Current joints (n,) from the observation obs (c, m, 2): inferred from the image (warm start: the
        encoders q_meas, else the last estimate plus the last command, else q_base); the encoders / dead
        reckoning if fewer than ``min_features`` are seen (None if there is nothing to reckon from)."""
        guess = q_meas
        if guess is None and self.q_est is not None:
            guess = self.q_est if self._last_dq is None else self.q_est + self._last_dq
        if guess is None:
            guess = q_base
        n_obs = int(np.isfinite(obs).all(-1).sum())
        if n_obs < self.min_features:
            self.q_est = None if guess is None else np.asarray(guess, dtype=np.float64)
            return self.q_est
        self.q_est, _ = model_queries.joints_from_image(self.A, obs, guess, limits=self.limits, robust=self.robust)
        return self.q_est


class DVSInference(_ImageJointEstimate):
    """The paper's law: dq = gain (q_target - q_current), both inferred from pixels with the learned model.

    Near the target (observed error below ``fine_px``, default 3x the model's learned pixel noise
    ``meta["noise_sigma_px"]``, else 1 px) the detections' noise dominates: with encoders the bias of the
    current estimate (inferred - measured joints) is averaged over the last ``average`` steps, without them
    the gain drops to ``fine_gain``.

    model: DVSModel (or its prepared arrays, ``durablevs.control.model_queries.prepare``). limits (n, 2): joint
    limits for the inference (default none). robust: Huber scale (px) of both inferences; "auto" = 1.5x the
    learned pixel noise (None without it), None = least squares.
    fallback_px: if the target's inference warm-started from the current joints leaves an RMS residual above
    this, it is redone multi-start (``n_starts``) and the candidate nearest the current joints among the good
    ones is kept. After ``start``: ``q_target`` (n,) and ``target_residual`` (RMS px) of the target's inference.

    fine_law "image" (with encoders; "average": the above; "auto", the default: "image" for a model with mounts,
    a wrist camera or world markers, ``durablevs.core.mounts``, else "average"): within ``image_px`` (observed
    error, default 3 x fine_px) of the target the step is a damped Gauss-Newton step on the pixel error with the
    model's image Jacobian J at the encoders, dq = -fine_gain (J^T J + (sigma / linear_rad)^2 I)^-1 J^T (s - s*)
    (sigma the learned pixel noise, else 1 px). Its fixed point is the target image itself, and the damping keeps
    the joint directions one image barely determines (near a singular configuration of the arm, or a wrist camera
    on a small board: sigma / s_i >> linear_rad for a singular value s_i of J) from being driven by the noise of
    per-image joint estimates; far from the target the inference law runs as above.
    """

    name = "dvs"

    def __init__(self, model, limits=None, gain: float = 1.0, fallback_px: float = 2.0, n_starts: int = 16,
                 min_features: int = 4, fine_gain: float = 0.5, fine_px: float | None = None, average: int = 8,
                 robust: float | str | None = "auto", fine_law: str = "auto", image_px: float | None = None,
                 linear_rad: float = 0.05):
        sigma = model_queries.learned_pixel_noise(model)  # the pixel noise it was learned with
        if fine_law not in FINE_LAWS + ("auto",):
            raise DVSError(f"fine_law must be auto, {' or '.join(FINE_LAWS)}, found {fine_law!r}")
        if not linear_rad > 0:
            raise DVSError(f"linear_rad must be > 0 radians, found {linear_rad}")
        self.damping = (float(sigma or 1.0) / float(linear_rad)) ** 2  # px^2 / rad^2
        if robust == "auto":  # Huber at 1.5 sigma: detections have heavier tails than a Gaussian
            robust = 1.5 * float(sigma) if sigma else None
        super().__init__(model, limits, min_features, robust)
        self.fine_law = fine_law if fine_law != "auto" else ("image" if self.A.mounted else "average")
        self.average = int(average)
        self._bias, self._bias_key = [], None
        self.gain = float(gain)
        self.fine_gain = float(fine_gain)
        if fine_px is None:  # a few times the pixel noise the model was learned with
            fine_px = 3.0 * float(sigma) if sigma else 1.0
        self.fine_px = float(fine_px)
        self.image_px = 3.0 * self.fine_px if image_px is None else float(image_px)
        self.fallback_px = fallback_px
        self.n_starts = int(n_starts)
        self.q_target = None
        self.target_residual = float("nan")

    def start(self, target, q_meas, obs, q_base=None):
        self.q_est, self._last_dq = None, None
        self._bias, self._bias_key = [], None
        q_cur = self.estimate(obs, q_meas, q_base)
        q, res = model_queries.joints_from_image(self.A, target, q_cur, limits=self.limits, n_starts=self.n_starts,
                                                 fallback_px=self.fallback_px)
        if not np.isfinite(res):
            raise DVSError("the target has no features the model knows (all NaN)")
        self.q_target, self.target_residual = q, res
        self.target = target

    def step(self, obs, q_meas, q_base):
        common = np.isfinite(obs).all(-1) & np.isfinite(self.target).all(-1)
        use_common = int(common.sum()) >= self.min_features
        if (self.fine_law == "image" and q_meas is not None and use_common
                and pixel_error(obs, self.target) <= self.image_px):
            dq = damped_image_step(self.A, q_meas, obs, self.target, common, self.fine_gain, self.damping,
                                   self.limits)
            self.q_est, self._last_dq = np.asarray(q_meas, dtype=np.float64), dq
            self.last = {"q_est": self.q_est.copy(), "gain": self.fine_gain, "law": "image"}
            return dq
        # both ends inferred from the same features: the model's error on a feature subset then cancels at the
        # fixed point (a marker seen only in the target, or only now, would otherwise offset it)
        q_cur = self.estimate(np.where(common[..., None], obs, np.nan) if use_common else obs, q_meas, q_base)
        if q_cur is None:
            return None
        q_tgt = self.q_target
        if use_common:
            qt, rt = model_queries.joints_from_image(self.A, np.where(common[..., None], self.target, np.nan),
                                                     self.q_target, limits=self.limits, robust=self.robust)
            if np.isfinite(rt):
                q_tgt = qt
        gain = self.gain
        if pixel_error(obs, self.target) <= self.fine_px:
            # near the target each step re-estimates the current joints from a noisy detection. With encoders the
            # image only has to tell the model's bias (inferred - measured joints), which barely changes over the
            # last few, nearby, poses: average it. Without, a smaller gain averages the estimates instead
            # (steady-state variance ~ gain / (2 - gain) of one estimate's).
            if q_meas is not None and self.average > 1:
                key = common.tobytes()
                if key != self._bias_key:  # another feature set: another bias
                    self._bias, self._bias_key = [], key
                self._bias = (self._bias + [q_cur - q_meas])[-self.average:]
                q_cur = q_meas + np.mean(self._bias, 0)
            else:
                gain = self.fine_gain
        dq = gain * (q_tgt - q_cur)
        self._last_dq = dq
        self.last = {"q_est": q_cur.copy(), "gain": gain}
        return dq


def damped_image_step(A, q: np.ndarray, obs: np.ndarray, target: np.ndarray, seen: np.ndarray, gain: float,
                      damping: float, limits: np.ndarray | None = None) -> np.ndarray:
    """One damped Gauss-Newton step on the pixel error: dq (n,) = -gain (J^T J + damping I)^-1 J^T (s - s*) with
    J the model's image Jacobian at q (n,), over the features ``seen`` (c, m) in obs and target (c, m, 2);
    damping in px^2 / rad^2. With ``limits`` (n, 2) a joint the step would push past its bound stops there and
    the others are solved again for the pixel error left (an active set, at most n rounds): the loop's clip to
    the limits would otherwise bend the step off the direction that was solved for. A:
    ``model_queries.prepare(model)``."""
    n = q.shape[0]
    J = model_queries.image_jacobian(A, q)[seen].reshape(-1, n)
    e = gain * (obs - target)[seen].reshape(-1)
    dq = np.zeros(n)
    free = np.ones(n, dtype=bool)
    for _ in range(n):
        Jf = J[:, free]
        step = -np.linalg.solve(Jf.T @ Jf + damping * np.eye(int(free.sum())), Jf.T @ (e + J @ dq))
        trial = dq.copy()
        trial[free] = step
        if limits is None:
            return trial
        lo, hi = limits[:, 0] - q, limits[:, 1] - q  # the moves each joint has room for
        over = free & ((trial < lo) | (trial > hi))
        if not over.any():
            return trial
        dq[over] = np.clip(trial, lo, hi)[over]  # pinned at the bound; the rest re-solved for what is left
        free &= ~over
        if not free.any():
            break
    return dq


class DVSGradient(_ImageJointEstimate):
    """Damped least squares on the learned model's image Jacobian J (2 k, n) at the current joints:
    dq = -gain (J^T J + damping * mean(diag J^T J) I)^-1 J^T (s - s*), over the k features seen now and in the
    target (s, s* their pixels)."""

    name = "dvs-gradient"

    def __init__(self, model, limits=None, gain: float = 0.5, damping: float = 1e-4, min_features: int = 4):
        super().__init__(model, limits, min_features)
        self.gain = float(gain)
        self.damping = float(damping)

    def start(self, target, q_meas, obs, q_base=None):
        self.target = target
        self.q_est, self._last_dq = None, None

    def step(self, obs, q_meas, q_base):
        q_cur = self.estimate(obs, q_meas, q_base)
        if q_cur is None:
            return None
        J = model_queries.image_jacobian(self.A, q_cur)  # (c, m, 2, n)
        n = J.shape[-1]
        e = obs - self.target  # (c, m, 2)
        ok = np.isfinite(e).all(-1)
        if not ok.any():
            return None
        Jo = J[ok].reshape(-1, n)
        eo = e[ok].reshape(-1)
        H = Jo.T @ Jo
        H += self.damping * max(float(np.trace(H)) / n, 1e-12) * np.eye(n)
        dq = -self.gain * np.linalg.solve(H, Jo.T @ eo)
        self._last_dq = dq
        return dq
