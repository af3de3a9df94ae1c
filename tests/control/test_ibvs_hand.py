"""The eye-in-hand IBVS baseline (``durablevs.control.ibvs_hand``) and servoing a wrist camera with the learned
model's law, on ``durablevs.sim.zoo_hand`` cells (independent of the model)."""

import numpy as np
import pytest

from durablevs.control import DVSInference, ServoConfig, servo
from durablevs.control.ibvs import DHKinematics
from durablevs.control.ibvs_hand import EyeInHandIBVS, MountedCalibration
from durablevs.core.errors import DVSError
from durablevs.core.model import DVSModel
from durablevs.experiments.hand_servo_eval import hand_calibration
from durablevs.sim.servo_cell import ProjectedRobotCell
from durablevs.sim.zoo_hand import make_hand_cell


@pytest.fixture(scope="module")
def hand():
    return make_hand_cell("ur5", 0, "hand")


@pytest.fixture(scope="module")
def mixed():
    return make_hand_cell("ur5", 1, "mixed")


def perfect(cell) -> MountedCalibration:
    a = cell.true_arrays()
    return MountedCalibration(a["K"], a["T_cam_world"], DHKinematics(a["dh"], a["T_world_base"]), a["p_ee"],
                              a["camera_mount"], a["feature_mount"])


@pytest.mark.parametrize("rig", ["hand", "mixed"])
def test_step_is_a_gauss_newton_step_with_perfect_calibration(rig, hand, mixed):
    """Known answer: with the true calibration one full-gain step from a small offset undoes it (the rest is
    second order), so the signs of both kinds of rows (camera moves, feature moves) are right."""
    cell = hand if rig == "hand" else mixed
    home = cell.arm.home
    rc = ProjectedRobotCell(cell.project, home + 0.001, cell.arm.limits)
    target = cell.project(home[None])[0]
    ctrl = EyeInHandIBVS(perfect(cell), gain=1.0)
    obs = rc.observe()
    ctrl.start(target, rc.read_joints(), obs)
    dq = ctrl.step(obs, rc.read_joints(), rc.read_joints())
    np.testing.assert_allclose(dq, -0.001, rtol=0.03)


def test_pairs_with_constant_pixels_add_no_rows(mixed):
    cal = perfect(mixed)
    ctrl = EyeInHandIBVS(cal)
    assert (ctrl.sign[0, : mixed.k] == 0).all() and (ctrl.sign[0, mixed.k:] == -1).all()  # hand camera
    assert (ctrl.sign[1, : mixed.k] == 1).all() and (ctrl.sign[1, mixed.k:] == 0).all()  # fixed camera


def test_calibrated_baseline_converges_on_an_easy_target(hand):
    home, lim = hand.arm.home, hand.arm.limits
    target = hand.project((home + 0.05)[None])[0]
    rc = ProjectedRobotCell(hand.project, home, lim)
    r = servo(rc, target, EyeInHandIBVS(hand_calibration(hand, seed=1)), ServoConfig(max_steps=40))
    assert r.converged and r.reason == "tolerance"


def test_inference_law_servos_a_wrist_camera_back_to_its_view(hand):
    home, lim = hand.arm.home, hand.arm.limits
    q_t = np.clip(home + np.array([0.1, -0.08, 0.1, 0.1, -0.1, 0.2]), lim[:, 0], lim[:, 1])
    target = hand.project(q_t[None])[0]
    model = DVSModel.from_arrays(**hand.true_arrays())
    rc = ProjectedRobotCell(hand.project, home, lim)
    r = servo(rc, target, DVSInference(model, limits=lim), ServoConfig(max_steps=20))
    assert r.converged and r.final_error < 0.05
    assert r.steps <= 5  # the true model: the inferred joints are the target's


def test_baseline_checks_its_inputs(hand):
    cal = perfect(hand)
    with pytest.raises(DVSError, match="interaction"):
        EyeInHandIBVS(cal, interaction="mixed")
    ctrl = EyeInHandIBVS(cal)
    with pytest.raises(DVSError, match="encoders"):
        ctrl.start(hand.project(hand.arm.home[None])[0], None, None)
    with pytest.raises(DVSError, match="T_cam"):
        MountedCalibration(cal.K, cal.T_cam[:, :3], cal.kinematics, cal.p)


def test_damped_image_step_is_gauss_newton_without_damping(hand):
    """Known answer: undamped, full gain, from a small offset the step undoes the offset (to second order)."""
    from durablevs.control.laws import damped_image_step
    from durablevs.control.model_queries import prepare

    A = prepare(DVSModel.from_arrays(**hand.true_arrays()))
    home = hand.arm.home
    target, obs = hand.project(home[None])[0], hand.project((home + 0.001)[None])[0]
    seen = np.isfinite(target).all(-1)
    np.testing.assert_allclose(damped_image_step(A, home + 0.001, obs, target, seen, 1.0, 0.0), -0.001, rtol=0.03)
    damped = damped_image_step(A, home + 0.001, obs, target, seen, 1.0, 1e14)
    assert np.abs(damped).max() < 1e-9  # (nearly) infinite damping: (nearly) no move


def test_image_fine_law_settles_on_a_noisy_view(hand):
    home, lim = hand.arm.home, hand.arm.limits
    q_t = np.clip(home + np.array([0.1, -0.08, 0.1, 0.1, -0.1, 0.2]), lim[:, 0], lim[:, 1])
    truth = hand.project(q_t[None])[0]
    target = truth + np.random.default_rng(0).normal(0, 0.4, truth.shape)
    model = DVSModel.from_arrays(**hand.true_arrays(), meta={"noise_sigma_px": 0.4})
    rc = ProjectedRobotCell(hand.project, home, lim, noise=0.4, seed=2)
    ctrl = DVSInference(model, limits=lim, fine_law="image")
    r = servo(rc, target, ctrl, ServoConfig(max_steps=40), truth=rc.true_pixels, truth_target=truth)
    assert r.final_true_error < 0.5
    assert any(i.get("law") == "image" for i in r.info)
    with pytest.raises(DVSError, match="fine_law"):
        DVSInference(model, fine_law="jacobian")
    assert DVSInference(model).fine_law == "image"  # "auto": a mounted model gets the image law near the target


def test_fixed_camera_models_keep_the_averaging_law(ur5_cell):
    assert DVSInference(ur5_cell.true_model()).fine_law == "average"


def test_damped_image_step_keeps_to_the_joint_limits(hand):
    from durablevs.control.laws import damped_image_step
    from durablevs.control.model_queries import prepare

    A = prepare(DVSModel.from_arrays(**hand.true_arrays()))
    q = hand.arm.home.copy()
    lim = np.stack([q - 1.0, q + 1.0], 1)
    lim[4, 1] = q[4]  # joint 5 at its upper bound
    target = hand.project((q + 0.01)[None])[0]  # the view wants every joint up by 0.01
    obs = hand.project(q[None])[0]
    seen = np.isfinite(target).all(-1)
    free = damped_image_step(A, q, obs, target, seen, 1.0, 0.0)
    assert free[4] > 0.005
    dq = damped_image_step(A, q, obs, target, seen, 1.0, 0.0, lim)
    assert dq[4] == 0.0 and np.all(q + dq <= lim[:, 1] + 1e-12)
    # the others explain what they can: the pixel error left is smaller than with joint 5 clipped afterwards
    from durablevs.control.model_queries import image_jacobian

    J = image_jacobian(A, q)[seen].reshape(-1, 6)
    e = (obs - target)[seen].reshape(-1)
    clipped = np.where(np.arange(6) == 4, 0.0, free)
    assert np.linalg.norm(e + J @ dq) < np.linalg.norm(e + J @ clipped)
