"""Inference inside the data: without a guess, the solution nearest the training joints; ``extrapolated``."""

import numpy as np
import pytest

from durablevs.core.kernels import ModelArrays, fk, prepare
from durablevs.core.support import JointSupport
from durablevs.inference.joints import infer_joints, infer_joints_from_pose, random_starts, solve_joints_points


def _supported(cell, T=50, seed=0):
    """The cell's true model with the support of T training-like joints recorded."""
    model = cell.true_model()
    q_train = cell.sample_joints(T, np.random.default_rng(seed))
    model.meta["joint_support"] = JointSupport.from_joints(q_train).to_dict()
    return model


def _other_branch(A, q, seed=0):
    """A configuration with the same end-effector pose as q (n,), > 0.5 rad away (the true model's IK)."""
    T_ee = fk(A, q[None])
    p_t = A.p_ee @ T_ee[:, :3, :3].swapaxes(-1, -2) + T_ee[:, None, :3, 3]
    s = random_starts(A, 64, rng=np.random.default_rng(seed))
    qs, res, _ = solve_joints_points(A, np.repeat(p_t, 64, 0), s, None, None, 100)
    dq = np.abs(np.remainder(qs - q + np.pi, 2 * np.pi) - np.pi).max(-1)
    ok = np.flatnonzero((res < 1e-8) & (dq > 0.5))
    assert len(ok), "the test arm has another IK branch for this pose"
    return qs[ok[np.argmax(dq[ok])]]


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_cold_inference_picks_the_training_branch(synthetic_cells, targets, robot):
    cell = synthetic_cells[robot]
    model = _supported(cell)
    q, uv = targets(cell, 6, 5)
    r = infer_joints(model, uv)
    assert r.explained.all() and not r.extrapolated.any() and r.note == ""
    # every answer is the target's own configuration (for the 7-DoF arm: up to its self-motion, small here)
    assert np.abs(r.q - q).max() < (1e-4 if robot == "ur5" else 0.6)
    assert np.isfinite(r.support_distance).all()


def test_a_solution_on_another_branch_is_flagged(synthetic_cells):
    cell = synthetic_cells["ur5"]
    model = _supported(cell)
    A = prepare(model)
    q = cell.sample_joints(1, np.random.default_rng(7), min_features=8)[0]
    q_o = _other_branch(A, q)
    uv = cell.render(q[None])
    warm = infer_joints(A, uv, q0=q_o)  # a local solve stays on the other branch: same pixels, flagged
    assert warm.explained.all() and warm.extrapolated.all()
    assert not infer_joints(A, uv, q0=q).extrapolated.any()
    pose = infer_joints_from_pose(A, fk(A, q_o[None]), q0=q_o)
    assert pose.extrapolated.all()


def test_models_without_support_report_no_extrapolation_and_say_why(synthetic_cells, targets):
    cell = synthetic_cells["ur5"]
    q, uv = targets(cell, 2, 1)
    r = infer_joints(ModelArrays.from_model(cell.true_model()), uv)
    assert not r.extrapolated.any() and np.isnan(r.support_distance).all() and "no training-joint support" in r.note
