"""durablevs.online.hypotheses: which hypotheses are fitted, and how they compare (they key warm starts)."""

import numpy as np

from durablevs.online.hypotheses import (
    CameraMoved,
    EndEffectorElsewhere,
    FeaturesMoved,
    KinematicsChanged,
    ToolChanged,
    candidates,
)


def test_candidates_are_the_anomalous_cameras_and_markers_then_tool_and_kinematics():
    T, c, m = 4, 2, 8
    obs = np.ones((T, c, m), bool)
    anom = np.zeros((c, 2), bool)
    anom[1, 0] = True  # marker 0 in camera 1
    names = [h.hyp.name for h in candidates(obs, anom, T, kin_min_samples=3)]
    assert names == ["camera 1 pose", "camera 1 pose+intrinsics", "marker 0", "tool", "kinematics"]
    few = candidates(obs, anom, 2, kin_min_samples=3)
    assert isinstance(few[-1].hyp, EndEffectorElsewhere) and not few[-1].decidable and not few[-2].decidable


def test_hypotheses_compare_by_what_they_free():
    assert CameraMoved(0, True) == CameraMoved(0, True, K_prior=(np.zeros(4), np.ones(4)))
    assert CameraMoved(0, True) != CameraMoved(0, True, added=True) != CameraMoved(1, True)
    assert FeaturesMoved((4, 5, 6, 7), 1) == FeaturesMoved((4, 5, 6, 7))
    assert ToolChanged() != KinematicsChanged() and EndEffectorElsewhere().group == KinematicsChanged().group
    assert {CameraMoved(0): 1}[CameraMoved(0, False)] == 1
