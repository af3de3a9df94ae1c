"""The servo loop: the same for every law and every cell (synthetic, PyBullet, real).

Index letters: n joints, m features, c cameras, k commands sent.

::

    observe -> error to the target pixels -> stop if below tolerance -> controller gives a joint increment
    -> bound it (largest joint move <= max_joint_step, direction kept) -> clip to the joint limits -> command

Features that leave a camera during the motion are simply missing: the error is taken over the features seen
both now and in the target; what a controller does with fewer features is its own business (the laws of
``durablevs.control.laws`` fall back to the encoders, or dead reckoning, below ``min_features``).

Camera dropout: a camera that returns no image (all NaN), or sees none of its target features (the markers
left its view), is *dark* for that observation. The remaining cameras carry the loop: the controller still
steps on what is seen, but a dark observation can neither end the loop by tolerance (the dark camera cannot
confirm it) nor count as a stall (its error is over fewer features, not comparable with the best so far); a
controller with no estimate (every camera dark, no encoders) is waited for. Only ``dropout_patience``
consecutive dark observations end the loop ("lost").

Pixels are (c, m, 2) float64 in the OpenCV convention, NaN (both coordinates) where a feature is not seen; joints
are (n,) radians (metres for prismatic joints), absolute, in the robot's own joint space.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from durablevs.core.errors import DVSError

log = logging.getLogger(__name__)

REASONS = ("tolerance", "max_steps", "stalled", "lost")
IMPROVEMENT = 0.99  # an observation counts as progress when its error is below 99% of the best so far


class Controller(Protocol):
    """What ``servo`` drives: ``DVSInference``, ``DVSGradient``, ``CalibratedIBVS`` or any object with these two
    methods (and, optionally, a dict ``last`` describing the latest step, recorded in ``ServoResult.info``).

    target (c, m, 2) the target pixels, obs (c, m, 2) the current observation; q_meas (n,) the encoder reading or
    None on robots without encoders; q_base (n,) the encoders, else the joints last commanded (or ``q_start``).
    """

    def start(self, target: np.ndarray, q_meas: np.ndarray | None, obs: np.ndarray,
              q_base: np.ndarray | None = None) -> None:
        """Called once, with the first observation, before any step."""
        ...

    def step(self, obs: np.ndarray, q_meas: np.ndarray | None, q_base: np.ndarray) -> np.ndarray | None:
        """The joint increment dq (n,) to command from q_base (before bounding), or None when lost."""
        ...


@dataclass
class ServoConfig:
    """Stopping rule and step bounds of ``servo``.

    tol_px: stop once the mean pixel error (over features seen both now and in the target) is <= tol_px.
    max_steps: most commands sent. max_joint_step: largest move of any joint per command, radians (the step
    is scaled down as a whole, so its direction is kept). limits (n, 2): joint limits [lower, upper] (default:
    the robot's ``joint_limits`` if it has them). stall_step: stop when a command would move no joint more than
    this. patience: stop when the error has not improved by 1% on its best for this many observations
    (detections of rendered or real images jitter by a few hundredths of a pixel from pose to pose, so a
    tolerance below that is never met). min_features: fewer observed features than this and the DVS
    controllers do not infer from the image. dropout_patience: consecutive observations with a dark camera (see
    the module docstring) tolerated before the loop stops as "lost".
    """

    tol_px: float = 0.05
    max_steps: int = 40
    max_joint_step: float = 0.25
    limits: np.ndarray | None = None
    stall_step: float = 1e-7
    patience: int = 6
    min_features: int = 4
    dropout_patience: int = 10


@dataclass
class ServoResult:
    """One servo run: the trajectory, where it ended and why.

    errors (k+1,): mean pixel error of each observation against the target, over features seen in both (NaN: no
    feature in common). joints (k+1, n): the joints at each observation (the encoders, or on robots without
    encoders the joints commanded). steps: k, the commands sent. converged: the final error is within the
    tolerance and no camera is dark. reason: why the loop stopped, one of ``REASONS``: "tolerance" (converged),
    "max_steps", "stalled" (no 1% progress for ``patience`` observations, or a vanishing command) or "lost" (the
    controller had no estimate, no feature in common, or a camera dark for more than ``dropout_patience``
    observations). max_step: the largest joint move of any command (radians).
    true_errors (k+1,): the same errors against the true pixels, when ``servo`` was given a ``truth`` function
    (evaluation only), else None. info: the controller's ``last`` dict after each command (empty if it has none).
    dark_observations: observations with a dark camera (module docstring).
    """

    errors: np.ndarray
    joints: np.ndarray
    steps: int
    converged: bool
    reason: str
    max_step: float
    true_errors: np.ndarray | None = None
    info: list[dict] = field(default_factory=list)
    dark_observations: int = 0

    @property
    def final_error(self) -> float:
        """The mean pixel error of the last observation."""
        return float(self.errors[-1])

    @property
    def final_true_error(self) -> float:
        """The last true pixel error (NaN without a ``truth`` function)."""
        return float("nan") if self.true_errors is None else float(self.true_errors[-1])


def pixel_error(uv: np.ndarray, target: np.ndarray) -> float:
    """Mean distance (px) between uv and target (c, m, 2) over features finite in both; NaN if none."""
    d = np.linalg.norm(np.asarray(uv, dtype=np.float64) - np.asarray(target, dtype=np.float64), axis=-1)
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else float("nan")


def dark_cameras(uv: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(c,) bool: cameras with target features (finite in ``target`` (c, m, 2)) none of which is seen in
    ``uv`` (c, m, 2): no image, or the markers left the view."""
    seen = np.isfinite(np.asarray(uv, dtype=np.float64)).all(-1)
    wanted = np.isfinite(np.asarray(target, dtype=np.float64)).all(-1)
    return np.asarray(wanted.any(-1) & ~(seen & wanted).any(-1))


def bound_step(dq: np.ndarray, max_joint_step: float) -> np.ndarray:
    """Scale dq (n,) so that no joint moves more than max_joint_step (direction kept)."""
    big = float(np.abs(dq).max()) if dq.size else 0.0
    return dq * (max_joint_step / big) if big > max_joint_step else dq


def servo(cell, target_uv: np.ndarray, controller: Controller, config: ServoConfig | None = None, *,
          q_start: np.ndarray | None = None, truth: Callable[[], np.ndarray] | None = None,
          truth_target: np.ndarray | None = None) -> ServoResult:
    """Servo ``cell`` until its observed features reach ``target_uv`` (c, m, 2) (NaN = don't care).

    cell: a ``durablevs.hardware.interfaces.Cell`` (or anything with n_joints, read_joints, command_joints,
    observe, and optionally joint_limits (n, 2)). controller: see ``Controller``. config: ``ServoConfig()`` if
    None. q_start (n,): the joints last commanded, required for robots without encoders (commands are absolute).
    truth / truth_target: optional ``truth() -> (c, m, 2)`` true pixels of the current state and the true target
    pixels (default ``target_uv``), to record ``true_errors`` (evaluation only; the loop never uses them).
    Raises DVSError on a target that is not (c, m, 2), an observation of another shape, max_joint_step <= 0,
    or a robot without encoders and no q_start.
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
    dark_run = dark_total = 0
    for k in range(cfg.max_steps + 1):
        if k:
            obs = np.asarray(cell.observe(), dtype=np.float64)
            q_meas = cell.read_joints()
        err = pixel_error(obs, target)
        errors.append(err)
        joints.append(q_meas if q_meas is not None else q_cmd)
        if truth is not None:
            terr.append(pixel_error(truth(), truth_target if truth_target is not None else target))
        log.debug("servo: observation %d, error %.4f px", k, err)
        dark = bool(dark_cameras(obs, target).any())
        dark_run = dark_run + 1 if dark else 0
        dark_total += int(dark)
        if dark_run > cfg.dropout_patience:
            reason = "lost"
            break
        if not dark and err <= cfg.tol_px:
            reason = "tolerance"
            break
        if k == cfg.max_steps:
            break
        if dark:
            pass  # neither progress nor a stall: the error is over fewer features
        elif err < IMPROVEMENT * best:
            best, since_best = err, 0
        else:
            since_best += 1
            if since_best >= cfg.patience:
                reason = "stalled"
                break
        base = np.asarray(q_meas if q_meas is not None else q_cmd, dtype=np.float64)
        dq = controller.step(obs, q_meas, base)
        if dq is None or not np.all(np.isfinite(dq)):
            if dark:  # nothing to estimate from while the cameras are dark: wait for the next observation
                continue
            reason = "lost"
            break
        dq = bound_step(np.asarray(dq, dtype=np.float64).reshape(n), cfg.max_joint_step)
        q_new = base + dq
        if lo is not None:
            q_new = np.clip(q_new, lo, hi)
        move = float(np.abs(q_new - base).max())
        if move < cfg.stall_step:
            if dark:  # the remaining cameras are content; wait for the dark one to confirm
                continue
            reason = "stalled"
            break
        cell.command_joints(q_new)
        q_cmd = q_new
        steps += 1
        max_step = max(max_step, move)
        if hasattr(controller, "last"):
            info.append(dict(controller.last))
    errs = np.array(errors)
    log.debug("servo: %s after %d commands, final error %.4f px", reason, steps, errs[-1])
    return ServoResult(errors=errs, joints=np.array(joints, dtype=np.float64), steps=steps,
                       converged=bool(errs[-1] <= cfg.tol_px and dark_run == 0), reason=reason, max_step=max_step,
                       true_errors=np.array(terr) if truth is not None else None, info=info,
                       dark_observations=dark_total)
