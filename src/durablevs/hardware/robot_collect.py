"""Data from a real cell: random joint targets around the current pose, each sample taken at rest.

Index letters: T samples, n joints, c cameras, m features.

``collect_at_rest`` draws each target uniformly in ``start +- spread`` (clipped to the safety joint limits);
a target the safety layer would refuse (joint limits, the workspace box) is redrawn before anything moves.
The arm reaches it through ``SafeRobot.move_to`` (steps of at most ``max_step``, each followed by the settle
time), the cameras are read, then the joints. A sample where no camera sees a marker is redrawn. At the end
the arm goes back to where it started. ``timestamps`` (T, 1 + c) holds the time (``time.time()``, seconds) of
the joint reading and of each camera's image.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.hardware.safety import SafeRobot


def collect_at_rest(robot: SafeRobot, cameras, samples: int, *, spread=0.2, seed: int = 0, max_tries: int = 100,
                    progress: Callable | None = None, clock: Callable[[], float] = time.time,
                    return_home: bool = True) -> dict:
    """``samples`` observations -> dataset arrays ``joints`` (T, n), ``pixels`` (T, c, m, 2), ``actions``
    (T-1, n), ``timestamps`` (T, 1 + c), ``redrawn`` (scalar).

    robot: a ``SafeRobot``. cameras: a ``CameraRig`` (``observe() -> (c, m, 2)``; ``last_timestamps`` (c,) if it
    has them, else the clock after ``observe``; ``last_joints`` (n,) if it knows the joints its images were taken
    at, as ``durablevs.sim.franky_sim.TwinRig`` does, else the joints read after the images). spread: scalar or
    (n,) radians.
    """
    T = int(samples)
    if T < 1:
        raise DVSError(f"samples must be >= 1, found {samples}")
    n = robot.n_joints
    start = robot.read_joints()
    spread = np.broadcast_to(np.asarray(spread, dtype=np.float64), (n,))
    if not (np.isfinite(spread).all() and (spread > 0).all()):
        raise DVSError(f"spread must be > 0 radians, found {spread.tolist()}")
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    rng = np.random.default_rng(int(seed))
    joints, pixels, stamps = [], [], []
    redrawn = 0
    if progress:
        progress(0, T, 0)
    for t in range(T):
        for _ in range(int(max_tries)):
            q = np.clip(start + rng.uniform(-1.0, 1.0, n) * spread, lo, hi)
            try:
                robot.check_target(q)
            except DVSError:  # outside the box: draw again, nothing moved
                redrawn += 1
                continue
            robot.move_to(q)
            pix = np.asarray(cameras.observe(), dtype=np.float64)
            t_img = getattr(cameras, "last_timestamps", None)
            t_img = [clock()] * pix.shape[0] if t_img is None else list(t_img)
            if np.isfinite(pix).all(-1).any():
                break
            redrawn += 1
        else:
            raise DVSError(f"sample {t}: {max_tries} targets in a row were outside the workspace box or showed no "
                           "marker to any camera; reduce --spread, widen --workspace or move the cameras")
        q_rig = getattr(cameras, "last_joints", None)  # a simulated rig knows the joints it rendered at
        q_read = robot.read_joints() if q_rig is None else np.asarray(q_rig, dtype=np.float64)
        stamps.append([clock()] + t_img)
        joints.append(q_read)
        pixels.append(pix)
        if progress:
            progress(t + 1, T, redrawn)
    if return_home:
        robot.move_to(start)
    J = np.stack(joints)
    return {"joints": J, "pixels": np.stack(pixels), "actions": np.diff(J, axis=0),
            "timestamps": np.asarray(stamps, dtype=np.float64), "redrawn": np.asarray(float(redrawn))}
