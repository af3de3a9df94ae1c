"""Safety limits between durablevs and a real arm: every command is checked before the arm moves.

Index letters: n joints.

A vendor adapter (``durablevs.hardware.franka.FrankaDriver``, ``ur.URDriver``, ``xarm.XArmDriver``) is a thin
class over the vendor SDK with the methods of ``Driver``; ``SafeRobot`` wraps one and is the ``Robot`` that data
collection and servoing talk to. Before each command it checks, in this order, and raises a one-line
``DVSError`` without moving the arm on the first violation:

1. the joints are n finite numbers;
2. they lie within the joint limits (the datasheet limits shrunk by ``margin``, or the user's own);
3. no joint moves more than ``max_step`` radians from the joints read now;
4. with a workspace box, the flange position the vendor's own forward kinematics gives for the target lies
   inside it (only the target of each command is checked: keep ``max_step`` small so that the path in between
   stays near the box);
5. before the very first motion, ``confirm(message)`` returns True (the CLI asks on the terminal unless
   ``--yes``).

It then moves at ``speed_scale`` of the vendor's nominal speed, waits ``settle_s`` seconds and then until
the joints stop changing (``rest_tol``) so that a sample is taken at rest, and checks the driver's alarm
(``fault()``). ``move_to`` reaches a far target in several such commands.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from durablevs.core.errors import DVSError


class Driver(Protocol):
    """What a vendor adapter provides (radians, metres, the arm's own joint order from base to flange)."""

    n_joints: int
    joint_limits: np.ndarray  # (n, 2) datasheet [lower, upper]

    def read_joints(self) -> np.ndarray:
        """(n,) measured joints, radians."""
        ...

    def move_joints(self, q: np.ndarray, speed_scale: float) -> None:
        """Move to q (n,) at ``speed_scale`` in (0, 1] of the nominal speed; return when the motion is done."""
        ...

    def flange_position(self, q: np.ndarray) -> np.ndarray:
        """(3,) flange origin in the robot base frame at joints q, metres (the vendor's kinematics)."""
        ...

    def fault(self) -> str | None:
        """None when the arm is fine, else a one-line reason (protective stop, reflex, error code)."""
        ...

    def stop(self) -> None:
        """Stop any motion now."""
        ...

    def close(self) -> None:
        ...


@dataclass
class SafetyLimits:
    """The limits ``SafeRobot`` enforces.

    joint_limits: (n, 2) [lower, upper] radians, or None for the driver's datasheet limits shrunk by ``margin``.
    max_step: largest move of any joint per command, radians.
    speed_scale: fraction (0, 1] of the vendor's nominal joint speed.
    workspace: (3, 2) [[xmin, xmax], [ymin, ymax], [zmin, zmax]] metres in the robot base frame for the flange,
        or None (no box).
    settle_s: seconds waited after a motion before the command returns (samples are taken at rest).
    rest_tol, rest_dt, rest_max_s: after ``settle_s``, wait on until two joint readings ``rest_dt`` seconds apart
        differ by at most ``rest_tol`` radians (None: no such wait), at most ``rest_max_s`` seconds.
    margin: radians kept from the datasheet limits when ``joint_limits`` is None.
    """

    joint_limits: np.ndarray | None = None
    max_step: float = 0.3
    speed_scale: float = 0.2
    workspace: np.ndarray | None = None
    settle_s: float = 0.5
    rest_tol: float | None = 2e-5
    rest_dt: float = 0.05
    rest_max_s: float = 3.0
    margin: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.max_step <= 3.2:
            raise DVSError(f"max_step must be in (0, 3.2] radians, found {self.max_step}")
        if not 0 < self.speed_scale <= 1:
            raise DVSError(f"speed_scale must be in (0, 1], found {self.speed_scale}")
        if not 0 <= self.settle_s <= 30:
            raise DVSError(f"settle_s must be in [0, 30] seconds, found {self.settle_s}")
        if self.margin < 0:
            raise DVSError(f"margin must be >= 0 radians, found {self.margin}")
        if self.workspace is not None:
            box = np.asarray(self.workspace, dtype=np.float64)
            if box.shape != (3, 2) or not np.isfinite(box).all() or not (box[:, 0] < box[:, 1]).all():
                raise DVSError("workspace must be (3, 2) [[xmin, xmax], [ymin, ymax], [zmin, zmax]] with min < max, "
                               f"found {box.tolist()}")
            self.workspace = box


def parse_workspace(text: str) -> np.ndarray:
    """'xmin,xmax,ymin,ymax,zmin,zmax' (metres) -> (3, 2); DVSError (one line) otherwise."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise DVSError(f"--workspace must be six numbers xmin,xmax,ymin,ymax,zmin,zmax (metres), found '{text}'")
    return np.asarray(v, dtype=np.float64).reshape(3, 2)


class SafeRobot:
    """A ``durablevs.hardware.interfaces.Robot`` over a vendor ``Driver`` that checks ``SafetyLimits`` first.

    confirm: ``confirm(message) -> bool`` asked once before the first motion (None: no question, as with
        ``--yes``). A False answer raises DVSError and nothing moves.
    sleep: the clock's sleep (tests pass a fake).
    ``readback_error`` is the largest |joints read after a command - joints commanded| seen so far (radians).
    """

    def __init__(self, driver: Driver, limits: SafetyLimits | None = None, *, confirm: Callable | None = None,
                 sleep: Callable[[float], None] = time.sleep):
        self.driver = driver
        self.limits = limits or SafetyLimits()
        self.n_joints = int(driver.n_joints)
        n = self.n_joints
        if self.limits.joint_limits is None:
            lim = np.asarray(driver.joint_limits, dtype=np.float64).copy()
            lim[:, 0] += self.limits.margin
            lim[:, 1] -= self.limits.margin
        else:
            lim = np.asarray(self.limits.joint_limits, dtype=np.float64)
        if lim.shape != (n, 2) or not (lim[:, 0] < lim[:, 1]).all():
            raise DVSError(f"joint limits must be ({n}, 2) [lower, upper] with lower < upper, found {lim.tolist()}")
        self.joint_limits = lim
        self.confirm = confirm
        self.sleep = sleep
        self.confirmed = confirm is None
        self.commands = 0
        self.readback_error = 0.0

    def read_joints(self) -> np.ndarray:
        q = np.asarray(self.driver.read_joints(), dtype=np.float64).reshape(-1)
        if q.shape != (self.n_joints,) or not np.isfinite(q).all():
            raise DVSError(f"the robot reported joints {q.tolist()}, expected {self.n_joints} finite numbers")
        return q

    def check_target(self, q) -> np.ndarray:
        """q as (n,) float64 if it is finite, within the joint limits and (with a box) puts the flange inside
        the workspace, else DVSError (one line). The step is not checked. Nothing moves."""
        n = self.n_joints
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (n,) or not np.isfinite(q).all():
            raise DVSError(f"safety: a command must be {n} finite joint values, found {q.tolist()}")
        lo, hi = self.joint_limits[:, 0], self.joint_limits[:, 1]
        bad = np.flatnonzero((q < lo) | (q > hi))
        if bad.size:
            j = int(bad[0])
            raise DVSError(f"safety: joint {j + 1} command {q[j]:.4f} rad is outside its limits "
                           f"[{lo[j]:.4f}, {hi[j]:.4f}]; nothing moved")
        box = self.limits.workspace
        if box is not None:
            p = np.asarray(self.driver.flange_position(q), dtype=np.float64).reshape(3)
            out = np.flatnonzero((p < box[:, 0]) | (p > box[:, 1]))
            if out.size:
                a = int(out[0])
                raise DVSError(f"safety: the flange would be at {'xyz'[a]} = {p[a]:.4f} m, outside the workspace box "
                               f"[{box[a, 0]:.4f}, {box[a, 1]:.4f}]; nothing moved")
        return q

    def check(self, q) -> np.ndarray:
        """``check_target`` and the step from the joints read now: q (n,) or DVSError (one line). Nothing moves."""
        q = self.check_target(q)
        step = np.abs(q - self.read_joints())
        j = int(step.argmax())
        if step[j] > self.limits.max_step:
            raise DVSError(f"safety: joint {j + 1} would move {step[j]:.4f} rad in one command, more than max_step "
                           f"{self.limits.max_step:.4f}; nothing moved")
        return q

    def command_joints(self, q) -> None:
        """Check, confirm before the first motion, move, settle, check the alarm."""
        q = self.check(q)
        if not self.confirmed:
            msg = (f"about to move the robot (speed {self.limits.speed_scale:.0%}, at most "
                   f"{self.limits.max_step:.2f} rad per joint per command). Is the workspace clear?")
            if self.confirm is None or not self.confirm(msg):
                raise DVSError("the first motion was not confirmed; nothing moved (pass --yes to skip the question)")
            self.confirmed = True
        self.driver.move_joints(q, self.limits.speed_scale)
        self.commands += 1
        self.settle()
        why = self.driver.fault()
        if why:
            raise DVSError(f"robot alarm: {why}")
        self.readback_error = max(self.readback_error, float(np.abs(self.read_joints() - q).max()))

    def settle(self) -> None:
        """Wait ``settle_s``, then (with ``rest_tol``) until two readings ``rest_dt`` apart differ by at most
        ``rest_tol`` radians on every joint, for at most ``rest_max_s`` more seconds."""
        L = self.limits
        if L.settle_s > 0:
            self.sleep(L.settle_s)
        if L.rest_tol is None:
            return
        waited, q = 0.0, self.read_joints()
        while waited < L.rest_max_s:
            self.sleep(L.rest_dt)
            waited += L.rest_dt
            q_new = self.read_joints()
            if np.abs(q_new - q).max() <= L.rest_tol:
                return
            q = q_new

    def move_to(self, q, max_commands: int = 1000) -> None:
        """Reach q in checked commands of at most 0.95 ``max_step`` per joint, each one from the joints read
        after the previous (so the arm's tracking error never adds up to a step over the limit). The
        intermediate joints are checked like the target (limits, box)."""
        q = self.check_target(q)
        step = 0.95 * self.limits.max_step
        for _ in range(max_commands):
            cur = self.read_joints()
            d = q - cur
            far = float(np.abs(d).max())
            if far <= step:
                self.command_joints(q)
                return
            self.command_joints(cur + d * (step / far))
        raise DVSError(f"the robot did not reach the target in {max_commands} commands")

    def stop(self) -> None:
        self.driver.stop()

    def close(self) -> None:
        try:
            self.driver.stop()
        finally:
            self.driver.close()


def ask_on_terminal(message: str) -> bool:
    """``confirm`` for the CLI: the question on stderr, True only for an answer starting with y."""
    sys.stderr.write(message + " [y/N] ")
    sys.stderr.flush()
    try:
        answer = input()
    except EOFError:
        return False
    return answer.strip().lower().startswith("y")
