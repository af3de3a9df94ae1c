"""Servo loop, controllers, the calibrated IBVS baseline, the synthetic cell adapter, dvs infer / servo-eval."""

import json

import numpy as np
import pytest

from durablevs.control import servo as sv
from durablevs.cli.main import main
from durablevs.io.dataset import save_npz
from durablevs.core.errors import DVSError
from durablevs.hardware.interfaces import Cell, CameraRig, Robot
from durablevs.io.model_file import save_model
from durablevs.sim.synthetic import make_cell


@pytest.fixture(scope="module")
def cell():
    return make_cell("ur5", 2, 0)


@pytest.fixture(scope="module")
def targets(cell):
    q = cell.sample_joints(3, np.random.default_rng(5), min_features=8)
    return q, cell.render(q)


def test_synthetic_adapter_satisfies_the_interfaces(cell):
    rc = sv.SyntheticRobotCell(cell, noise=0.5, seed=1)
    assert isinstance(rc, Robot) and isinstance(rc, CameraRig)
    c = Cell(rc, rc)
    assert c.n_joints == 6 and c.joint_limits.shape == (6, 2)
    obs = c.observe()
    assert obs.shape == (cell.c, cell.m, 2)
    d = obs - rc.true_pixels()
    assert 0.3 < np.nanstd(d) < 0.7  # the pixel noise is applied
    with pytest.raises(DVSError, match="limits"):
        rc.command_joints(cell.robot.limits[:, 1] + 0.1)
    assert sv.SyntheticRobotCell(cell, encoders=False).read_joints() is None


@pytest.mark.parametrize("method", ["dvs", "dvs-gradient", "ibvs"])
def test_each_method_converges_on_a_synthetic_cell(cell, targets, method):
    q_t, uv = targets
    model = cell.true_model()
    for k in range(len(q_t)):
        rc = sv.SyntheticRobotCell(cell)
        ctrl = {"dvs": lambda: sv.DVSInference(model, limits=cell.robot.limits),
                "dvs-gradient": lambda: sv.DVSGradient(model),
                "ibvs": lambda: sv.CalibratedIBVS(sv.synthetic_calibration(cell, seed=k))}[method]()
        r = sv.servo(rc, uv[k], ctrl, sv.ServoConfig(tol_px=0.05, max_steps=40))
        assert r.converged and r.reason == "tolerance", (k, r.errors)
        assert r.final_error <= 0.05
        if method == "dvs":
            assert r.steps <= 6  # the inference law gets there in a few steps


def test_steps_never_exceed_the_bound_nor_the_limits(cell, targets):
    q_t, uv = targets
    model = cell.true_model()
    home = cell.robot.home
    lim = np.stack([home - 0.3, home + 0.3], 1)  # narrower than the robot's; SyntheticRobotCell checks its own
    for ctrl in (sv.DVSInference(model, limits=lim), sv.DVSGradient(model),
                 sv.CalibratedIBVS(sv.synthetic_calibration(cell))):
        rc = sv.SyntheticRobotCell(cell)
        r = sv.servo(rc, uv[0], ctrl, sv.ServoConfig(max_joint_step=0.04, max_steps=15, limits=lim))
        moves = np.abs(np.diff(r.joints, axis=0)).max(1)
        assert r.steps > 3 and moves.max() <= 0.04 + 1e-12 and r.max_step <= 0.04 + 1e-12
        assert (r.joints >= lim[:, 0] - 1e-12).all() and (r.joints <= lim[:, 1] + 1e-12).all()


def test_servoing_to_the_current_pose_is_a_no_op(cell):
    model = cell.true_model()
    for ctrl in (sv.DVSInference(model), sv.DVSGradient(model), sv.CalibratedIBVS(sv.synthetic_calibration(cell))):
        rc = sv.SyntheticRobotCell(cell)
        r = sv.servo(rc, rc.observe(), ctrl)
        assert r.steps == 0 and rc.commands == 0 and r.reason == "tolerance" and r.final_error == 0.0
    # even with a zero tolerance the inference law commands (almost) nothing
    rc = sv.SyntheticRobotCell(cell)
    r = sv.servo(rc, rc.observe(), sv.DVSInference(model), sv.ServoConfig(tol_px=-1.0, max_steps=3))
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


def test_features_dropping_out_of_a_camera(cell, targets):
    q_t, uv = targets
    model = cell.true_model()
    for ctrl in (sv.DVSInference(model), sv.CalibratedIBVS(sv.synthetic_calibration(cell))):
        rc = sv.SyntheticRobotCell(cell)
        r = sv.servo(_Dropout(rc), uv[1], ctrl, sv.ServoConfig(max_joint_step=0.05))
        assert r.converged, r.errors


def test_without_encoders(cell, targets):
    q_t, uv = targets
    model = cell.true_model()
    rc = sv.SyntheticRobotCell(cell, encoders=False)
    r = sv.servo(rc, uv[2], sv.DVSInference(model), q_start=cell.robot.home)
    assert r.converged
    with pytest.raises(DVSError, match="q_start"):  # absolute commands need a base
        sv.servo(sv.SyntheticRobotCell(cell, encoders=False), uv[2], sv.DVSInference(model))
    with pytest.raises(DVSError, match="encoders"):
        sv.servo(sv.SyntheticRobotCell(cell, encoders=False), uv[2], sv.CalibratedIBVS(sv.synthetic_calibration(cell)),
                 q_start=cell.robot.home)


def test_ibvs_step_is_a_gauss_newton_step_with_perfect_calibration(cell):
    cal = sv.Calibration(cell.K, cell.T_cam_world, sv.DHKinematics(cell.robot.dh), cell.p_ee)
    rc = sv.SyntheticRobotCell(cell, cell.robot.home + 0.001)
    target = cell.render(cell.robot.home[None])[0]
    ctrl = sv.CalibratedIBVS(cal, gain=1.0)
    obs = rc.observe()
    ctrl.start(target, rc.read_joints(), obs)
    dq = ctrl.step(obs, rc.read_joints(), rc.read_joints())
    np.testing.assert_allclose(dq, -0.001, rtol=0.02)  # the rest is second order (it shrinks with the offset)


def test_perturbed_calibration_has_the_requested_size(cell):
    K, T = sv.perturb_cameras(cell.K, cell.T_cam_world, 0.01, 0.005, 0.5, seed=3)
    np.testing.assert_allclose(np.abs(K[:, :2] / cell.K[:, :2] - 1), 0.01, rtol=1e-9)
    np.testing.assert_allclose(K[:, 2:], cell.K[:, 2:])
    from durablevs.core.geometry import np_inv, rotvec_from_matrix

    for i in range(cell.c):
        a, b = np_inv(cell.T_cam_world[i]), np_inv(T[i])
        assert abs(np.linalg.norm(a[:3, 3] - b[:3, 3]) - 0.005) < 1e-9
        assert abs(np.degrees(np.linalg.norm(rotvec_from_matrix(a[:3, :3].T @ b[:3, :3]))) - 0.5) < 1e-6


def test_dvs_infer_cli(tmp_path, cell, targets, capsys):
    q_t, uv = targets
    mf = tmp_path / "model.json"
    save_model(cell.true_model(), str(mf))
    tf = tmp_path / "targets.npz"
    save_npz(str(tf), pixels=uv, joints=q_t + 0.05)
    out = tmp_path / "joints.npz"
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    z = np.load(out)
    np.testing.assert_allclose(z["joints"], q_t, atol=1e-5)
    assert z["residual"].shape == (3,) and info["residual_px"]["max"] < 1e-3 and info["warm_start"]
    save_npz(str(tf), pixels=uv[:, :1])
    assert main(["infer", str(mf), str(tf), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "pixels" in err and "(T, 2, 12, 2)" in err and err.count("\n") == 1


def test_dvs_infer_cli_tracks_a_sequence_with_actions(tmp_path, capsys):
    """No encoders: with 'actions' in TARGETS the sequence is tracked and stays on the true IK branch, where
    solving each image alone (--per-image) picks whichever of the 8 branches fits best."""
    from durablevs.sim.walk import walk_dataset

    cell = make_cell("ur5", 2, 1)
    ds = walk_dataset(cell, 12, 11, 0.4, 0.002)
    q_true = ds.extra["true_joints"]
    mf, tf, out = tmp_path / "model.json", tmp_path / "seq.npz", tmp_path / "joints.npz"
    save_model(cell.true_model(), str(mf))
    save_npz(str(tf), pixels=ds.pixels, actions=ds.actions)
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    z = np.load(out)
    assert info["mode"] == "tracked" and z["joints"].shape == (12, 6)
    assert np.abs(z["joints"] - q_true).max() < 0.05 and info["residual_px"]["max"] < 2.0
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--per-image", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mode"] == "per-image"
    wrapped = (np.load(out)["joints"] - q_true + np.pi) % (2 * np.pi) - np.pi
    assert (np.abs(wrapped).max(1) > 0.05).any()  # some image is explained by another branch
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--action-noise", "0"]) == 2
    assert "action_noise must be > 0" in capsys.readouterr().err
    save_npz(str(tf), pixels=ds.pixels, actions=ds.actions[:, :5])
    assert main(["infer", str(mf), str(tf), "--out", str(out)]) == 2
    assert "actions" in capsys.readouterr().err


def test_servo_eval_cli(tmp_path, cell, capsys):
    mf = tmp_path / "model.json"
    save_model(cell.true_model(), str(mf))
    out = tmp_path / "eval"
    assert main(["servo-eval", "--env", "synth-ur5", "--targets", "2", "--model", str(mf), "--out", str(out),
                 "--json", "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out)
    for m in ("dvs", "dvs-gradient", "ibvs"):
        assert res["methods"][m]["converged_count"] == 2
        assert res["methods"][m]["final_error_px"]["max"] <= 0.05
    assert (out / "servo_error.png").stat().st_size > 1000 and (out / "results.json").exists()
    assert res["inference"]["warm"]["reprojection_px"]["median"] < 1e-3
    assert main(["servo-eval", "--env", "synth-abb", "--targets", "2"]) == 2
    assert "--env must be one of" in capsys.readouterr().err


@pytest.mark.sim
def test_urdf_kinematics_reports_a_bad_urdf_in_one_line(tmp_path):
    pytest.importorskip("pybullet")
    bad = tmp_path / "robot.urdf"
    bad.write_text("<robot name='x'><link name='a'/>")  # truncated
    with pytest.raises(DVSError, match="could not load this URDF"):
        sv.URDFKinematics(str(bad), "a")


@pytest.mark.sim
def test_urdf_kinematics_matches_the_pybullet_cell():
    pytest.importorskip("pybullet")
    from durablevs.sim.pybullet_cell import PyBulletCell

    with PyBulletCell("xarm6") as pc:
        kin = sv.URDFKinematics(pc.spec.urdf, pc.spec.ee_link)
        q = pc.home + 0.1
        pc.command_joints(q)
        T, J = kin.pose_jacobian(q)
        np.testing.assert_allclose(T, pc.T_world_ee(), atol=1e-9)
        # the Jacobian predicts a small motion of the end effector
        dq = np.random.default_rng(0).uniform(-1e-3, 1e-3, pc.n_joints)
        pc.command_joints(q + dq)
        np.testing.assert_allclose(pc.T_world_ee()[:3, 3] - T[:3, 3], J[:3] @ dq, atol=3e-6)  # float32 poses
        cal = sv.pybullet_calibration(pc)
        pw = cal.p_ee @ pc.T_world_ee()[:3, :3].T + pc.T_world_ee()[:3, 3]
        np.testing.assert_allclose(pw, pc.marker_corners_world(), atol=1e-6)
        kin.close()
        cal.kinematics.close()


def test_noisy_observations_settle_below_the_noise(cell, targets):
    q_t, uv = targets
    model = cell.true_model()
    model.meta = {"noise_sigma_px": 0.3}  # as a learned model records it: turns on Huber and the bias averaging
    ctrl = sv.DVSInference(model)
    assert abs(ctrl.robust - 0.45) < 1e-12 and abs(ctrl.fine_px - 0.9) < 1e-12
    rc = sv.SyntheticRobotCell(cell, noise=0.3, seed=4)
    r = sv.servo(rc, uv[0], ctrl, sv.ServoConfig(tol_px=0.0, max_steps=12, patience=100), truth=rc.true_pixels,
                 truth_target=uv[0])
    assert np.median(r.true_errors[-5:]) < 0.15  # each observation alone is 0.3 px off per coordinate


def test_paired_comparison_against_the_baseline():
    from durablevs.cli.servo import paired_comparison

    base = [0.2, 0.3, 0.4, 0.5, float("nan")]
    better = [0.1, 0.2, 0.3, 0.4, 0.1]  # 0.1 below on every target both finished
    methods = {"ibvs": {"per_target": {"final_true_error_px": base, "final_error_px": base}},
               "dvs": {"per_target": {"final_true_error_px": better, "final_error_px": better}}}
    pc = paired_comparison(methods)["dvs"]
    assert pc["targets"] == 4 and pc["error"] == "final_true_error_px"
    assert abs(pc["median_difference_px"] + 0.1) < 1e-12
    assert pc["at_or_below_baseline"] == 1.0
    lo, hi = pc["median_difference_ci95_px"]
    assert abs(lo + 0.1) < 1e-12 and abs(hi + 0.1) < 1e-12
    assert paired_comparison({"dvs": methods["dvs"]}) == {}
