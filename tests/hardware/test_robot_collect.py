"""hardware.robot_collect: random targets around the start, samples at rest, timestamps, redraws, back home."""

import numpy as np
import pytest
from robot_fakes import FakeDriver, FakeRig

from durablevs.core.errors import DVSError
from durablevs.hardware.robot_collect import collect_at_rest
from durablevs.hardware.safety import SafeRobot, SafetyLimits, parse_workspace


def test_collect_at_rest_shapes_timestamps_and_order():
    d = FakeDriver(3, q0=[0.1, -0.1, 0.0])
    events = d.calls
    r = SafeRobot(d, SafetyLimits(max_step=0.1, settle_s=0.5), sleep=lambda s: events.append(("sleep", s)))
    rig = FakeRig(d, c=2, m=4)
    clock = iter(np.arange(1000.0, 2000.0))
    out = collect_at_rest(r, rig, 6, spread=0.3, seed=1, clock=lambda: float(next(clock)))
    T = 6
    assert out["joints"].shape == (T, 3) and out["pixels"].shape == (T, 2, 4, 2)
    assert out["timestamps"].shape == (T, 1 + 2) and out["actions"].shape == (T - 1, 3)
    assert np.all(np.diff(out["timestamps"][:, 0]) > 0)
    np.testing.assert_allclose(out["timestamps"][:, 2] - out["timestamps"][:, 1], 0.1)  # the rig's own times
    assert np.abs(out["joints"] - [0.1, -0.1, 0.0]).max() <= 0.3 + 1e-12
    # between the last move and each observation: the settle time, then the at-rest check's readings
    for i, e in enumerate(events):
        if e == "observe":
            last_move = max(k for k in range(i) if events[k] == "move")
            assert events[last_move + 1] == ("sleep", 0.5) and events[i - 1] == ("sleep", 0.05)
    np.testing.assert_allclose(d.q, [0.1, -0.1, 0.0])  # back where it started


def test_targets_outside_the_box_or_blind_are_redrawn_without_moving_there():
    d = FakeDriver(3)
    box = parse_workspace("-0.1,0.1,-1,1,0,1")
    r = SafeRobot(d, SafetyLimits(max_step=0.5, settle_s=0, workspace=box))
    rig = FakeRig(d, blind=lambda q: q[1] > 0.2)
    out = collect_at_rest(r, rig, 5, spread=0.3, seed=0, return_home=False)
    assert np.abs(out["joints"][:, 0]).max() <= 0.1
    assert float(out["redrawn"]) > 0
    assert all(abs(m[0]) <= 0.1 for m in d.moves)  # nothing was commanded outside the box
    rig_blind = FakeRig(d, blind=lambda q: True)
    with pytest.raises(DVSError, match="showed no marker"):
        collect_at_rest(r, rig_blind, 2, spread=0.3, max_tries=3)
