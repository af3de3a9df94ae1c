"""UFactory xArm 5/6/7 through the xArm Python SDK (``pip install durablevs[xarm]``, xarm-python-sdk).

Index letters: n joints (5, 6 or 7; joint 1 at the base).

**Untested on hardware**: the unit tests run this class against a fake ``XArmAPI`` and check the conversions.
The SDK is used in degrees (its default, ``is_radian=False``) and durablevs in radians, so every angle is
converted here: ``get_servo_angle`` returns degrees for all axes (the list may be longer than n: the first n
are the arm's), ``set_servo_angle(angle=degrees, speed=deg/s, mvacc=deg/s^2, wait=True)`` moves, and
``get_forward_kinematics`` returns [x, y, z] in millimetres (converted to metres) for the TCP configured on
the controller (set its TCP offset to zero so that it is the flange). Every SDK call returns an error code
(0 = fine); any other code is a one-line DVSError.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError

# joint limits in degrees (xArm user manual)
XARM_LIMITS_DEG = {
    5: [[-360, 360], [-118, 120], [-225, 11], [-97, 180], [-360, 360]],
    6: [[-360, 360], [-118, 120], [-225, 11], [-360, 360], [-97, 180], [-360, 360]],
    7: [[-360, 360], [-118, 120], [-360, 360], [-11, 225], [-360, 360], [-97, 180], [-360, 360]],
}
NOMINAL_SPEED_DEG = 60.0  # deg/s at speed scale 1 (the arm's joint maximum is 180 deg/s)
NOMINAL_ACC_DEG = 500.0  # deg/s^2


class XArmDriver:
    """An xArm at ``host`` with n_joints 5, 6 or 7. api: an already made ``XArmAPI`` (tests pass a fake)."""

    def __init__(self, host: str, *, n_joints: int = 6, api=None):
        if n_joints not in XARM_LIMITS_DEG:
            raise DVSError(f"xArm n_joints must be 5, 6 or 7, found {n_joints}")
        self.n_joints = int(n_joints)
        self.joint_limits = np.radians(np.array(XARM_LIMITS_DEG[n_joints], dtype=np.float64))
        if api is None:
            try:
                from xarm.wrapper import XArmAPI
            except ImportError:
                raise DVSError("xArm robots need the xArm SDK: pip install 'durablevs[xarm]'") from None
            try:
                api = XArmAPI(host, is_radian=False)
            except Exception as e:  # the SDK raises for an unreachable controller
                raise DVSError(f"could not connect to the xArm at {host}: {str(e).splitlines()[0]}") from None
            for call, arg in (("motion_enable", True), ("set_mode", 0), ("set_state", 0)):
                self._ok(getattr(api, call)(arg), call)
        self.api = api
        self.host = host

    @staticmethod
    def _ok(code, what: str) -> None:
        code = code[0] if isinstance(code, tuple) else code
        if code != 0:
            raise DVSError(f"xArm {what} returned error code {code} (see the SDK's API code table)")

    def read_joints(self) -> np.ndarray:
        code, deg = self.api.get_servo_angle(is_radian=False)
        self._ok(code, "get_servo_angle")
        deg = np.asarray(deg, dtype=np.float64).reshape(-1)
        if deg.size < self.n_joints:
            raise DVSError(f"xArm reported {deg.size} joint angles, expected at least {self.n_joints}")
        return np.radians(deg[: self.n_joints])

    def move_joints(self, q: np.ndarray, speed_scale: float) -> None:
        deg = np.degrees(np.asarray(q, dtype=np.float64).reshape(self.n_joints))
        code = self.api.set_servo_angle(angle=[float(x) for x in deg], speed=NOMINAL_SPEED_DEG * speed_scale,
                                        mvacc=NOMINAL_ACC_DEG * speed_scale, is_radian=False, wait=True)
        self._ok(code, "set_servo_angle")

    def flange_position(self, q: np.ndarray) -> np.ndarray:
        deg = np.degrees(np.asarray(q, dtype=np.float64).reshape(self.n_joints))
        code, pose = self.api.get_forward_kinematics([float(x) for x in deg], input_is_radian=False,
                                                     return_is_radian=True)
        self._ok(code, "get_forward_kinematics")
        return np.asarray(pose[:3], dtype=np.float64) / 1000.0  # mm -> m

    def fault(self) -> str | None:
        code = int(getattr(self.api, "error_code", 0) or 0)
        return f"xArm error code {code}" if code else None

    def stop(self) -> None:
        self.api.set_state(4)  # 4 = stop (the SDK's motion state)

    def close(self) -> None:
        self.api.disconnect()
