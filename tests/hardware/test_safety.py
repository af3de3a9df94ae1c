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


class Offset(FakeDriver):
    """An arm that stops ``offset`` (n,) radians away from every command (a joint controller's steady error)."""

    settle_corrections = 3

    def __init__(self, offset, **kw):
        super().__init__(len(offset), **kw)
        self.offset = np.asarray(offset, dtype=float)

    def move_joints(self, q, speed_scale):
        super().move_joints(q, speed_scale)
        self.q = np.array(q, dtype=float) + self.offset


def test_readback_residual_is_recommanded_and_compared_with_the_asked_joints():
    d = Offset([0.0, -1e-4, -1.8e-3])  # stops short of every command
    r = SafeRobot(d, SafetyLimits(settle_s=0, rest_tol=None), sleep=lambda s: None)
    assert r.corrections == 3  # the driver's settle_corrections
    asked = np.array([0.1, 0.2, 0.3])
    r.command_joints(asked)
    # one correction: joint 3 (1.8 mrad short) is re-commanded to asked - offset, going on the way it came;
    # joint 2 (0.1 mrad, under correct_tol) keeps its command
    assert len(d.moves) == 2 and r.corrected == 1 and r.commands == 2
    np.testing.assert_allclose(d.moves[1], [0.1, 0.2, 0.3 + 1.8e-3])
    np.testing.assert_allclose(r.read_joints(), [0.1, 0.2 - 1e-4, 0.3], atol=1e-12)
    assert r.readback_error == pytest.approx(1e-4)  # against the asked joints, not the corrected command


def test_a_correction_against_the_approach_goes_past_and_comes_back_forward():
    d = Offset([0.0, 0.0, 1.8e-3])  # overshoots: the correction goes back
    r = SafeRobot(d, SafetyLimits(settle_s=0, rest_tol=None), sleep=lambda s: None)
    r.command_joints([0.1, -0.2, 0.3])
    # joint 3 came from below: it goes correct_backoff (5 mrad) below its new command, then up into it
    assert len(d.moves) == 3 and r.corrected == 1 and r.commands == 3
    np.testing.assert_allclose(d.moves[1], [0.1, -0.2, 0.3 - 1.8e-3 - 5e-3])
    np.testing.assert_allclose(d.moves[2], [0.1, -0.2, 0.3 - 1.8e-3])
    assert r.readback_error <= 1e-12

    class Hysteresis(FakeDriver):  # stops 1.8 mrad past the command in the direction it arrived from
        def move_joints(self, q, speed_scale):
            way = np.sign(np.asarray(q) - self.q)
            super().move_joints(q, speed_scale)
            self.q = self.q + 1.8e-3 * way

    d = Hysteresis(3)
    r = SafeRobot(d, SafetyLimits(settle_s=0, rest_tol=None, corrections=3), sleep=lambda s: None)
    r.command_joints([0.1, -0.2, 0.3])
    assert r.readback_error <= 1e-12 and r.corrected == 1
    d = Hysteresis(3)  # straight re-commands (no back-off) flip the offset every time
    r = SafeRobot(d, SafetyLimits(settle_s=0, rest_tol=None, corrections=3, correct_backoff=None), sleep=lambda s: None)
    r.command_joints([0.1, -0.2, 0.3])
    assert r.corrected == 3 and len(d.moves) == 4 and r.readback_error == pytest.approx(3.6e-3)


def test_readback_corrections_are_bounded_checked_and_off_by_default():
    lim = SafetyLimits(settle_s=0, rest_tol=None, margin=0.0)
    d = Offset([0.0, 0.0, 0.05])  # a residual over correct_max (0.02) is not chased
    r = SafeRobot(d, lim, sleep=lambda s: None)
    r.command_joints([0.0, 0.0, 0.1])
    assert len(d.moves) == 1 and r.readback_error == pytest.approx(0.05)

    class Drifting(Offset):  # every command lands 1 mrad further short: corrections stop after three
        def move_joints(self, q, speed_scale):
            super().move_joints(q, speed_scale)
            self.offset = self.offset - 1e-3

    d = Drifting([0.0, 0.0, -1e-3])
    r = SafeRobot(d, lim, sleep=lambda s: None)
    r.command_joints([0.0, 0.0, 0.1])
    assert len(d.moves) == 4 and r.corrected == 3

    d = Offset([0.0, 0.0, -1e-3], q0=[0.0, 0.0, 1.9])  # at the upper limit, the correction (limit + 1 mrad) is not sent
    r = SafeRobot(d, lim, sleep=lambda s: None)
    r.command_joints([0.0, 0.0, 2.0])
    assert len(d.moves) == 1 and r.readback_error == pytest.approx(1e-3)

    d = Offset([0.0, 0.0, -1e-3])  # moves through move_to: only its last command is corrected
    r = SafeRobot(d, SafetyLimits(max_step=0.3, settle_s=0, rest_tol=None), sleep=lambda s: None)
    r.move_to([0.0, 0.0, 1.0])
    assert r.corrected == 1 and len(d.moves) == 5
    np.testing.assert_allclose(r.read_joints(), [0.0, 0.0, 1.0], atol=1e-12)

    plain = FakeDriver(3)  # a driver without settle_corrections gets none unless asked
    assert SafeRobot(plain, lim).corrections == 0
    assert SafeRobot(plain, SafetyLimits(corrections=2)).corrections == 2
    for kw, words in ((dict(corrections=11), "corrections"), (dict(correct_tol=0.05), "correct_tol"),
                      (dict(correct_backoff=0), "correct_backoff")):
        with pytest.raises(DVSError, match=words):
            SafetyLimits(**kw)


def test_more_rest_readings_tell_a_joint_turning_round_from_one_at_rest():
    class Turning(FakeDriver):
        """After a move joint 1 reads 1.0, 1.005 (turning round), 0.9, 0.5, 0.500001, 0.5 mrad past the target."""

        def move_joints(self, q, speed_scale):
            super().move_joints(q, speed_scale)
            self.trace = [1e-3, 1.005e-3, 0.9e-3, 0.5e-3, 0.500001e-3, 0.5e-3]

        def read_joints(self):
            off = self.trace.pop(0) if len(getattr(self, "trace", [])) > 1 else getattr(self, "trace", [0.0])[0]
            return self.q + np.array([off, 0.0, 0.0])

    for readings, waits in ((2, 1), (3, 5)):
        sleeps = []
        r = SafeRobot(Turning(3), SafetyLimits(settle_s=0.2, rest_tol=2e-5, rest_dt=0.1, rest_readings=readings),
                      sleep=sleeps.append)
        r.driver.trace = [0.0]
        r.command_joints([0.1, 0.0, 0.0], correct=False)
        assert sleeps == [0.2] + [0.1] * waits
    with pytest.raises(DVSError, match="rest_readings"):
        SafetyLimits(rest_readings=1)
