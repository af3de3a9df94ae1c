"""UR (ur_rtde) and xArm (xArm SDK) adapters against fakes of their SDK objects: units, joint order, degrees
vs radians, speeds, error codes. Franka (franky) with a fake robot where franky is installed."""

import importlib.util

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.hardware.connect import open_driver, parse_camera_spec, parse_robot_url
from durablevs.hardware.safety import SafeRobot, SafetyLimits
from durablevs.hardware.ur import NOMINAL_ACCELERATION, NOMINAL_SPEED, URDriver
from durablevs.hardware.xarm import NOMINAL_SPEED_DEG, XArmDriver


class FakeRTDE:
    """Both RTDE interfaces in one object: remembers calls, answers like ur_rtde."""

    def __init__(self):
        self.q = [0.1, -1.2, 1.3, -0.4, 0.5, 0.6]  # base, shoulder, elbow, wrist 1-3, radians
        self.calls = []
        self.protective = self.emergency = False

    def getActualQ(self):
        return list(self.q)

    def moveJ(self, q, speed, acceleration, asynchronous):
        self.calls.append(("moveJ", list(q), speed, acceleration, asynchronous))
        self.q = list(q)
        return True

    def getForwardKinematics(self, q, tcp_offset):
        self.calls.append(("fk", list(q), list(tcp_offset)))
        return [0.4, -0.1, 0.3, 0.0, 3.14, 0.0]

    def isProtectiveStopped(self):
        return self.protective

    def isEmergencyStopped(self):
        return self.emergency

    def stopJ(self, a):
        self.calls.append(("stopJ", a))

    def stopScript(self):
        self.calls.append(("stopScript",))

    def disconnect(self):
        self.calls.append(("disconnect",))


def test_ur_radians_in_rtde_order_and_scaled_speed():
    f = FakeRTDE()
    d = URDriver("10.0.0.2", control=f, receive=f)
    np.testing.assert_array_equal(d.read_joints(), f.q)
    r = SafeRobot(d, SafetyLimits(speed_scale=0.25, settle_s=0, max_step=0.5))
    target = np.array(f.q) + [0.1, 0, 0, 0, 0, -0.2]
    r.command_joints(target)
    name, q, speed, acc, asyn = f.calls[-1]
    assert name == "moveJ" and asyn is False
    np.testing.assert_allclose(q, target)  # no reordering, no unit change
    assert speed == pytest.approx(0.25 * NOMINAL_SPEED) and acc == pytest.approx(0.25 * NOMINAL_ACCELERATION)
    np.testing.assert_allclose(d.flange_position(target), [0.4, -0.1, 0.3])
    assert f.calls[-1][2] == [0.0] * 6  # zero TCP offset: the flange
    f.protective = True
    assert d.fault() == "UR protective stop"
    d.close()
    assert ("stopScript",) in f.calls and ("disconnect",) in f.calls


class FakeXArm:
    """XArmAPI in degrees (is_radian=False), millimetres, error codes; 7 angles reported for any arm."""

    def __init__(self):
        self.deg = [10.0, -20.0, -30.0, 40.0, 50.0, -60.0, 0.0]
        self.calls = []
        self.error_code = 0
        self.code = 0

    def get_servo_angle(self, is_radian=None):
        assert is_radian is False
        return self.code, list(self.deg)

    def set_servo_angle(self, angle=None, speed=None, mvacc=None, is_radian=None, wait=False):
        self.calls.append(("set", list(angle), speed, mvacc, is_radian, wait))
        self.deg = list(angle) + [0.0]
        return self.code

    def get_forward_kinematics(self, angles, input_is_radian=None, return_is_radian=None):
        self.calls.append(("fk", list(angles), input_is_radian))
        return self.code, [250.0, -100.0, 400.0, 3.1, 0.0, 0.0]

    def set_state(self, s):
        self.calls.append(("state", s))

    def disconnect(self):
        self.calls.append(("disconnect",))


def test_xarm_degrees_millimetres_and_error_codes():
    api = FakeXArm()
    d = XArmDriver("192.168.1.5", n_joints=6, api=api)
    q = d.read_joints()
    np.testing.assert_allclose(q, np.radians([10, -20, -30, 40, 50, -60]))  # first 6 of 7, degrees -> radians
    r = SafeRobot(d, SafetyLimits(speed_scale=0.5, settle_s=0, max_step=0.5))
    r.command_joints(q + np.radians([5, 0, 0, 0, 0, -5]))
    name, angle, speed, _, is_radian, wait = api.calls[-1]
    assert name == "set" and is_radian is False and wait is True
    np.testing.assert_allclose(angle, [15, -20, -30, 40, 50, -65])  # radians -> degrees, same order
    assert speed == pytest.approx(0.5 * NOMINAL_SPEED_DEG)
    np.testing.assert_allclose(d.flange_position(q), [0.25, -0.1, 0.4])  # mm -> m
    np.testing.assert_allclose(api.calls[-1][1], [10, -20, -30, 40, 50, -60])
    # datasheet limits in degrees -> radians: joint 2 of an xArm6 is [-118, 120] deg
    np.testing.assert_allclose(d.joint_limits[1], np.radians([-118, 120]))
    api.code = 9
    with pytest.raises(DVSError, match="get_servo_angle returned error code 9"):
        d.read_joints()
    api.code, api.error_code = 0, 22
    assert d.fault() == "xArm error code 22"
    with pytest.raises(DVSError, match="n_joints must be 5, 6 or 7"):
        XArmDriver("h", n_joints=4, api=api)


def test_robot_urls_and_camera_specs():
    assert parse_robot_url("franka://172.16.0.2") == ("franka", "172.16.0.2")
    assert parse_robot_url("ur://10.0.0.2") == ("ur", "10.0.0.2")
    for bad in ("172.16.0.2", "kuka://1.2.3.4", "ur://", "ur://a/b"):
        with pytest.raises(DVSError, match="--robot"):
            parse_robot_url(bad)
    assert parse_camera_spec("opencv:0,opencv:2") == [0, 2]
    assert parse_camera_spec("opencv:/dev/video4") == ["/dev/video4"]
    with pytest.raises(DVSError, match="--camera must be opencv:DEVICE"):
        parse_camera_spec("usb:0")


@pytest.mark.skipif(importlib.util.find_spec("rtde_control") is not None, reason="ur_rtde is installed here")
def test_missing_sdk_is_a_one_line_error():
    with pytest.raises(DVSError, match=r"pip install 'durablevs\[ur\]'"):
        open_driver("ur://10.0.0.2")


@pytest.mark.skipif(importlib.util.find_spec("franky") is None, reason="franky-control is not installed")
def test_franka_joint_motion_and_speed_with_a_fake_robot():
    import franky

    from durablevs.hardware.franka import FR3_LIMITS, FrankaDriver

    class FakeFranky:
        current_joint_positions = np.array([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8])
        has_errors = False
        relative_dynamics_factor = 1.0

        def __init__(self):
            self.motions = []

        def move(self, motion):
            self.motions.append((motion, self.relative_dynamics_factor))
            self.current_joint_positions = np.array(motion.target.position)

        def stop(self):
            pass

    fake = FakeFranky()
    d = FrankaDriver("sim", robot=fake)
    np.testing.assert_array_equal(d.joint_limits, FR3_LIMITS)
    q = fake.current_joint_positions + 0.1
    d.move_joints(q, 0.3)
    motion, factor = fake.motions[-1]
    assert isinstance(motion, franky.JointMotion) and factor == pytest.approx(0.3)
    np.testing.assert_allclose(d.read_joints(), q)

    class WristOff(FakeFranky):  # joint 7 stops 1.8 mrad past every target, as franky-sim's does
        def move(self, motion):
            super().move(motion)
            self.current_joint_positions = self.current_joint_positions + [0, 0, 0, 0, 0, 0, 1.8e-3]

    fake = WristOff()
    r = SafeRobot(FrankaDriver("sim", robot=fake), SafetyLimits(settle_s=0, rest_tol=None), sleep=lambda s: None)
    asked = fake.current_joint_positions + 0.05
    r.command_joints(asked)
    # the adapter asks SafeRobot for read-back corrections: joint 7 goes back past its new command, then forward
    assert len(fake.motions) == 3 and r.corrected == 1
    np.testing.assert_allclose(fake.motions[1][0].target.position, asked - [0, 0, 0, 0, 0, 0, 6.8e-3])
    np.testing.assert_allclose(fake.motions[2][0].target.position, asked - [0, 0, 0, 0, 0, 0, 1.8e-3])
    np.testing.assert_allclose(r.read_joints(), asked, atol=1e-12)
