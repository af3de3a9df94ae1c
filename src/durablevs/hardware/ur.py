"""Universal Robots (UR3/5/10/16/20, CB3 and e-Series) through ur_rtde (``pip install durablevs[ur]``).

Index letters: n = 6 joints (base, shoulder, elbow, wrist 1, wrist 2, wrist 3: RTDE's order, radians).

**Untested on hardware**: the unit tests run this class against a fake of the two RTDE interfaces and check
the conversions (joint order, radians, speeds from the safety scale, flange position from the controller's
forward kinematics with a zero TCP offset). The ur_rtde calls used: ``RTDEControlInterface(host)``
(``moveJ(q, speed, acceleration)``, ``getForwardKinematics(q, tcp_offset)``, ``stopJ(a)``, ``stopScript()``,
``disconnect()``) and ``RTDEReceiveInterface(host)`` (``getActualQ()``, ``isProtectiveStopped()``,
``isEmergencyStopped()``, ``disconnect()``), as documented for ur_rtde 1.6.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError

UR_LIMITS = np.array([[-2 * np.pi, 2 * np.pi]] * 6)  # every joint +-360 deg (UR e-Series user manual)
NOMINAL_SPEED = 1.05  # rad/s, ur_rtde's moveJ default; the safety speed scale multiplies it
NOMINAL_ACCELERATION = 1.4  # rad/s^2, ur_rtde's moveJ default


class URDriver:
    """A UR arm at ``host`` (its IP address; the controller must be in remote control for RTDE control).

    control, receive: already made ``RTDEControlInterface`` / ``RTDEReceiveInterface`` objects (tests pass
    fakes) instead of connecting.
    """

    n_joints = 6

    def __init__(self, host: str, *, control=None, receive=None):
        if control is None or receive is None:
            try:
                import rtde_control
                import rtde_receive
            except ImportError:
                raise DVSError("UR robots need ur_rtde: pip install 'durablevs[ur]'") from None
            try:
                receive = receive or rtde_receive.RTDEReceiveInterface(host)
                control = control or rtde_control.RTDEControlInterface(host)
            except Exception as e:  # ur_rtde raises RuntimeError for an unreachable or busy controller
                raise DVSError(f"could not connect to the UR controller at {host}: {str(e).splitlines()[0]}") from None
        self.control = control
        self.receive = receive
        self.host = host
        self.joint_limits = UR_LIMITS.copy()

    def read_joints(self) -> np.ndarray:
        q = np.asarray(self.receive.getActualQ(), dtype=np.float64).reshape(-1)
        if q.shape != (6,):
            raise DVSError(f"the UR controller reported {q.size} joint values, expected 6")
        return q

    def move_joints(self, q: np.ndarray, speed_scale: float) -> None:
        q_list = [float(x) for x in np.asarray(q, dtype=np.float64).reshape(6)]
        ok = self.control.moveJ(q_list, NOMINAL_SPEED * speed_scale, NOMINAL_ACCELERATION * speed_scale, False)
        if not ok:
            raise DVSError("the UR controller refused moveJ (protective stop, not in remote control, or unreachable)")

    def flange_position(self, q: np.ndarray) -> np.ndarray:
        pose = self.control.getForwardKinematics([float(x) for x in np.asarray(q).reshape(6)], [0.0] * 6)
        return np.asarray(pose[:3], dtype=np.float64)  # [x, y, z, rx, ry, rz], metres (base frame)

    def fault(self) -> str | None:
        if self.receive.isEmergencyStopped():
            return "UR emergency stop"
        if self.receive.isProtectiveStopped():
            return "UR protective stop"
        return None

    def stop(self) -> None:
        self.control.stopJ(2.0)

    def close(self) -> None:
        for part, calls in ((self.control, ("stopScript", "disconnect")), (self.receive, ("disconnect",))):
            for name in calls:
                f = getattr(part, name, None)
                if callable(f):
                    f()
