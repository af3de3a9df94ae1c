"""Camera dropout in the servo loop: a camera that returns no image for a few observations does not stop it."""

import numpy as np
import pytest

from durablevs.control import DVSInference, ServoConfig, servo
from durablevs.control.loop import dark_cameras
from durablevs.sim.dropout import DarkCamera
from durablevs.sim.servo_cell import SyntheticRobotCell


@pytest.fixture(scope="module")
def targets(cell):
    q = cell.sample_joints(3, np.random.default_rng(5), min_features=8)
    return q, cell.render(q)


def test_dark_cameras_are_those_with_no_target_feature_seen():
    target = np.zeros((3, 4, 2))
    target[2] = np.nan  # camera 2 has no target features: never dark
    obs = np.ones((3, 4, 2))
    obs[1] = np.nan
    obs[0, :3] = np.nan
    assert dark_cameras(obs, target).tolist() == [False, True, False]
    obs[0, 3] = np.nan
    assert dark_cameras(obs, target).tolist() == [True, True, False]


@pytest.mark.parametrize("camera", [0, 1, "both"])
def test_servo_carries_on_through_a_dark_camera(cell, targets, camera):
    q_t, uv = targets
    model = cell.true_model()
    for k in range(len(q_t)):
        rc = SyntheticRobotCell(cell)
        run = DarkCamera(rc, 0, 1, 5) if camera == "both" else DarkCamera(rc, camera, 1, 5)
        if camera == "both":
            run = DarkCamera(run, 1, 1, 5)
        r = servo(run, uv[k], DVSInference(model, limits=cell.robot.limits), ServoConfig(tol_px=0.05))
        assert r.converged and r.reason == "tolerance", (k, r.errors, r.reason)
        assert r.dark_observations == 5 and r.steps >= 1
        assert np.isfinite(r.errors[-1]) and r.final_error <= 0.05
        # the tolerance is not taken from the remaining camera while one is dark
        assert len(r.errors) > 6


def test_a_camera_dark_for_good_ends_the_loop_as_lost(cell, targets):
    q_t, uv = targets
    rc = DarkCamera(SyntheticRobotCell(cell), 1, 0, 1000)
    r = servo(rc, uv[0], DVSInference(cell.true_model(), limits=cell.robot.limits),
              ServoConfig(dropout_patience=4, max_steps=40))
    assert r.reason == "lost" and r.dark_observations == 5 and not r.converged
