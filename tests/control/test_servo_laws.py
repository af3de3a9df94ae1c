"""The learned model's laws (``durablevs.control.laws``)."""

import numpy as np

from durablevs.control import DVSInference, ServoConfig, servo
from durablevs.sim.servo_cell import SyntheticRobotCell


def test_noisy_observations_settle_below_the_noise(cell, servo_targets):
    q_t, uv = servo_targets
    model = cell.true_model()
    model.meta = {"noise_sigma_px": 0.3}  # as a learned model records it: turns on Huber and the bias averaging
    ctrl = DVSInference(model)
    assert abs(ctrl.robust - 0.45) < 1e-12 and abs(ctrl.fine_px - 0.9) < 1e-12
    rc = SyntheticRobotCell(cell, noise=0.3, seed=4)
    r = servo(rc, uv[0], ctrl, ServoConfig(tol_px=0.0, max_steps=12, patience=100), truth=rc.true_pixels,
              truth_target=uv[0])
    assert np.median(r.true_errors[-5:]) < 0.15  # each observation alone is 0.3 px off per coordinate


def test_without_a_recorded_noise_the_inference_is_least_squares(cell, servo_targets):
    q_t, uv = servo_targets
    ctrl = DVSInference(cell.true_model())
    assert ctrl.robust is None and ctrl.fine_px == 1.0
    rc = SyntheticRobotCell(cell)
    ctrl.start(uv[1], rc.read_joints(), rc.observe())
    np.testing.assert_allclose(ctrl.q_target, q_t[1], atol=1e-6)
    assert ctrl.target_residual < 1e-4  # the pull towards the guess costs ~1e-5 px
