"""Pose and joints from a wrist camera's view (issue 20): mounted models, ``durablevs.inference.pose`` / ``joints``.

The cells are ``durablevs.sim.zoo_hand`` (numpy DH, ``cv2.projectPoints``), independent of the model."""

import numpy as np
import pytest

from durablevs.core.kernels import ModelArrays, fk
from durablevs.core.model import DVSModel
from durablevs.inference.joints import infer_joints, infer_joints_from_pose, pose_points
from durablevs.inference.pose import infer_pose, pnp_in_camera
from durablevs.sim.zoo_hand import make_hand_cell


@pytest.fixture(scope="module")
def hand():
    cell = make_hand_cell("ur5", 0, "hand")
    model = DVSModel.from_arrays(**cell.true_arrays())
    q, uv = cell.target_views(4, 3)
    return cell, model, q, uv


@pytest.fixture(scope="module")
def mixed():
    cell = make_hand_cell("ur5", 1, "mixed")
    model = DVSModel.from_arrays(**cell.true_arrays())
    q, uv = cell.target_views(3, 4)
    return cell, model, q, uv


def test_pnp_start_of_a_hand_camera_is_the_true_flange_pose(hand):
    cell, model, q, uv = hand
    A = ModelArrays.from_model(model)
    assert A.dlt is None
    for k in range(len(q)):
        obs = np.isfinite(uv[k]).all(-1)
        T = pnp_in_camera(A, uv[k], obs, 0)
        np.testing.assert_allclose(T, cell.T_world_ee(q[k][None])[0], atol=1e-6)


def test_pnp_in_a_fixed_camera_uses_only_the_flange_markers(mixed):
    cell, model, q, uv = mixed
    A = ModelArrays.from_model(model)
    k = next(k for k in range(len(q)) if np.isfinite(uv[k, 1, : cell.k]).all(-1).sum() >= 4)
    obs = np.isfinite(uv[k]).all(-1)
    T = pnp_in_camera(A, uv[k], obs, 1)
    np.testing.assert_allclose(T, cell.T_world_ee(q[k][None])[0], atol=1e-6)


def test_pose_points_pin_the_pose_for_world_features(hand):
    cell, model, q, _ = hand
    A = ModelArrays.from_model(model)
    T = fk(A, q)
    x_ee, p_t = pose_points(A, T)
    np.testing.assert_allclose(p_t, np.broadcast_to(A.p_ee, p_t.shape))  # world features stay where they are
    back = np.einsum("bij,bmj->bmi", T[:, :3, :3], x_ee) + T[:, None, :3, 3]
    np.testing.assert_allclose(back, p_t, atol=1e-12)


@pytest.mark.parametrize("rig", ["hand", "mixed"])
def test_pose_from_a_view_is_exact(rig, hand, mixed):
    cell, model, q, uv = hand if rig == "hand" else mixed
    res = infer_pose(model, uv)
    np.testing.assert_allclose(res.T_world_ee, cell.T_world_ee(q), atol=1e-6)
    assert res.explained.all()


@pytest.mark.parametrize("rig", ["hand", "mixed"])
def test_joints_from_a_view_reproduce_the_view(rig, hand, mixed):
    """Multi-start from the view alone: the cell's own pixels at the inferred joints are the target's."""
    cell, model, q, uv = hand if rig == "hand" else mixed
    sol = infer_joints(model, uv, limits=cell.arm.limits, prefer=cell.arm.home)
    d = np.linalg.norm(cell.project(sol.q) - uv, axis=-1)
    assert np.nanmax(d) < 1e-4
    assert sol.explained.all()


def test_joints_from_a_view_warm_start_recovers_the_joints(hand):
    cell, model, q, uv = hand
    sol = infer_joints(model, uv, q + 0.05, limits=cell.arm.limits)
    np.testing.assert_allclose(sol.q, q, atol=1e-6)


def test_joints_from_pose_of_a_hand_model(hand):
    cell, model, q, _ = hand
    sol = infer_joints_from_pose(model, cell.T_world_ee(q), q + 0.1)
    np.testing.assert_allclose(sol.q, q, atol=1e-6)


@pytest.mark.parametrize("method", [pytest.param("torch", marks=pytest.mark.slow), "lbfgs"])
def test_reference_paths_agree_on_a_hand_model(method, hand):
    cell, model, q, uv = hand
    sol = infer_joints(model, uv[:2], q[:2] + 0.02, method=method, max_iter=200)
    np.testing.assert_allclose(sol.q, q[:2], atol=1e-4)


def test_tracking_a_wrist_camera_sequence(hand):
    """``dvs infer`` with actions tracks the sequence: the same joints on a mounted model (numpy and torch)."""
    from durablevs.inference.tracking import track_joints

    cell, model, _, _ = hand
    home = cell.arm.home
    q = home + np.linspace(0, 1, 5)[:, None] * np.array([0.05, -0.04, 0.05, 0.05, -0.05, 0.1])
    uv = cell.project(q)
    tr = track_joints(model, uv, np.diff(q, axis=0), q[0])
    np.testing.assert_allclose(tr.joints, q, atol=1e-5)
