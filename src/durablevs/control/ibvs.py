"""The calibrated baseline: eye-to-hand IBVS of point features, as a ViSP user runs it.

Index letters: n joints, m features, c cameras, k features seen now and in the target (in one camera).

``CalibratedIBVS`` is what ``vpServo::EYETOHAND_L_cVf_fVe_eJe`` with ``vpFeaturePoint`` does for point features
seen by fixed cameras: normalised image coordinates from the calibrated intrinsics, the point interaction
matrix at the depth estimated from the calibrated camera pose, robot kinematics and marker geometry, the robot
Jacobian mapped into each camera, features of all cameras stacked, dq = -lambda (L cVe eJe)^+ e.

What it believes is a ``Calibration``: the true cameras plus configurable error (``perturb_cameras``: default 1%
focal length, 5 mm and 0.5 deg camera pose), kinematics from the datasheet (``DHKinematics`` for a DH table;
``durablevs.sim.pybullet.client.URDFKinematics`` for a URDF) and the marker geometry as designed. The simulated
cells' calibrations are built in ``durablevs.sim.servo_cell``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from durablevs.control import model_queries
from durablevs.core.errors import DVSError
from durablevs.core.geometry import matrix_from_rotvec, np_inv

INTERACTIONS = ("current", "desired", "mean")
MIN_DEPTH_M = 1e-3  # depths of features estimated at or behind a camera are clamped here (metres)


class PoseJacobian(Protocol):
    """Robot kinematics as the baseline needs them (``DHKinematics``, ``URDFKinematics``)."""

    def pose_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """q (n,) -> T_world_ee (4, 4), J (6, n): world frame, [linear velocity of the ee origin; angular]."""
        ...


class DHKinematics:
    """Datasheet kinematics of a standard-DH arm: dh (n, 4) [theta_offset, d, a, alpha], T_world_base (4, 4)
    (default identity), joint_types n letters R/P (default all revolute; a prismatic row's d = d_offset + q,
    q in metres). ``pose_jacobian(q) -> T_world_ee (4, 4), J (6, n)`` (world frame, [linear velocity of the ee
    origin; angular velocity]; a slide has linear part z and no angular part)."""

    def __init__(self, dh, T_world_base=None, joint_types: str | None = None):
        self._chain = model_queries.dh_chain(dh, T_world_base, joint_types)
        self.n = np.asarray(dh).shape[0]

    def pose_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        return model_queries.chain_pose_jacobian(self._chain, q)


@dataclass
class Calibration:
    """What the calibrated baseline believes: intrinsics K (c, 4) [fx, fy, cx, cy], camera poses T_cam_world
    (c, 4, 4), the robot kinematics (``PoseJacobian``) and the feature points in the end-effector frame
    p_ee (m, 3)."""

    K: np.ndarray
    T_cam_world: np.ndarray
    kinematics: PoseJacobian
    p_ee: np.ndarray


def perturb_cameras(K, T_cam_world, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A realistic camera calibration: the true K (c, 4) and T_cam_world (c, 4, 4) with each camera's focal
    lengths scaled by 1 +- focal (random sign), its centre moved by ``trans`` (metres) in a random direction and
    its orientation turned by ``rot_deg`` about a random axis. Returns (K' (c, 4), T_cam_world' (c, 4, 4))."""
    rng = np.random.default_rng([int(seed), 4242])
    K = np.array(K, dtype=np.float64)
    T = np.array(T_cam_world, dtype=np.float64)
    out = []
    for i in range(K.shape[0]):
        K[i, :2] *= 1.0 + focal * rng.choice([-1.0, 1.0])
        T_world_cam = np_inv(T[i])
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        E = np.eye(4)
        E[:3, :3] = matrix_from_rotvec(np.radians(rot_deg) * a)
        T_world_cam = T_world_cam @ E
        T_world_cam[:3, 3] += trans * u
        out.append(np_inv(T_world_cam))
    return K, np.stack(out)


def point_interaction(x: np.ndarray, y: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """The point interaction matrix of k points: normalised coordinates x, y (k,) and depths Z (k,) ->
    L (2k, 6) stacked [[-1/Z, 0, x/Z, xy, -(1+x^2), y], [0, -1/Z, y/Z, 1+y^2, -xy, -x]], so that
    s_dot = L v for a camera moving with twist v = [linear; angular] (camera frame) (ViSP
    vpFeaturePoint::interaction; Chaumette & Hutchinson 2006, eq. 11)."""
    k = len(x)
    L = np.zeros((k, 2, 6))
    iz = 1.0 / Z
    L[:, 0] = np.stack([-iz, 0 * x, x * iz, x * y, -(1 + x * x), y], -1)
    L[:, 1] = np.stack([0 * x, -iz, y * iz, 1 + y * y, -x * y, -x], -1)
    return L.reshape(2 * k, 6)


def camera_twist_transform(T_cam_world: np.ndarray, o_world: np.ndarray) -> np.ndarray:
    """cV (6, 6): a twist [v; w] of a body at point o_world (3,), in world axes -> the same motion as the twist
    at the camera's origin, in camera axes (T_cam_world (4, 4)). v_cam = R (v + w x (c - o)) = R v - R [c - o]x w,
    w_cam = R w, with R the camera's rotation and c its centre in the world."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    d = -R.T @ t - o_world
    Dx = np.array([[0, -d[2], d[1]], [d[2], 0, -d[0]], [-d[1], d[0], 0]])
    cV = np.zeros((6, 6))
    cV[:3, :3] = R
    cV[:3, 3:] = -R @ Dx
    cV[3:, 3:] = R
    return cV


def camera_rows(s: np.ndarray, s_star: np.ndarray, T_cam_world: np.ndarray, p_world: np.ndarray,
                o_world: np.ndarray, J_world: np.ndarray, interaction: str) -> tuple[np.ndarray, np.ndarray]:
    """One camera's IBVS rows for its k features seen now and in the target: s, s_star (k, 2) normalised
    coordinates now and in the target, T_cam_world (4, 4) the calibrated camera, p_world (k, 3) the calibrated
    feature positions, o_world (3,) the end-effector origin and J_world (6, n) its Jacobian -> (L cV J (2 k, n),
    s - s* (2 k,)); L at the depth Z of each point in the camera (at least MIN_DEPTH_M), at s (``current``), at s*
    (``desired``) or their average (``mean``). The caller signs the rows by who moves."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    Z = np.maximum((p_world @ R.T + t)[:, 2], MIN_DEPTH_M)
    cVJ = camera_twist_transform(T_cam_world, o_world) @ J_world  # (6, n)
    xs = s if interaction != "desired" else s_star
    L = point_interaction(xs[:, 0], xs[:, 1], Z)
    if interaction == "mean":
        L = 0.5 * (L + point_interaction(s_star[:, 0], s_star[:, 1], Z))
    return L @ cVJ, (s - s_star).reshape(-1)


class CalibratedIBVS:
    """Eye-to-hand IBVS of point features, as ViSP does it (``vpServo::EYETOHAND_L_cVf_fVe_eJe``).

    For each feature j seen now and in the target, in camera i: s = (x, y) = ((u - cx)/fx, (v - cy)/fy) with the
    calibrated intrinsics; Z = its depth in the calibrated camera at the features' position from the calibrated
    kinematics at the measured joints; L_j the point interaction matrix (``point_interaction``). The end
    effector's twist expressed in camera i (at its origin) is cV_i J(q) q_dot (``camera_twist_transform``), and
    for a fixed camera watching a moving target s_dot = -L cV J q_dot. All cameras' rows are stacked:
    J_task = [-L_i cV_i J]; dq = -gain J_task^+ (s - s*).
    interaction: "current" (L at s, Z: ViSP's vpServo::CURRENT), "desired" (L at s* with the current Z) or
    "mean" (their average). Needs encoders.
    """

    name = "ibvs"

    def __init__(self, calibration: Calibration, gain: float = 0.5, interaction: str = "current"):
        if interaction not in INTERACTIONS:
            raise DVSError(f"interaction must be current, desired or mean, found {interaction!r}")
        self.cal = calibration
        self.gain = float(gain)
        self.interaction = interaction
        self.last = {}

    def start(self, target, q_meas, obs, q_base=None):
        if q_meas is None:
            raise DVSError("the calibrated IBVS baseline needs joint encoders (its robot Jacobian is evaluated at "
                           "them)")
        K = self.cal.K
        self.s_star = (target - K[:, None, 2:]) / K[:, None, :2]  # (c, m, 2) normalised coordinates

    def step(self, obs, q_meas, q_base):
        cal = self.cal
        K = cal.K
        s = (obs - K[:, None, 2:]) / K[:, None, :2]
        ok = np.isfinite(s).all(-1) & np.isfinite(self.s_star).all(-1)
        if not ok.any():
            return None
        T_world_ee, J_world = cal.kinematics.pose_jacobian(q_meas)
        p_world = cal.p_ee @ T_world_ee[:3, :3].T + T_world_ee[:3, 3]  # (m, 3) the calibrated feature positions
        rows, errs = [], []
        for i in range(K.shape[0]):
            idx = np.nonzero(ok[i])[0]
            if not len(idx):
                continue
            LcVJ, err = camera_rows(s[i, idx], self.s_star[i, idx], cal.T_cam_world[i], p_world[idx],
                                    T_world_ee[:3, 3], J_world, self.interaction)
            rows.append(-LcVJ)  # (2 k, n): a fixed camera watching a moving target
            errs.append(err)
        Jt = np.concatenate(rows)
        e = np.concatenate(errs)
        dq = -self.gain * (np.linalg.pinv(Jt, rcond=1e-8) @ e)
        self.last = {"features": int(len(e) // 2)}
        return dq
