"""Simulated cells for the servo loop and the baseline's calibrations (``durablevs.sim.servo_cell``)."""

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.hardware.interfaces import CameraRig, Cell, Robot
from durablevs.sim.servo_cell import SyntheticRobotCell, pybullet_calibration, synthetic_calibration
from durablevs.sim.synthetic import make_synthetic_cell


@pytest.fixture(scope="module")
def cell():
    return make_synthetic_cell("ur5", 2, 0)


def test_synthetic_adapter_satisfies_the_interfaces(cell):
    rc = SyntheticRobotCell(cell, noise=0.5, seed=1)
    assert isinstance(rc, Robot) and isinstance(rc, CameraRig)
    c = Cell(rc, rc)
    assert c.n_joints == 6 and c.joint_limits.shape == (6, 2)
    obs = c.observe()
    assert obs.shape == (cell.c, cell.m, 2)
    d = obs - rc.true_pixels()
    assert 0.3 < np.nanstd(d) < 0.7  # the pixel noise is applied
    with pytest.raises(DVSError, match="limits"):
        rc.command_joints(cell.robot.limits[:, 1] + 0.1)
    assert SyntheticRobotCell(cell, encoders=False).read_joints() is None


def test_replacing_the_cell_changes_what_is_seen_not_the_joints(cell):
    other = make_synthetic_cell("ur5", 2, 1)
    rc = SyntheticRobotCell(cell, cell.robot.home + 0.05)
    rc.replace_cell(other)
    np.testing.assert_array_equal(rc.read_joints(), cell.robot.home + 0.05)
    np.testing.assert_array_equal(rc.true_pixels(), other.render(rc.read_joints()[None])[0])


def test_synthetic_calibration_is_the_datasheet_and_perturbed_cameras(cell):
    cal = synthetic_calibration(cell, seed=2)
    T, _ = cal.kinematics.pose_jacobian(cell.robot.home)
    np.testing.assert_allclose(cal.p_ee, cell.p_ee)
    uv = cell.render(cell.robot.home[None])[0]
    p_cam = cal.p_ee @ T[:3, :3].T + T[:3, 3]
    p_cam = p_cam @ cell.T_cam_world[0, :3, :3].T + cell.T_cam_world[0, :3, 3]
    ok = np.isfinite(uv[0]).all(-1)
    np.testing.assert_allclose(p_cam[ok, :2] / p_cam[ok, 2:] * cell.K[0, :2] + cell.K[0, 2:], uv[0, ok], atol=1e-6)
    assert not np.allclose(cal.K, cell.K) and not np.allclose(cal.T_cam_world, cell.T_cam_world)


@pytest.mark.sim
def test_urdf_kinematics_reports_a_bad_urdf_in_one_line(tmp_path):
    pytest.importorskip("pybullet")
    from durablevs.sim.pybullet.client import URDFKinematics

    bad = tmp_path / "robot.urdf"
    bad.write_text("<robot name='x'><link name='a'/>")  # truncated
    with pytest.raises(DVSError, match="could not load this URDF"):
        URDFKinematics(str(bad), "a")


@pytest.mark.sim
def test_urdf_kinematics_matches_the_pybullet_cell():
    pytest.importorskip("pybullet")
    from durablevs.sim.pybullet.cell import PyBulletCell
    from durablevs.sim.pybullet.client import URDFKinematics

    with PyBulletCell("xarm6") as pc:
        kin = URDFKinematics(pc.spec.urdf, pc.spec.ee_link)
        q = pc.home + 0.1
        pc.command_joints(q)
        T, J = kin.pose_jacobian(q)
        np.testing.assert_allclose(T, pc.T_world_ee(), atol=1e-9)
        # the Jacobian predicts a small motion of the end effector
        dq = np.random.default_rng(0).uniform(-1e-3, 1e-3, pc.n_joints)
        pc.command_joints(q + dq)
        np.testing.assert_allclose(pc.T_world_ee()[:3, 3] - T[:3, 3], J[:3] @ dq, atol=3e-6)  # float32 poses
        cal = pybullet_calibration(pc)
        pw = cal.p_ee @ pc.T_world_ee()[:3, :3].T + pc.T_world_ee()[:3, 3]
        np.testing.assert_allclose(pw, pc.marker_corners_world(), atol=1e-6)
        kin.close()
        cal.kinematics.close()
