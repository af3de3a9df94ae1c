"""Temporary: the pre-split names of the inference module, for callers outside ``inference/`` until the merge.

Every name here forwards to its new home and returns the old tuples; new code calls
``durablevs.inference.pose.infer_pose``, ``durablevs.inference.joints.infer_joints`` /
``infer_joints_from_pose`` (typed results) and the kernel ``durablevs.core.kernels``. Delete this module once
``control/servo.py``, ``online/learner.py`` and ``cli/servo.py`` use the new names.

Index letters: T targets, n joints, m features, c cameras.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.geometry import MIN_DEPTH
from durablevs.core.kernels import (
    ModelArrays,
    fk,
    fk_frames,
    geometric_jacobian,
    image_jacobian,
    points_and_jacobian,
    pose_twists,
    prepare,
    so3_exp,
)
from durablevs.inference.joints import METHODS, REG, infer_joints, infer_joints_from_pose, random_starts, wrap_near
from durablevs.inference.pose import infer_pose
from durablevs.inference.reference import image_rms

__all__ = ["MIN_DEPTH", "METHODS", "REG", "ModelArrays", "prepare", "fk_np", "fk_frames_np", "geometric_jacobian_np",
           "image_jacobian_np", "points_and_jacobian_np", "so3_exp_np", "pose_twists_np", "random_starts",
           "wrap_near", "image_residual", "pose_from_image", "joints_from_pose", "joints_from_image"]

fk_np = fk
fk_frames_np = fk_frames
geometric_jacobian_np = geometric_jacobian
image_jacobian_np = image_jacobian
points_and_jacobian_np = points_and_jacobian
so3_exp_np = so3_exp
pose_twists_np = pose_twists
image_residual = image_rms


def pose_from_image(model, uv, T0=None, *, cameras=None, features=None, max_iter: int = 50):
    """``infer_pose`` -> (T_world_ee (T, 4, 4), RMS px (T,))."""
    r = infer_pose(model, uv, T0, cameras=cameras, features=features, max_iter=max_iter)
    return r.T_world_ee, r.rms_px


def joints_from_pose(model, T_world_ee, q0=None, limits=None, *, n_starts: int = 32, seed: int = 0,
                     max_iter: int = 100):
    """``infer_joints_from_pose`` -> (q (T, n), RMS 3-D residual (T,))."""
    r = infer_joints_from_pose(model, T_world_ee, q0, limits, n_starts=n_starts, seed=seed, max_iter=max_iter)
    return r.q, r.rms_points


def joints_from_image(model, uv, q0=None, limits=None, *, return_info: bool = False, **kw):
    """``infer_joints`` -> (q (T, n), RMS px (T,)) (and {"iterations", "seconds"} with ``return_info``)."""
    r = infer_joints(model, uv, q0, limits, **kw)
    if return_info:
        return r.q, r.rms_px, {"iterations": np.asarray(r.iterations), "seconds": r.seconds}
    return r.q, r.rms_px
