"""The manipulation cell: markers ride on the objects, a correct grasp holds and a wrong one does not, a peg
aligned with the hole goes in and one 6 mm off does not reach the 2 cm that count
(1 mm diametral clearance)."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from durablevs.core.geometry import np_inv  # noqa: E402
from durablevs.sim.pybullet.manipulation import (  # noqa: E402
    PEG_SIZE,
    ManipulationCell,
    T_hand_block,
    T_hand_peg,
    T_peg_fixture_inserted,
)

pytestmark = pytest.mark.sim


def _ik(cell, T_world_hand):
    from scipy.spatial.transform import Rotation

    q = cell._p.calculateInverseKinematics(cell._robot, cell._ee, T_world_hand[:3, 3].tolist(),
                                           Rotation.from_matrix(T_world_hand[:3, :3]).as_quat().tolist(),
                                           maxNumIterations=200, residualThreshold=1e-7, physicsClientId=cell._cid)
    return np.asarray(q[:7])


def _go(cell, T_world_hand, speed=0.6):
    cell.move_joints(_ik(cell, T_world_hand), speed=speed)


def _grasp(cell, T_obj, dy):
    T = T_obj @ np_inv(T_hand_block())
    T[:3, 3] += T[:3, :3] @ np.array([0.0, dy, 0.0])  # along the fingers' closing axis
    above = T.copy()
    above[2, 3] += 0.1
    _go(cell, above)
    _go(cell, T, 0.3)
    cell.set_gripper(True, 240)
    above = cell.T_world_ee()
    above[2, 3] += 0.1
    _go(cell, above, 0.3)
    cell.settle(480)
    return cell.body_pose(cell.obj)[2, 3] - T_obj[2, 3], cell.finger_contacts(cell.obj)


def test_markers_ride_on_the_block_and_a_correct_grasp_holds_2_s():
    with ManipulationCell("grasp", seed=0) as cell:
        rng = np.random.default_rng(3)
        T_obj = cell.place_object(rng)
        px = cell.observe()
        flange, obj = cell.groups["flange"], cell.groups["object"]
        assert np.isfinite(px[:, obj]).all(-1).sum() >= 8 and len(flange) == 12
        ok = np.isfinite(px).all(-1) & np.isfinite(cell.true_pixels()).all(-1)
        assert np.abs(px - cell.true_pixels())[ok].max() < 1.5  # detections where the object's markers are
        home = cell.read_joints()
        dz, touching = _grasp(cell, T_obj, 0.0)
        assert dz > 0.08 and touching == 2
        # a grasp 4.5 cm off along the closing axis puts one finger on the block's top: nothing is lifted
        cell.set_gripper(False, 120)
        cell.command_joints(home)
        T_obj = cell.place_object(rng)
        dz, _ = _grasp(cell, T_obj, 0.045)
        assert dz < 0.02


def _insert(cell, T_fix, dx):
    T = T_fix @ np_inv(T_hand_peg() @ T_peg_fixture_inserted())
    T[:3, 3] += T[:3, :3] @ np.array([dx, 0.0, 0.0])
    above = T.copy()
    above[2, 3] += 0.06
    _go(cell, above)
    for k in range(1, 7):  # 1 cm steps: a joint-space move of 6 cm would leave the straight line by mm
        step = above.copy()
        step[2, 3] -= 0.01 * k
        _go(cell, step, 0.2)
    cell.settle(120)
    T_fix_peg = np_inv(T_fix) @ cell.body_pose(cell.peg)
    return -(T_fix_peg[2, 3] - PEG_SIZE[2] / 2.0)


def test_an_aligned_peg_goes_in_and_one_6_mm_off_does_not():
    with ManipulationCell("insert", clearance=0.001, seed=0) as cell:
        rng = np.random.default_rng(5)
        home = cell.read_joints()
        cell.put_in_hand(cell.peg, T_hand_peg())
        T_fix = cell.place_object(rng)
        assert _insert(cell, T_fix, 0.0) > 0.025
        cell.set_gripper(False, 60)
        cell.command_joints(home)
        cell.put_in_hand(cell.peg, T_hand_peg())
        T_fix = cell.place_object(rng)
        assert _insert(cell, T_fix, 0.006) < 0.02  # short of the 2 cm that count as inserted
        assert np.allclose(T_fix[:3, :3] @ [0, 0, 1], [0, 0, 1], atol=1e-6)


def test_a_guarded_move_stops_on_the_fixture_and_a_free_one_does_not():
    with ManipulationCell("insert", clearance=0.001, seed=0) as cell:
        cell.put_in_hand(cell.peg, T_hand_peg())
        T_fix = cell.place_object(np.random.default_rng(5))
        T = T_fix @ np_inv(T_hand_peg() @ T_peg_fixture_inserted())
        T[:3, 3] += T[:3, :3] @ np.array([0.006, 0.0, 0.0])  # 6 mm off: the peg lands on the top
        above = T.copy()
        above[2, 3] += 0.035  # the peg's bottom 5 mm above the top
        _go(cell, above)
        q_free = cell.read_joints()
        assert cell.joint_torques().shape == (7,)
        T[2, 3] += 0.02  # the peg's bottom 1 cm below the top
        q_down = _ik(cell, T)
        assert not cell.move_joints(q_free + 1e-4, speed=0.1, guard_nm=3.0)  # nothing touched
        assert cell.move_joints(q_down, speed=0.1, guard_nm=3.0)
        T_fix_peg = np_inv(T_fix) @ cell.body_pose(cell.peg)
        assert -0.003 < T_fix_peg[2, 3] - PEG_SIZE[2] / 2.0 < 0.002  # stopped with the peg at the top
