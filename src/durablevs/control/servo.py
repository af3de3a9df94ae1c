"""Closed-loop visual servoing on any ``durablevs.hardware.interfaces.Cell``: the learned model's laws, calibrated IBVS.

Index letters: n joints, m features, c cameras, k steps.

The loop (``servo``) is the same for every method and every cell (synthetic, PyBullet, real):

    observe -> error to the target pixels -> stop if below tolerance -> controller gives a joint increment
    -> bound it (largest joint move <= max_joint_step, direction kept) -> clip to the joint limits -> command

Controllers:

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
* ``CalibratedIBVS``: what a ViSP user runs for point features seen by fixed cameras
  (``vpServo::EYETOHAND_L_cVf_fVe_eJe``, ``vpFeaturePoint``): normalised image coordinates from the calibrated
  intrinsics, the point interaction matrix at the depth estimated from the calibrated camera pose, robot
  kinematics and marker geometry, the robot Jacobian mapped into each camera, features of all cameras stacked,
  dq = -lambda (L cVe eJe)^+ e. Its calibration is the true one plus configurable error
  (``perturb_cameras``: default 1% focal length, 5 mm and 0.5 deg camera pose; kinematics from the datasheet,
  i.e. the true DH for synthetic cells and the URDF for PyBullet cells).

Features that leave a camera during the motion are simply missing: the error is taken over the features seen
both now and in the target, inference uses whatever is observed (falling back to the encoders, or dead
reckoning, when fewer than ``min_features`` remain).

``SyntheticRobotCell`` wraps a ``durablevs.sim.synthetic.SyntheticCell`` as a Cell (perfect position control,
encoders, ``render`` with pixel noise), so the same loop runs on synthetic cells, PyBullet cells and real robots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from durablevs.inference import infer
from durablevs.core.errors import DVSError

# ---------------------------------------------------------------------------------------------------
# the loop


@dataclass
class ServoConfig:
    """Stopping rule and step bounds of ``servo``.

    tol_px: stop once the mean pixel error (over features seen both now and in the target) is <= tol_px.
    max_steps: most commands sent. max_joint_step: largest move of any joint per command, radians (the step
    is scaled down as a whole, so its direction is kept). limits (n, 2): joint limits (default: the robot's
    ``joint_limits`` if it has them). stall_step: stop when a command would move no joint more than this.
    patience: stop when the error has not improved by 1% on its best for this many observations (detections
    of rendered or real images jitter by a few hundredths of a pixel from pose to pose, so a tolerance below
    that is never met). min_features: fewer observed features than this and the DVS controllers do not infer
    from the image.
    """

    tol_px: float = 0.05
    max_steps: int = 40
    max_joint_step: float = 0.25
    limits: np.ndarray | None = None
    stall_step: float = 1e-7
    patience: int = 6
    min_features: int = 4


@dataclass
class ServoResult:
    """One servo run. ``errors`` (k+1,) mean pixel error of each observation (NaN: no feature in common),
    ``true_errors`` the same against the true pixels when the caller gave a ``truth`` function, ``joints``
    (k+1, n) joints at each observation (encoders, or the commands), ``steps`` commands sent, ``converged`` the
    final error is within the tolerance, ``reason`` one of tolerance / max_steps / stalled (no progress, or a
    vanishing command) / lost (no feature in common, or no estimate), ``max_step`` the largest joint move of
    any command."""

    errors: np.ndarray
    joints: np.ndarray
    steps: int
    converged: bool
    reason: str
    max_step: float
    true_errors: np.ndarray | None = None
    info: list = field(default_factory=list)

    @property
    def final_error(self) -> float:
        return float(self.errors[-1])

    @property
    def final_true_error(self) -> float:
        return float("nan") if self.true_errors is None else float(self.true_errors[-1])


def pixel_error(uv: np.ndarray, target: np.ndarray) -> float:
    """Mean distance (px) between uv and target (c, m, 2) over features finite in both; NaN if none."""
    d = np.linalg.norm(np.asarray(uv, dtype=np.float64) - np.asarray(target, dtype=np.float64), axis=-1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else float("nan")


def bound_step(dq: np.ndarray, max_joint_step: float) -> np.ndarray:
    """Scale dq (n,) so that no joint moves more than max_joint_step (direction kept)."""
    big = float(np.abs(dq).max()) if dq.size else 0.0
    return dq * (max_joint_step / big) if big > max_joint_step else dq


def servo(cell, target_uv, controller, config: ServoConfig | None = None, *, q_start=None, truth=None,
          truth_target=None) -> ServoResult:
    """Servo ``cell`` until its observed features reach ``target_uv`` (c, m, 2) (NaN = don't care).

    cell: a ``durablevs.hardware.interfaces.Cell`` (or anything with n_joints, read_joints, command_joints, observe).
    controller: ``DVSInference``, ``DVSGradient``, ``CalibratedIBVS`` or any object with ``start(target,
    q_meas, obs, q_base)`` and ``step(obs, q_meas, q_base) -> dq (n,)`` (``None`` = lost); q_meas is None
    without encoders, q_base is the encoder reading or the last command.
    q_start: the joints last commanded, required for robots without encoders (commands are absolute).
    truth / truth_target: optional ``truth() -> (c, m, 2)`` true pixels of the current state and the true target
    pixels, to record ``true_errors`` (evaluation only; the loop never uses them).
    """
    cfg = config or ServoConfig()
    target = np.asarray(target_uv, dtype=np.float64)
    if target.ndim != 3 or target.shape[-1] != 2:
        raise DVSError(f"target pixels must have shape (c, m, 2), found {target.shape}")
    n = int(cell.n_joints)
    lim = cfg.limits if cfg.limits is not None else getattr(cell, "joint_limits", None)
    lo, hi = (None, None) if lim is None else (np.asarray(lim)[:, 0], np.asarray(lim)[:, 1])
    if cfg.max_joint_step <= 0:
        raise DVSError(f"max_joint_step must be > 0 radians, found {cfg.max_joint_step}")
    q_meas = cell.read_joints()
    obs = np.asarray(cell.observe(), dtype=np.float64)
    if obs.shape != target.shape:
        raise DVSError(f"the cell observes pixels of shape {obs.shape} but the target has shape {target.shape}")
    q_cmd = None if q_start is None else np.asarray(q_start, dtype=np.float64).reshape(n)
    if q_meas is None and q_cmd is None:  # commands are absolute: without a base a first step could be a jump
        raise DVSError("the robot has no encoders: pass q_start (the joints last commanded)")
    controller.start(target, q_meas, obs, q_cmd if q_meas is None else q_meas)
    errors, joints, terr, info = [], [], [], []
    reason, steps, max_step = "max_steps", 0, 0.0
    best, since_best = float("inf"), 0
    for k in range(cfg.max_steps + 1):
        if k:
            obs = np.asarray(cell.observe(), dtype=np.float64)
            q_meas = cell.read_joints()
        err = pixel_error(obs, target)
        errors.append(err)
        joints.append(q_meas if q_meas is not None else q_cmd)
        if truth is not None:
            terr.append(pixel_error(truth(), truth_target if truth_target is not None else target))
        if err <= cfg.tol_px:
            reason = "tolerance"
            break
        if k == cfg.max_steps:
            break
        if err < 0.99 * best:
            best, since_best = err, 0
        else:
            since_best += 1
            if since_best >= cfg.patience:
                reason = "stalled"
                break
        base = np.asarray(q_meas if q_meas is not None else q_cmd, dtype=np.float64)
        dq = controller.step(obs, q_meas, base)
        if dq is None or not np.all(np.isfinite(dq)):
            reason = "lost"
            break
        dq = bound_step(np.asarray(dq, dtype=np.float64).reshape(n), cfg.max_joint_step)
        q_new = base + dq
        if lo is not None:
            q_new = np.clip(q_new, lo, hi)
        move = float(np.abs(q_new - base).max())
        if move < cfg.stall_step:
            reason = "stalled"
            break
        cell.command_joints(q_new)
        q_cmd = q_new
        steps += 1
        max_step = max(max_step, move)
        if hasattr(controller, "last"):
            info.append(dict(controller.last))
    errs = np.array(errors)
    return ServoResult(errs, np.array(joints, dtype=np.float64), steps, bool(errs[-1] <= cfg.tol_px), reason, max_step,
                       np.array(terr) if truth is not None else None, info)


# ---------------------------------------------------------------------------------------------------
# the learned model's controllers


class _DVSBase:
    def __init__(self, model, limits=None, min_features: int = 4, robust: float | None = None):
        self.A = infer.prepare(model)
        self.robust = robust
        self.limits = None if limits is None else np.asarray(limits, dtype=np.float64)
        self.min_features = int(min_features)
        self.q_est = None
        self._last_dq = None
        self.last = {}

    def estimate(self, obs, q_meas, q_base=None):
        """Current joints from the observation: inferred from the image (warm start: the encoders, else the
        last estimate plus the last command, else q_base); encoders / dead reckoning if fewer than
        ``min_features`` are seen."""
        guess = q_meas
        if guess is None and self.q_est is not None:
            guess = self.q_est if self._last_dq is None else self.q_est + self._last_dq
        if guess is None:
            guess = q_base
        n_obs = int(np.isfinite(obs).all(-1).sum())
        if n_obs < self.min_features:
            self.q_est = None if guess is None else np.asarray(guess, dtype=np.float64)
            return self.q_est
        if guess is None:
            q, _ = infer.joints_from_image(self.A, obs[None], limits=self.limits, robust=self.robust)
        else:
            q, _ = infer.joints_from_image(self.A, obs[None], np.asarray(guess, dtype=np.float64)[None],
                                           limits=self.limits, robust=self.robust)
        self.q_est = q[0]
        return self.q_est


class DVSInference(_DVSBase):
    """The paper's law: dq = gain (q_target - q_current), both inferred from pixels with the learned model.

    Near the target (observed error below ``fine_px``, default 3x the model's learned pixel noise
    ``meta["noise_sigma_px"]``, else 1 px) the detections' noise dominates: with encoders the bias of the
    current estimate (inferred - measured joints) is averaged over the last ``average`` steps, without them
    the gain drops to ``fine_gain``.

    model: DVSModel (or ``infer.prepare(model)``). limits (n, 2): joint limits for the inference (default none).
    robust: Huber scale (px) of both inferences; "auto" = 1.5x the learned pixel noise (None without it), None
    = least squares.
    fallback_px: if the target's inference warm-started from the current joints leaves an RMS residual above
    this, it is redone multi-start and the candidate nearest the current joints among the good ones is kept.
    """

    name = "dvs"

    def __init__(self, model, limits=None, gain: float = 1.0, fallback_px: float = 2.0, n_starts: int = 16,
                 min_features: int = 4, fine_gain: float = 0.5, fine_px: float | None = None, average: int = 8,
                 robust: float | str | None = "auto"):
        src = model.model if isinstance(model, infer.ModelArrays) else model
        sigma = (getattr(src, "meta", None) or {}).get("noise_sigma_px")  # the pixel noise it was learned with
        if robust == "auto":  # Huber at 1.5 sigma: detections have heavier tails than a Gaussian
            robust = 1.5 * float(sigma) if sigma else None
        super().__init__(model, limits, min_features, robust)
        self.average = int(average)
        self._bias, self._bias_key = [], None
        self.gain = float(gain)
        self.fine_gain = float(fine_gain)
        if fine_px is None:  # a few times the pixel noise the model was learned with
            fine_px = 3.0 * float(sigma) if sigma else 1.0
        self.fine_px = float(fine_px)
        self.fallback_px = fallback_px
        self.n_starts = int(n_starts)
        self.q_target = None
        self.target_residual = float("nan")

    def start(self, target, q_meas, obs, q_base=None):
        self.q_est, self._last_dq = None, None
        self._bias, self._bias_key = [], None
        q_cur = self.estimate(obs, q_meas, q_base)
        guess = None if q_cur is None else q_cur[None]
        q, res = infer.joints_from_image(self.A, target[None], guess, limits=self.limits, n_starts=self.n_starts,
                                         fallback_px=self.fallback_px)
        if not np.isfinite(res[0]):
            raise DVSError("the target has no features the model knows (all NaN)")
        self.q_target, self.target_residual = q[0], float(res[0])
        self.target = target

    def step(self, obs, q_meas, q_base):
        common = np.isfinite(obs).all(-1) & np.isfinite(self.target).all(-1)
        use_common = int(common.sum()) >= self.min_features
        # both ends inferred from the same features: the model's error on a feature subset then cancels at the
        # fixed point (a marker seen only in the target, or only now, would otherwise offset it)
        q_cur = self.estimate(np.where(common[..., None], obs, np.nan) if use_common else obs, q_meas, q_base)
        if q_cur is None:
            return None
        q_tgt = self.q_target
        if use_common:
            qt, rt = infer.joints_from_image(self.A, np.where(common[..., None], self.target, np.nan)[None],
                                             self.q_target[None], limits=self.limits, robust=self.robust)
            if np.isfinite(rt[0]):
                q_tgt = qt[0]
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


class DVSGradient(_DVSBase):
    """Damped least squares on the learned model's image Jacobian at the current joints:
    dq = -gain (J^T J + damping * mean(diag J^T J) I)^-1 J^T (s - s*), over features seen now and in the target."""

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
        _, J, _ = infer.image_jacobian_np(self.A, q_cur[None])
        e = obs - self.target  # (c, m, 2)
        ok = np.isfinite(e).all(-1)
        if not ok.any():
            return None
        Jo = J[0][ok].reshape(-1, self.A.n)
        eo = e[ok].reshape(-1)
        H = Jo.T @ Jo
        H += self.damping * max(float(np.trace(H)) / self.A.n, 1e-12) * np.eye(self.A.n)
        dq = -self.gain * np.linalg.solve(H, Jo.T @ eo)
        self._last_dq = dq
        return dq


# ---------------------------------------------------------------------------------------------------
# the calibrated baseline


class DHKinematics:
    """Datasheet kinematics of a standard-DH arm: ``pose_jacobian(q) -> T_world_ee (4, 4), J (6, n)`` (world frame,
    [linear velocity of the ee origin; angular velocity])."""

    def __init__(self, dh, T_world_base=None):
        dh = np.asarray(dh, dtype=np.float64)
        self._A = infer.ModelArrays(np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64),
                                    dh, np.zeros((1, 3)), np.array([[1.0, 1.0, 0.0, 0.0]]), np.eye(4)[None])
        self.n = dh.shape[0]

    def pose_jacobian(self, q):
        T, J = infer.geometric_jacobian_np(self._A, np.asarray(q, dtype=np.float64)[None])
        return T[0], J[0]


@dataclass
class Calibration:
    """What the calibrated baseline believes: intrinsics K (c, 4), camera poses T_cam_world (c, 4, 4), the robot
    kinematics (``pose_jacobian(q)``) and the feature points in the end-effector frame p_ee (m, 3)."""

    K: np.ndarray
    T_cam_world: np.ndarray
    kinematics: object
    p_ee: np.ndarray


def perturb_cameras(K, T_cam_world, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5, seed: int = 0):
    """A realistic camera calibration: the true K (c, 4) and T_cam_world (c, 4, 4) with each camera's focal
    lengths scaled by 1 +- focal (random sign), its centre moved by ``trans`` (metres) in a random direction and
    its orientation turned by ``rot_deg`` about a random axis. Returns (K', T_cam_world')."""
    from durablevs.core.geometry import matrix_from_rotvec, np_inv

    rng = np.random.default_rng([int(seed), 4242])
    K = np.array(K, dtype=np.float64)
    T = np.array(T_cam_world, dtype=np.float64)
    out = []
    for i in range(K.shape[0]):
        K[i, :2] *= 1.0 + focal * rng.choice([-1.0, 1.0])
        T_world_cam = np_inv(T[i])
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        E = np.eye(4)
        E[:3, :3] = matrix_from_rotvec(np.radians(rot_deg) * a)
        T_world_cam = T_world_cam @ E
        T_world_cam[:3, 3] += trans * u
        out.append(np_inv(T_world_cam))
    return K, np.stack(out)


class CalibratedIBVS:
    """Eye-to-hand IBVS of point features, as ViSP does it (``vpServo::EYETOHAND_L_cVf_fVe_eJe``).

    For each feature j seen now and in the target, in camera i: s = (x, y) = ((u - cx)/fx, (v - cy)/fy) with the
    calibrated intrinsics; Z = its depth in the calibrated camera at the features' position from the calibrated
    kinematics at the measured joints; L_j the point interaction matrix (``vpFeaturePoint::interaction``)
    [[-1/Z, 0, x/Z, x y, -(1 + x^2), y], [0, -1/Z, y/Z, 1 + y^2, -x y, -x]]. The end effector's twist expressed in
    camera i (at its origin) is cV_i J(q) q_dot, and for a fixed camera watching a moving target
    s_dot = -L cV J q_dot. All cameras' rows are stacked: J_task = [-L_i cV_i J]; dq = -gain J_task^+ (s - s*).
    interaction: "current" (L at s, Z: ViSP's vpServo::CURRENT), "desired" (L at s* with the current Z) or
    "mean" (their average). Needs encoders.
    """

    name = "ibvs"

    def __init__(self, calibration: Calibration, gain: float = 0.5, interaction: str = "current"):
        if interaction not in ("current", "desired", "mean"):
            raise DVSError(f"interaction must be current, desired or mean, found {interaction!r}")
        self.cal = calibration
        self.gain = float(gain)
        self.interaction = interaction
        self.last = {}

    def start(self, target, q_meas, obs, q_base=None):
        if q_meas is None:
            raise DVSError("the calibrated IBVS baseline needs joint encoders (its robot Jacobian is evaluated at "
                           "them)")
        K = self.cal.K
        self.s_star = (target - K[:, None, 2:]) / K[:, None, :2]  # (c, m, 2) normalised coordinates

    def step(self, obs, q_meas, q_base):
        cal = self.cal
        K = cal.K
        s = (obs - K[:, None, 2:]) / K[:, None, :2]
        ok = np.isfinite(s).all(-1) & np.isfinite(self.s_star).all(-1)
        if not ok.any():
            return None
        T_we, Jw = cal.kinematics.pose_jacobian(q_meas)
        p_world = cal.p_ee @ T_we[:3, :3].T + T_we[:3, 3]
        rows, errs = [], []
        for i in range(K.shape[0]):
            idx = np.nonzero(ok[i])[0]
            if not len(idx):
                continue
            R, t = cal.T_cam_world[i, :3, :3], cal.T_cam_world[i, :3, 3]
            Z = (p_world[idx] @ R.T + t)[:, 2]
            Z = np.maximum(Z, 1e-3)
            c_world = -R.T @ t
            d = c_world - T_we[:3, 3]
            Dx = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
            cV = np.zeros((6, 6))  # world twist at the ee origin -> twist at the camera origin, camera frame
            cV[:3, :3] = R
            cV[:3, 3:] = -R @ Dx
            cV[3:, 3:] = R
            cVJ = cV @ Jw
            xs = s[i, idx] if self.interaction != "desired" else self.s_star[i, idx]
            L = _point_interaction(xs[:, 0], xs[:, 1], Z)
            if self.interaction == "mean":
                L = 0.5 * (L + _point_interaction(self.s_star[i, idx, 0], self.s_star[i, idx, 1], Z))
            rows.append(-(L @ cVJ))  # (2 k, n)
            errs.append((s[i, idx] - self.s_star[i, idx]).reshape(-1))
        Jt = np.concatenate(rows)
        e = np.concatenate(errs)
        dq = -self.gain * (np.linalg.pinv(Jt, rcond=1e-8) @ e)
        self.last = {"features": int(len(e) // 2)}
        return dq


def _point_interaction(x, y, Z) -> np.ndarray:
    """(k,) normalised coordinates and depths -> L (2k, 6) stacked [[-1/Z, 0, x/Z, xy, -(1+x^2), y], [0, -1/Z,
    y/Z, 1+y^2, -xy, -x]] (ViSP vpFeaturePoint::interaction; Chaumette & Hutchinson 2006, eq. 11)."""
    k = len(x)
    L = np.zeros((k, 2, 6))
    iz = 1.0 / Z
    L[:, 0] = np.stack([-iz, 0 * x, x * iz, x * y, -(1 + x * x), y], -1)
    L[:, 1] = np.stack([0 * x, -iz, y * iz, 1 + y * y, -x * y, -x], -1)
    return L.reshape(2 * k, 6)


# ---------------------------------------------------------------------------------------------------
# cells


class SyntheticRobotCell:
    """A ``durablevs.hardware.interfaces.Cell`` on a ``SyntheticCell``: perfect position control within the joint
    limits, encoders (unless ``encoders=False``), observations from ``SyntheticCell.render`` with N(0, noise^2)
    pixel noise. ``true_pixels()`` is the noise-free observation (for evaluation)."""

    def __init__(self, cell, q0=None, noise: float = 0.0, seed: int = 0, encoders: bool = True):
        self.cell = cell
        self.n_joints = cell.n
        self.joint_limits = np.asarray(cell.robot.limits, dtype=np.float64).copy()
        self.home = np.asarray(cell.robot.home, dtype=np.float64).copy()
        self.noise = float(noise)
        self.encoders = bool(encoders)
        self._rng = np.random.default_rng(seed)
        self._model = cell.true_model()
        self.q = self.home.copy() if q0 is None else np.asarray(q0, dtype=np.float64).reshape(self.n_joints).copy()
        self.commands = 0

    def read_joints(self):
        return self.q.copy() if self.encoders else None

    def command_joints(self, q) -> None:
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self.n_joints,) or not np.isfinite(q).all():
            raise DVSError(f"joints must be {self.n_joints} finite numbers, found {q}")
        lo, hi = self.joint_limits[:, 0], self.joint_limits[:, 1]
        if ((q < lo - 1e-9) | (q > hi + 1e-9)).any():
            raise DVSError(f"commanded joints {np.round(q, 4).tolist()} outside the joint limits")
        self.q = q.copy()
        self.commands += 1

    def observe(self) -> np.ndarray:
        return self.cell.render(self.q[None], self._rng, self.noise, model=self._model)[0]

    def true_pixels(self) -> np.ndarray:
        return self.cell.render(self.q[None], model=self._model)[0]


def synthetic_calibration(cell, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                          seed: int = 0) -> Calibration:
    """The baseline's calibration of a synthetic cell: datasheet (true) DH, true marker geometry, cameras with
    ``perturb_cameras`` error."""
    K, T = perturb_cameras(cell.K, cell.T_cam_world, focal, trans, rot_deg, seed)
    return Calibration(K, T, DHKinematics(cell.robot.dh, cell.T_world_base), np.asarray(cell.p_ee, dtype=np.float64))


def pybullet_calibration(cell, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                         seed: int = 0) -> Calibration:
    """The baseline's calibration of a PyBullet cell: the URDF's kinematics, the marker corners on the mount as
    designed (true), the true cameras with ``perturb_cameras`` error."""
    from durablevs.core.geometry import np_inv

    K, T = perturb_cameras(cell.true_intrinsics, cell.true_T_cam_world, focal, trans, rot_deg, seed)
    p_world = cell.marker_corners_world()
    T_ee_world = np_inv(cell.T_world_ee())
    p_ee = p_world @ T_ee_world[:3, :3].T + T_ee_world[:3, 3]
    spec = cell.spec
    from durablevs.sim.pybullet_cell import URDFKinematics

    return Calibration(K, T, URDFKinematics(spec.urdf, spec.ee_link), p_ee)


def __getattr__(name):  # URDFKinematics lives with the simulator (it needs PyBullet); kept importable from here
    if name == "URDFKinematics":
        from durablevs.sim.pybullet_cell import URDFKinematics

        return URDFKinematics
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
