"""The servo loop (``durablevs.control.loop``) with each controller on a synthetic cell."""

import numpy as np
import pytest

from durablevs.control import CalibratedIBVS, DVSGradient, DVSInference, ServoConfig, ServoResult, servo
from durablevs.control.loop import REASONS, bound_step, pixel_error
from durablevs.core.errors import DVSError
from durablevs.sim.servo_cell import SyntheticRobotCell, synthetic_calibration


@pytest.mark.parametrize("method", ["dvs", "dvs-gradient", "ibvs"])
def test_each_method_converges_on_a_synthetic_cell(cell, servo_targets, method):
    q_t, uv = servo_targets
    model = cell.true_model()
    for k in range(len(q_t)):
        rc = SyntheticRobotCell(cell)
        ctrl = {"dvs": lambda k: DVSInference(model, limits=cell.robot.limits),
                "dvs-gradient": lambda k: DVSGradient(model),
                "ibvs": lambda k: CalibratedIBVS(synthetic_calibration(cell, seed=k))}[method](k)
        r = servo(rc, uv[k], ctrl, ServoConfig(tol_px=0.05, max_steps=40))
        assert r.converged and r.reason == "tolerance", (k, r.errors)
        assert r.final_error <= 0.05
        if method == "dvs":
            assert r.steps <= 6  # the inference law gets there in a few steps


def test_steps_never_exceed_the_bound_nor_the_limits(cell, servo_targets):
    q_t, uv = servo_targets
    model = cell.true_model()
    home = cell.robot.home
    lim = np.stack([home - 0.3, home + 0.3], 1)  # narrower than the robot's; SyntheticRobotCell checks its own
    for ctrl in (DVSInference(model, limits=lim), DVSGradient(model), CalibratedIBVS(synthetic_calibration(cell))):
        rc = SyntheticRobotCell(cell)
        r = servo(rc, uv[0], ctrl, ServoConfig(max_joint_step=0.04, max_steps=15, limits=lim))
        moves = np.abs(np.diff(r.joints, axis=0)).max(1)
        assert r.steps > 3 and moves.max() <= 0.04 + 1e-12 and r.max_step <= 0.04 + 1e-12
        assert (r.joints >= lim[:, 0] - 1e-12).all() and (r.joints <= lim[:, 1] + 1e-12).all()


def test_servoing_to_the_current_pose_is_a_no_op(cell):
    model = cell.true_model()
    for ctrl in (DVSInference(model), DVSGradient(model), CalibratedIBVS(synthetic_calibration(cell))):
        rc = SyntheticRobotCell(cell)
        r = servo(rc, rc.observe(), ctrl)
        assert r.steps == 0 and rc.commands == 0 and r.reason == "tolerance" and r.final_error == 0.0
    # even with a zero tolerance the inference law commands (almost) nothing
    rc = SyntheticRobotCell(cell)
    r = servo(rc, rc.observe(), DVSInference(model), ServoConfig(tol_px=-1.0, max_steps=3))
    assert np.abs(r.joints - cell.robot.home).max() < 1e-6


class _Dropout:
    """A cell whose camera 1 loses every feature for observations 1..4 (markers turned away, occlusion)."""

    def __init__(self, rc):
        self.rc, self.k = rc, 0
        self.n_joints, self.joint_limits = rc.n_joints, rc.joint_limits

    def read_joints(self):
        return self.rc.read_joints()

    def command_joints(self, q):
        self.rc.command_joints(q)

    def observe(self):
        obs = self.rc.observe()
        if 1 <= self.k <= 4:
            obs[1] = np.nan
        self.k += 1
        return obs


def test_features_dropping_out_of_a_camera(cell, servo_targets):
    q_t, uv = servo_targets
    model = cell.true_model()
    for ctrl in (DVSInference(model), CalibratedIBVS(synthetic_calibration(cell))):
        rc = SyntheticRobotCell(cell)
        r = servo(_Dropout(rc), uv[1], ctrl, ServoConfig(max_joint_step=0.05))
        assert r.converged, r.errors


def test_without_encoders(cell, servo_targets):
    q_t, uv = servo_targets
    model = cell.true_model()
    rc = SyntheticRobotCell(cell, encoders=False)
    r = servo(rc, uv[2], DVSInference(model), q_start=cell.robot.home)
    assert r.converged
    with pytest.raises(DVSError, match="q_start"):  # absolute commands need a base
        servo(SyntheticRobotCell(cell, encoders=False), uv[2], DVSInference(model))
    with pytest.raises(DVSError, match="encoders"):
        servo(SyntheticRobotCell(cell, encoders=False), uv[2], CalibratedIBVS(synthetic_calibration(cell)),
              q_start=cell.robot.home)


class _Fixed:
    """A controller that always answers the same increment (None: lost)."""

    def __init__(self, dq):
        self.dq = dq

    def start(self, target, q_meas, obs, q_base=None):
        pass

    def step(self, obs, q_meas, q_base):
        return self.dq


def test_the_result_says_why_the_loop_stopped(cell, servo_targets):
    q_t, uv = servo_targets
    rc = SyntheticRobotCell(cell)
    r = servo(rc, uv[0], _Fixed(None))
    assert isinstance(r, ServoResult) and r.reason == "lost" and not r.converged and r.steps == 0
    assert r.errors.shape == (1,) and r.joints.shape == (1, 6) and r.true_errors is None
    assert np.isnan(r.final_true_error) and r.info == []
    r = servo(SyntheticRobotCell(cell), uv[0], _Fixed(np.zeros(6)))
    assert r.reason == "stalled" and r.steps == 0  # a vanishing command
    r = servo(SyntheticRobotCell(cell), uv[0], _Fixed(np.full(6, 1e-3)), ServoConfig(max_steps=3, patience=100))
    assert r.reason == "max_steps" and r.steps == 3 and r.joints.shape == (4, 6) and r.errors.shape == (4,)
    assert {"tolerance", "max_steps", "stalled", "lost"} == set(REASONS)


def test_bad_input_is_refused(cell, servo_targets):
    q_t, uv = servo_targets
    rc = SyntheticRobotCell(cell)
    with pytest.raises(DVSError, match=r"\(c, m, 2\)"):
        servo(rc, uv[0, 0], _Fixed(None))
    with pytest.raises(DVSError, match="shape"):
        servo(rc, uv[0, :1], _Fixed(None))
    with pytest.raises(DVSError, match="max_joint_step"):
        servo(rc, uv[0], _Fixed(None), ServoConfig(max_joint_step=0.0))


def test_step_bound_and_pixel_error():
    np.testing.assert_allclose(bound_step(np.array([0.5, -1.0]), 0.25), [0.125, -0.25])
    np.testing.assert_array_equal(bound_step(np.array([0.1, -0.2]), 0.25), [0.1, -0.2])
    a = np.zeros((1, 3, 2))
    b = np.array([[[3.0, 4.0], [np.nan, 0.0], [0.0, 1.0]]])
    assert pixel_error(a, b) == 3.0
    assert np.isnan(pixel_error(a, np.full_like(b, np.nan)))


def test_control_does_not_import_the_simulator():
    """Simulated cells plug into the loop from durablevs.sim.servo_cell; control itself never imports sim."""
    import ast
    import pathlib

    import durablevs.control

    for path in pathlib.Path(durablevs.control.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.startswith("durablevs.sim") for n in names), (path.name, names)
