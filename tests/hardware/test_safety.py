"""hardware.safety: every limit violation is a one-line DVSError and nothing moves; settle, confirm, move_to."""

import numpy as np
import pytest
from robot_fakes import FakeDriver

from durablevs.core.errors import DVSError
from durablevs.hardware.interfaces import Robot
from durablevs.hardware.safety import SafeRobot, SafetyLimits, parse_workspace


def make(limits=None, **kw):
    d = FakeDriver(3, q0=[0.0, 0.0, 0.0])
    sleeps = []
    r = SafeRobot(d, limits or SafetyLimits(max_step=0.3, settle_s=0.25, margin=0.1), sleep=sleeps.append, **kw)
    return d, r, sleeps


@pytest.mark.parametrize("q, words", [
    ([0.1, np.nan, 0.0], "finite"),
    ([0.1, 0.0], "3 finite"),
    ([0.0, 0.0, 1.95], "joint 3 command 1.9500 rad is outside its limits [-1.9000, 1.9000]"),
    ([0.0, -0.31, 0.0], "joint 2 would move 0.3100 rad in one command, more than max_step 0.3000"),
])
def test_violations_raise_one_line_and_do_not_move(q, words):
    d, r, _ = make()
    with pytest.raises(DVSError) as e:
        r.command_joints(q)
    assert words in str(e.value) and "\n" not in str(e.value)
    assert d.moves == []


def test_workspace_box_is_checked_with_the_vendor_kinematics():
    box = parse_workspace("-0.2,0.2,-1,1,0.4,0.6")
    d, r, _ = make(SafetyLimits(max_step=0.5, workspace=box, settle_s=0))
    r.command_joints([0.15, 0.0, 0.05])  # flange (0.15, 0, 0.55): inside
    with pytest.raises(DVSError, match=r"flange would be at x = 0.2500 m, outside the workspace box \[-0.2000, 0.2"):
        r.command_joints([0.25, 0.0, 0.05])
    assert len(d.moves) == 1
    with pytest.raises(DVSError, match="six numbers"):
        parse_workspace("0,1,2")
    with pytest.raises(DVSError, match="min < max"):
        SafetyLimits(workspace=np.array([[1.0, 0.0], [0, 1], [0, 1]]))


def test_confirmation_before_the_first_motion_only():
    asked = []
    d, r, _ = make(confirm=lambda msg: asked.append(msg) or False)
    with pytest.raises(DVSError, match="not confirmed; nothing moved"):
        r.command_joints([0.1, 0.0, 0.0])
    assert d.moves == [] and len(asked) == 1
    r.confirm = lambda msg: asked.append(msg) or True
    r.command_joints([0.1, 0.0, 0.0])
    r.command_joints([0.2, 0.0, 0.0])
    assert len(asked) == 2 and len(d.moves) == 2


def test_speed_scale_settle_time_and_alarm():
    d, r, sleeps = make(SafetyLimits(speed_scale=0.35, settle_s=0.25))
    assert isinstance(r, Robot)
    r.command_joints([0.1, 0.1, 0.1])
    assert d.speeds == [0.35] and sleeps == [0.25, 0.05]  # settle, then one at-rest reading
    d.fault_reason = "protective stop"
    with pytest.raises(DVSError, match="robot alarm: protective stop"):
        r.command_joints([0.2, 0.1, 0.1])


def test_move_to_splits_a_long_move_into_steps_within_max_step():
    d, r, _ = make()
    r.move_to([1.0, -0.5, 0.0])
    qs = np.vstack([np.zeros(3)] + d.moves)
    assert np.abs(np.diff(qs, axis=0)).max() <= 0.3 + 1e-12
    np.testing.assert_allclose(d.moves[-1], [1.0, -0.5, 0.0])
    assert len(d.moves) == 4  # ceil(1.0 / 0.285)
    with pytest.raises(DVSError, match="outside its limits"):
        r.move_to([0.0, 0.0, 5.0])
    r.close()
    assert d.stopped == 1 and d.closed == 1


def test_limits_are_validated():
    for kw, words in ((dict(max_step=0), "max_step"), (dict(speed_scale=1.5), "speed_scale"),
                      (dict(settle_s=-1), "settle_s")):
        with pytest.raises(DVSError, match=words):
            SafetyLimits(**kw)
    with pytest.raises(DVSError, match=r"joint limits must be \(3, 2\)"):
        SafeRobot(FakeDriver(3), SafetyLimits(joint_limits=np.zeros((2, 2))))


def test_settle_waits_until_the_joints_stop_changing():
    class Creeping(FakeDriver):
        """After a move the reading creeps towards the target: offsets 1e-3, 1e-4, 1e-5, ... per reading."""

        def move_joints(self, q, speed_scale):
            super().move_joints(q, speed_scale)
            self.offset = 1e-2

        def read_joints(self):
            self.offset = getattr(self, "offset", 0.0) / 10
            return self.q + self.offset

    d = Creeping(3)
    sleeps = []
    r = SafeRobot(d, SafetyLimits(settle_s=0.2, rest_tol=2e-5, rest_dt=0.05), sleep=sleeps.append)
    r.command_joints([0.1, 0.0, 0.0])
    # readings 1e-3, 1e-4, 1e-5, 1e-6: the change drops to 9e-6 <= 2e-5 at the third reading after settle_s
    assert sleeps == [0.2, 0.05, 0.05, 0.05]
