"""Every query control makes of a model's numpy path, in one place: single-configuration views of the kernel
(``durablevs.core.kernels``) and of the joints-from-image solver (``durablevs.inference.joints.infer_joints``).

Index letters: n joints, m features, c cameras.

The laws (``durablevs.control.laws``) and the calibrated baseline's datasheet kinematics
(``durablevs.control.ibvs.DHKinematics``) reach the model only through these functions.
"""

from __future__ import annotations

import numpy as np

from durablevs.core import kernels
from durablevs.inference.joints import infer_joints


def prepare(model):
    """A DVSModel (or arrays already prepared, returned as they are) -> the arrays the numpy path reads."""
    return kernels.prepare(model)


def learned_pixel_noise(model) -> float | None:
    """The pixel noise (px, one sigma) a model was learned with, ``meta["noise_sigma_px"]``; None if not recorded.

    model: a DVSModel or its prepared arrays (arrays built without a model record none)."""
    src = model.model if isinstance(model, kernels.ModelArrays) else model
    return (getattr(src, "meta", None) or {}).get("noise_sigma_px")


def joints_from_image(A, uv: np.ndarray, q0: np.ndarray | None = None, *, limits: np.ndarray | None = None,
                      robust: float | None = None, n_starts: int = 16,
                      fallback_px: float | None = None) -> tuple[np.ndarray, float]:
    """Joints q (n,) whose predicted pixels match one image uv (c, m, 2) (NaN = don't care), and the RMS pixel
    residual (NaN when no feature is observed).

    A: ``prepare(model)``. q0 (n,): warm start (None: multi-start over ``n_starts`` configurations). limits (n, 2),
    robust (Huber scale, px) and fallback_px as ``durablevs.inference.joints.infer_joints``."""
    guess = None if q0 is None else np.asarray(q0, dtype=np.float64)[None]
    r = infer_joints(A, uv[None], guess, limits=limits, n_starts=n_starts, fallback_px=fallback_px, robust=robust)
    return r.q[0], float(r.rms_px[0])


def image_jacobian(A, q: np.ndarray) -> np.ndarray:
    """J (c, m, 2, n): derivative of the predicted pixels with respect to the joints q (n,). A: ``prepare(model)``."""
    _, J, _ = kernels.image_jacobian(A, q[None])
    return J[0]


def dh_chain(dh: np.ndarray, T_world_base: np.ndarray | None = None, joint_types: str | None = None):
    """A standard-DH chain alone, for ``chain_pose_jacobian``: dh (n, 4) [theta_offset, d, a, alpha] rows,
    T_world_base (4, 4) (default identity), joint_types n letters R/P (default all revolute): the kernel's
    kinematics-only arrays (no features, no cameras)."""
    return kernels.ModelArrays.kinematics_only(T_world_base, dh, joint_types)


def chain_pose_jacobian(chain, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics and geometric Jacobian of a ``dh_chain`` at joints q (n,): T_world_ee (4, 4) and
    J (6, n) in the world frame, rows [linear velocity of the end-effector origin; angular velocity]."""
    T, J = kernels.geometric_jacobian(chain, np.asarray(q, dtype=np.float64)[None])
    return T[0], J[0]
