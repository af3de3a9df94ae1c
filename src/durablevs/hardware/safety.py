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
the joints stop changing (``rest_tol``, ``rest_readings``) so that a sample is taken at rest, and checks the
driver's alarm (``fault()``). With ``corrections`` (or a driver that asks for them, ``settle_corrections``: the
Franka adapter), it then reads the joints back and re-commands the residual of the joints that stopped more than
``correct_tol`` away from the asked ones, at most that many times, each correction ending with a move the way
the command went (``correct_residual``); each is checked like a command (a correction that would break a limit
is not sent) and a residual over ``correct_max`` is not chased. ``readback_error`` compares the joints read at
the end with the joints *asked for*. ``move_to`` reaches a far target in several such commands (only the last
one is corrected).
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from durablevs.core.errors import DVSError

log = logging.getLogger(__name__)


class Driver(Protocol):
    """What a vendor adapter provides (radians, metres, the arm's own joint order from base to flange).

    A driver may also set ``settle_corrections`` (int): the read-back corrections ``SafeRobot`` makes after
    each command when ``SafetyLimits.corrections`` is None (0 for a driver without the attribute).
    """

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
    rest_tol, rest_dt, rest_max_s, rest_readings: after ``settle_s``, wait on until ``rest_readings`` joint
        readings ``rest_dt`` seconds apart lie within ``rest_tol`` radians of each other (None: no such wait), at
        most ``rest_max_s`` seconds. More than two readings tell a joint at rest from one turning round.
    margin: radians kept from the datasheet limits when ``joint_limits`` is None.
    corrections: after a command has settled, at most this many re-commands of the read-back residual (None:
        the driver's ``settle_corrections``, 0 when it has none).
    correct_tol: radians; a joint read back further than this from the asked joint is corrected (the others
        keep their command).
    correct_max: radians; a residual larger than this is not chased (something stopped the arm: the error
        stays in ``readback_error``).
    correct_backoff: radians; a correction against the direction the joint came from goes this far past its
        target first and comes back forward (``SafeRobot.correct_residual``); None: straight to it.
    """

    joint_limits: np.ndarray | None = None
    max_step: float = 0.3
    speed_scale: float = 0.2
    workspace: np.ndarray | None = None
    settle_s: float = 0.5
    rest_tol: float | None = 2e-5
    rest_dt: float = 0.05
    rest_max_s: float = 3.0
    rest_readings: int = 2
    margin: float = 0.05
    corrections: int | None = None
    correct_tol: float = 2.5e-4
    correct_max: float = 0.02
    correct_backoff: float | None = 5e-3

    def __post_init__(self) -> None:
        if not 0 < self.max_step <= 3.2:
            raise DVSError(f"max_step must be in (0, 3.2] radians, found {self.max_step}")
        if not 0 < self.speed_scale <= 1:
            raise DVSError(f"speed_scale must be in (0, 1], found {self.speed_scale}")
        if not 0 <= self.settle_s <= 30:
            raise DVSError(f"settle_s must be in [0, 30] seconds, found {self.settle_s}")
        if not 2 <= self.rest_readings <= 100:
            raise DVSError(f"rest_readings must be in [2, 100], found {self.rest_readings}")
        if self.margin < 0:
            raise DVSError(f"margin must be >= 0 radians, found {self.margin}")
        if self.corrections is not None and not 0 <= self.corrections <= 10:
            raise DVSError(f"corrections must be in [0, 10] (or None: the driver's), found {self.corrections}")
        if self.correct_backoff is not None and not 0 < self.correct_backoff <= 0.05:
            raise DVSError(f"correct_backoff must be in (0, 0.05] radians, found {self.correct_backoff}")
        if not 0 < self.correct_tol < self.correct_max:
            raise DVSError(f"correct_tol and correct_max must satisfy 0 < correct_tol < correct_max (radians), "
                           f"found {self.correct_tol}, {self.correct_max}")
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
    ``readback_error`` is the largest |joints read after a command - joints asked for| seen so far (radians),
    after the corrections; ``commands`` counts every motion sent, ``corrected`` the corrections among them.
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
        self.corrected = 0
        self.readback_error = 0.0
        c = self.limits.corrections
        self.corrections = int(getattr(driver, "settle_corrections", 0) if c is None else c)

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

    def command_joints(self, q, correct: bool = True) -> None:
        """Check, confirm before the first motion, move, settle, check the alarm; then (``correct``) read back and
        re-command the residual at most ``corrections`` times (see ``correct_residual``)."""
        q = self.check(q)
        if not self.confirmed:
            msg = (f"about to move the robot (speed {self.limits.speed_scale:.0%}, at most "
                   f"{self.limits.max_step:.2f} rad per joint per command). Is the workspace clear?")
            if self.confirm is None or not self.confirm(msg):
                raise DVSError("the first motion was not confirmed; nothing moved (pass --yes to skip the question)")
            self.confirmed = True
        approach = np.sign(q - self.read_joints())
        self._move(q)
        q_read = self.correct_residual(q, approach) if correct else self.read_joints()
        self.readback_error = max(self.readback_error, float(np.abs(q_read - q).max()))

    def _move(self, q: np.ndarray) -> None:
        """Send one checked command, settle, check the alarm."""
        self.driver.move_joints(q, self.limits.speed_scale)
        self.commands += 1
        self.settle()
        why = self.driver.fault()
        if why:
            raise DVSError(f"robot alarm: {why}")

    def correct_residual(self, q: np.ndarray, approach: np.ndarray | None = None) -> np.ndarray:
        """After a command to q (n,) has settled: while some joint reads back more than ``correct_tol`` from q
        (and none more than ``correct_max``), command those joints to (their last command - their residual), at
        most ``corrections`` times. Each correction ends moving the way the command did (``approach`` (n,): the
        sign of each joint's move, 0 for either way): a joint whose correction goes back first goes
        ``correct_backoff`` radians past its new command and then comes forward to it, so that an offset that
        depends on the direction of approach (a wrist limit cycle, backlash) is the one that was measured. Every
        command is checked (limits, box, step) and settled like any other; a correction that fails a check is not
        sent. The joints read at the end (n,)."""
        L = self.limits
        q_read, cmd = self.read_joints(), q
        d = np.zeros_like(q) if approach is None else np.asarray(approach, dtype=np.float64)
        for _ in range(self.corrections):
            r = q_read - q
            off = np.abs(r) > L.correct_tol
            if not off.any() or np.abs(r).max() > L.correct_max:
                break
            new = np.where(off, cmd - r, cmd)
            back = off & (d != 0) & (np.sign(new - cmd) == -d) & (L.correct_backoff is not None)
            pre = np.where(back, new - d * (L.correct_backoff or 0.0), new)
            try:
                steps = [self.check_target(c) for c in ((pre, new) if back.any() else (new,))]
            except DVSError as e:
                log.info(f"read-back correction not sent: {e}")
                break
            for c in steps:
                self._move(self.check(c))
            cmd = new
            self.corrected += 1
            q_read = self.read_joints()
        return q_read

    def settle(self) -> None:
        """Wait ``settle_s``, then (with ``rest_tol``) until the last ``rest_readings`` readings, ``rest_dt``
        apart, lie within ``rest_tol`` radians of each other on every joint, for at most ``rest_max_s`` more
        seconds."""
        L = self.limits
        if L.settle_s > 0:
            self.sleep(L.settle_s)
        if L.rest_tol is None:
            return
        waited, qs = 0.0, [self.read_joints()]
        while waited < L.rest_max_s:
            self.sleep(L.rest_dt)
            waited += L.rest_dt
            qs = (qs + [self.read_joints()])[-L.rest_readings:]
            if len(qs) == L.rest_readings and np.ptp(np.stack(qs), axis=0).max() <= L.rest_tol:
                return

    def move_to(self, q, max_commands: int = 1000) -> None:
        """Reach q in checked commands of at most 0.95 ``max_step`` per joint, each one from the joints read
        after the previous (so the arm's tracking error never adds up to a step over the limit). The
        intermediate joints are checked like the target (limits, box); only the last command is corrected."""
        q = self.check_target(q)
        step = 0.95 * self.limits.max_step
        for _ in range(max_commands):
            cur = self.read_joints()
            d = q - cur
            far = float(np.abs(d).max())
            if far <= step:
                self.command_joints(q)
                return
            self.command_joints(cur + d * (step / far), correct=False)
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
