"""The calibrated baseline for wrist cameras: eye-in-hand IBVS of point features, as a ViSP user runs it.

Index letters: n joints, m features, c cameras, k features seen now and in the target (in one camera).

``EyeInHandIBVS`` is what ``vpServo::EYEINHAND_L_cVe_eJe`` with ``vpFeaturePoint`` does for a camera on the
flange watching points fixed in the world (a marker board on the table): normalised image coordinates from the
calibrated intrinsics, the point interaction matrix at the depth each point has in the camera placed by the
datasheet kinematics and the calibrated hand-eye transform, the camera's twist from the joint speeds through
the hand-eye twist transform cVe and the robot Jacobian eJe: s_dot = L cVe eJe q_dot, dq = -lambda
(L cVe eJe)^+ (s - s*). A mixed rig (a wrist camera and fixed cameras watching flange markers) stacks the
eye-to-hand rows of ``durablevs.control.ibvs.CalibratedIBVS`` (s_dot = -L cV J q_dot) with these; a pair whose
pixel does not depend on the joints (a wrist camera on a flange marker, a fixed camera on a world marker) adds
no row.

What it believes is a ``MountedCalibration``: the true cameras plus ``perturb_cameras`` error (default 1% focal
length, 5 mm and 0.5 deg; for a hand camera the pose perturbed is its hand-eye transform T_cam_ee), the
kinematics from the datasheet (``durablevs.control.ibvs.DHKinematics``) and every feature where it was measured
(flange markers as designed in the flange frame, the board's corners in the world). Rows of ``T_cam`` and ``p``
follow the mount convention of the model (``durablevs.core.mounts``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from durablevs.control.ibvs import INTERACTIONS, PoseJacobian, camera_rows
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.core.mounts import hand_cameras, motion_sign, parse_camera_mount, parse_feature_mount


@dataclass
class MountedCalibration:
    """What the eye-in-hand baseline believes.

    K (c, 4) [fx, fy, cx, cy]; T_cam (c, 4, 4): T_cam_world of a fixed camera, T_cam_ee (the hand-eye transform)
    of a hand camera; kinematics: the datasheet arm (``PoseJacobian``); p (m, 3): a flange feature in the
    end-effector frame, a world feature in the world frame; camera_mount (c letters W/H) and feature_mount
    (m letters E/W) as in the dataset (None: all default)."""

    K: np.ndarray
    T_cam: np.ndarray
    kinematics: PoseJacobian
    p: np.ndarray
    camera_mount: str | None = None
    feature_mount: str | None = None

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64)
        self.T_cam = np.asarray(self.T_cam, dtype=np.float64)
        self.p = np.asarray(self.p, dtype=np.float64)
        c, m = self.K.shape[0], self.p.shape[0]
        if self.K.shape != (c, 4) or self.T_cam.shape != (c, 4, 4) or self.p.shape != (m, 3):
            raise DVSError(f"calibration: K must be (c, 4), T_cam (c, 4, 4), p (m, 3); found {self.K.shape}, "
                           f"{self.T_cam.shape}, {self.p.shape}")
        self.camera_mount = parse_camera_mount(self.camera_mount, c)
        self.feature_mount = parse_feature_mount(self.feature_mount, m)

    def cameras_and_points(self, T_world_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """At the end-effector pose T_world_ee (4, 4): each camera's T_cam_world (c, 4, 4) and each feature's
        world position (m, 3), as this calibration places them."""
        hand = hand_cameras(self.camera_mount, self.K.shape[0])
        T_ee_world = np_inv(T_world_ee)
        T_cw = np.where(hand[:, None, None], self.T_cam @ T_ee_world, self.T_cam)
        p_moved = self.p @ T_world_ee[:3, :3].T + T_world_ee[:3, 3]
        sign = motion_sign(None, self.feature_mount, 1, self.p.shape[0])[0]  # +1 flange feature, 0 world
        return T_cw, np.where(sign[:, None] > 0, p_moved, self.p)


class EyeInHandIBVS:
    """Eye-in-hand (and mixed-rig) IBVS of point features, as ViSP does it (``vpServo::EYEINHAND_L_cVe_eJe``).

    For each feature j seen now and in the target by camera i whose pixel depends on the joints: s = (x, y) =
    ((u - cx)/fx, (v - cy)/fy) with the calibrated intrinsics; Z its depth in camera i placed by the calibrated
    kinematics at the measured joints (and the calibrated hand-eye transform for a hand camera); L_j the point
    interaction matrix (``point_interaction``). ``camera_twist_transform`` maps the end effector's twist J(q)
    q_dot into camera i (at its origin, in its axes); a hand camera moves with it: s_dot = L cV J q_dot, a
    fixed camera sees its flange features move the other way: s_dot = -L cV J q_dot. All rows are stacked:
    dq = -gain J_task^+ (s - s*). interaction: "current" (L at s, ViSP's vpServo::CURRENT), "desired" (L at s*
    with the current Z) or "mean". Needs encoders.
    """

    name = "ibvs-hand"

    def __init__(self, calibration: MountedCalibration, gain: float = 0.5, interaction: str = "current"):
        if interaction not in INTERACTIONS:
            raise DVSError(f"interaction must be current, desired or mean, found {interaction!r}")
        self.cal = calibration
        self.gain = float(gain)
        self.interaction = interaction
        c, m = calibration.K.shape[0], calibration.p.shape[0]
        # +1: the feature moves, the camera does not; -1: the camera moves; 0: the pixel is constant
        self.sign = motion_sign(calibration.camera_mount, calibration.feature_mount, c, m)
        self.last: dict = {}

    def start(self, target, q_meas, obs, q_base=None):
        if q_meas is None:
            raise DVSError("the calibrated IBVS baseline needs joint encoders (its robot Jacobian is evaluated at "
                           "them)")
        K = self.cal.K
        if np.shape(target) != (K.shape[0], self.cal.p.shape[0], 2):
            raise DVSError(f"target pixels must have shape ({K.shape[0]}, {self.cal.p.shape[0]}, 2) for this "
                           f"calibration, found {np.shape(target)}")
        self.s_star = (target - K[:, None, 2:]) / K[:, None, :2]  # (c, m, 2) normalised coordinates

    def step(self, obs, q_meas, q_base):
        cal = self.cal
        K = cal.K
        s = (obs - K[:, None, 2:]) / K[:, None, :2]
        ok = np.isfinite(s).all(-1) & np.isfinite(self.s_star).all(-1) & (self.sign != 0)
        if not ok.any():
            return None
        T_world_ee, J_world = cal.kinematics.pose_jacobian(q_meas)
        T_cw, p_world = cal.cameras_and_points(T_world_ee)
        rows, errs = [], []
        for i in range(K.shape[0]):
            idx = np.nonzero(ok[i])[0]
            if not len(idx):
                continue
            LcVJ, err = camera_rows(s[i, idx], self.s_star[i, idx], T_cw[i], p_world[idx], T_world_ee[:3, 3],
                                    J_world, self.interaction)
            sign = np.repeat(self.sign[i, idx], 2)[:, None]  # per row: +1 feature moves, -1 camera moves
            rows.append(-sign * LcVJ)  # (2 k, n)
            errs.append(err)
        Jt = np.concatenate(rows)
        e = np.concatenate(errs)
        dq = -self.gain * (np.linalg.pinv(Jt, rcond=1e-8) @ e)
        self.last = {"features": int(len(e) // 2)}
        return dq
