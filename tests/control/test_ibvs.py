"""The calibrated IBVS baseline (``durablevs.control.ibvs``)."""

import numpy as np
import pytest

from durablevs.control import CalibratedIBVS
from durablevs.control.ibvs import Calibration, DHKinematics, perturb_cameras, point_interaction
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, rotvec_from_matrix
from durablevs.sim.servo_cell import SyntheticRobotCell


def test_ibvs_step_is_a_gauss_newton_step_with_perfect_calibration(cell):
    cal = Calibration(cell.K, cell.T_cam_world, DHKinematics(cell.robot.dh), cell.p_ee)
    rc = SyntheticRobotCell(cell, cell.robot.home + 0.001)
    target = cell.render(cell.robot.home[None])[0]
    ctrl = CalibratedIBVS(cal, gain=1.0)
    obs = rc.observe()
    ctrl.start(target, rc.read_joints(), obs)
    dq = ctrl.step(obs, rc.read_joints(), rc.read_joints())
    np.testing.assert_allclose(dq, -0.001, rtol=0.02)  # the rest is second order (it shrinks with the offset)


def test_perturbed_calibration_has_the_requested_size(cell):
    K, T = perturb_cameras(cell.K, cell.T_cam_world, 0.01, 0.005, 0.5, seed=3)
    np.testing.assert_allclose(np.abs(K[:, :2] / cell.K[:, :2] - 1), 0.01, rtol=1e-9)
    np.testing.assert_allclose(K[:, 2:], cell.K[:, 2:])
    for i in range(cell.c):
        a, b = np_inv(cell.T_cam_world[i]), np_inv(T[i])
        assert abs(np.linalg.norm(a[:3, 3] - b[:3, 3]) - 0.005) < 1e-9
        assert abs(np.degrees(np.linalg.norm(rotvec_from_matrix(a[:3, :3].T @ b[:3, :3]))) - 0.5) < 1e-6


def test_dh_kinematics_jacobian_matches_central_differences(cell):
    kin = DHKinematics(cell.robot.dh, cell.T_world_base)
    q = cell.robot.home + 0.2
    T, J = kin.pose_jacobian(q)
    assert T.shape == (4, 4) and J.shape == (6, kin.n)
    h = 1e-6
    for i in range(kin.n):
        d = np.zeros(kin.n)
        d[i] = h
        Tp, Tm = kin.pose_jacobian(q + d)[0], kin.pose_jacobian(q - d)[0]
        np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * h), J[:3, i], atol=1e-8)
        W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T  # [omega]x
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], J[3:, i], atol=1e-8)


def test_point_interaction_predicts_the_motion_of_a_point():
    """s_dot = L v for a camera moving with twist v (camera frame), checked on a point seen from a moving camera."""
    P = np.array([[0.1, -0.2, 1.5], [-0.3, 0.05, 2.0]])  # camera frame
    v = np.array([0.02, -0.01, 0.03, 0.1, -0.2, 0.05])
    x, y, Z = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2], P[:, 2]
    L = point_interaction(x, y, Z)
    P_dot = -v[:3] - np.cross(v[3:], P)  # a static point seen from a camera moving with v
    s_dot = (P_dot[:, :2] * Z[:, None] - P[:, :2] * P_dot[:, 2:]) / Z[:, None] ** 2
    np.testing.assert_allclose(L @ v, s_dot.reshape(-1), atol=1e-12)


def test_interaction_choice_is_checked(cell):
    cal = Calibration(cell.K, cell.T_cam_world, DHKinematics(cell.robot.dh), cell.p_ee)
    with pytest.raises(DVSError, match="interaction"):
        CalibratedIBVS(cal, interaction="mixed")
