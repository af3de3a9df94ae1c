"""Franka (FR3, Panda) through franky (``pip install durablevs[franka]``, which installs ``franky-control``).

Index letters: n = 7 joints.

``FrankaDriver`` is the ``durablevs.hardware.safety.Driver`` for a Franka arm: joint motions with
``franky.JointMotion`` (the planner of franky, scaled by ``relative_dynamics_factor`` = the safety speed scale),
joints from ``current_joint_positions``, flange positions from franky's own robot model (``Frame.Flange``).
franky speaks the libfranka network protocol, so the same class drives a real arm (FCI enabled, real-time
kernel) and franky-sim on a loopback address (``realtime=False``). franky is imported here, at construction:
``durablevs`` imports without it.

``settle_corrections = 3``: ``SafeRobot`` reads the joints back after each command has settled and re-commands
the residual of the joints that stopped more than ``SafetyLimits.correct_tol`` from the asked ones, at most three
times, each correction ending with a move the way the command went and checked like a command
(``SafeRobot.correct_residual``). ``read_joints`` averages ``read_window_s`` (20 ms) of franky's 1 kHz states.
franky's motion ends exactly on the target (``q_d`` equals it); what the arm does after that is its joint
controller's. On franky-sim that matters for joint 7: its PD (kp 2000, kd 200 at 1 kHz, the torque computed
outside MuJoCo's implicit integration) against joint 7's ~0.076 kg m^2 (armature included) gives kd dt / I = 2.6
> 2, a discretely unstable velocity loop. After a motion the wrist sits in a period-2 limit cycle at the 12 N m
torque limit whose centre is about +-1.77 mrad from the held target; the averaged reading finds the centre and
the correction moves it onto the target. The joint impedance cannot be changed instead: franky-sim acknowledges
``set_joint_impedance`` without applying it. On a real arm a correction is sent only where a joint stops more
than ``correct_tol`` (0.25 mrad by default) from the asked position. The measurements: docs/hardware.md and
``durablevs.experiments.franky_wrist``.
"""

from __future__ import annotations

import time

import numpy as np

from durablevs.core.errors import DVSError

# datasheet joint limits, radians (Franka FR3 and Panda product manuals)
FR3_LIMITS = np.array([[-2.7437, 2.7437], [-1.7837, 1.7837], [-2.9007, 2.9007], [-3.0421, -0.1518],
                       [-2.8065, 2.8065], [0.5445, 4.5169], [-3.0159, 3.0159]])
PANDA_LIMITS = np.array([[-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973], [-3.0718, -0.0698],
                         [-2.8973, 2.8973], [-0.0175, 3.7525], [-2.8973, 2.8973]])


def import_franky():
    """The franky module, or DVSError (one line) saying how to install it."""
    try:
        import franky
    except ImportError:
        raise DVSError("Franka robots need franky: pip install 'durablevs[franka]' (franky-control)") from None
    return franky


class FrankaDriver:
    """A Franka arm at ``host`` (its FCI address, or a franky-sim loopback address).

    model: "fr3" or "panda" (joint limits). realtime: False for a simulator or a kernel without real-time
    scheduling (libfranka refuses to start otherwise). robot: an already connected ``franky.Robot`` (or a
    stand-in with its attributes, for tests) instead of connecting to ``host``. read_window_s: ``read_joints``
    averages the reported joints over this many seconds. sleep, clock: the clock (tests pass fakes).
    """

    n_joints = 7
    settle_corrections = 3

    def __init__(self, host: str, *, model: str = "fr3", realtime: bool = True, robot=None,
                 read_window_s: float = 0.02, sleep=time.sleep, clock=time.monotonic):
        if model not in ("fr3", "panda"):
            raise DVSError(f"Franka model must be 'fr3' or 'panda', found '{model}'")
        if not 0 <= read_window_s <= 1:
            raise DVSError(f"read_window_s must be in [0, 1] seconds, found {read_window_s}")
        self.read_window_s = float(read_window_s)
        self.sleep, self.clock = sleep, clock
        self.joint_limits = (FR3_LIMITS if model == "fr3" else PANDA_LIMITS).copy()
        self._franky = import_franky() if robot is None else None
        if robot is None:
            fr = import_franky()
            cfg = fr.RealtimeConfig.Enforce if realtime else fr.RealtimeConfig.Ignore
            try:
                robot = fr.Robot(host, realtime_config=cfg)
            except Exception as e:  # franky raises its own exception types (network, realtime, protocol)
                raise DVSError(f"could not connect to the Franka at {host}: {str(e).splitlines()[0]}") from None
        self.robot = robot
        self.host = host

    def read_joints(self) -> np.ndarray:
        """(7,) the mean of the joint positions franky reports over ``read_window_s`` seconds (one reading with
        0): the 1 kHz state averaged over a few periods, so that a joint vibrating in place (franky-sim's wrist,
        encoder noise) reads at the centre of its motion."""
        qs = [self._read_once()]
        t_end = self.clock() + self.read_window_s
        while self.clock() < t_end:
            self.sleep(0.001)
            qs.append(self._read_once())
        return np.mean(qs, axis=0)

    def _read_once(self) -> np.ndarray:
        return np.asarray(self.robot.current_joint_positions, dtype=np.float64).reshape(7)

    def _move(self, q: np.ndarray) -> None:
        fr = self._franky or import_franky()
        try:
            self.robot.move(fr.JointMotion([float(x) for x in q]))
        except Exception as e:  # a reflex or a protocol error: recover so that the arm can be used again
            reason = str(e).splitlines()[0] if str(e) else type(e).__name__
            try:
                self.robot.recover_from_errors()
            except Exception:  # noqa: S110 - the motion error below is the one to report
                pass
            raise DVSError(f"Franka motion failed: {reason}") from None

    def move_joints(self, q: np.ndarray, speed_scale: float) -> None:
        q = np.asarray(q, dtype=np.float64).reshape(7)
        self.robot.relative_dynamics_factor = float(speed_scale)
        self._move(q)

    def flange_position(self, q: np.ndarray) -> np.ndarray:
        fr = self._franky or import_franky()
        st = self.robot.state
        T = self.robot.model.pose(fr.Frame.Flange, np.asarray(q, dtype=np.float64).reshape(7), st.F_T_EE, st.EE_T_K)
        return np.asarray(T.translation, dtype=np.float64).reshape(3)

    def fault(self) -> str | None:
        return "the Franka reports an error (reflex or communication)" if bool(self.robot.has_errors) else None

    def stop(self) -> None:
        try:
            self.robot.stop()
        except Exception:  # stopping an idle arm may raise in franky; the arm is stopped either way
            pass

    def close(self) -> None:
        self.robot = None
