"""Collect a durablevs dataset from *your* robot and cameras: the adapter pattern, runnable without hardware.

    python examples/real_robot.py --samples 10 --out /tmp/real.npz

A real cell is two small objects (see ``durablevs.hardware.interfaces``):

* a robot with ``n_joints``, ``read_joints()`` (None without encoders), ``command_joints(q)`` and optionally
  ``joint_limits`` (n, 2): a few lines around your arm's driver (RTDE, ROS, a vendor SDK ...);
* ``OpenCVCameraRig(devices, marker_ids)``: ``cv2.VideoCapture`` cameras (device indices, files, URLs) and
  the same ArUco detector the simulator uses.

To make this file run anywhere, ``FakeArm`` is a kinematic UR5-sized arm (standard DH, no hardware) and
``FakeCamera`` stands in for ``cv2.VideoCapture``: ``read()`` returns an image of the arm's marker cube drawn
with ``cv2.warpPerspective``. Replace them with your driver and ``devices=[0, 1]`` and the rest is unchanged.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from durablevs.core.geometry import look_at, np_dh, np_inv, np_T
from durablevs.hardware.collection import collect, progress_printer
from durablevs.hardware.interfaces import Cell, OpenCVCameraRig
from durablevs.io.dataset import save_npz
from durablevs.vision.markers import marker_image

# UR5 standard DH table (Universal Robots, "DH parameters for calculations of kinematics and dynamics")
DH_D = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
DH_A = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
DH_ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]
HOME = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
MARKER_IDS = [0, 1, 2]
MARKER_SIZE = 0.05  # black square side, metres


class FakeArm:
    """Stands in for a real arm driver. Replace ``command_joints`` / ``read_joints`` with calls to yours."""

    n_joints = 6
    joint_limits = np.array([[-2 * np.pi, 2 * np.pi]] * 6)

    def __init__(self):
        self.q = HOME.copy()

    def command_joints(self, q) -> None:  # real arm: send the target and wait until it has settled
        self.q = np.asarray(q, dtype=float).copy()

    def read_joints(self) -> np.ndarray:  # real arm: read the encoders (return None if there are none)
        return self.q.copy()

    def T_world_ee(self) -> np.ndarray:  # only the fake cameras need this; a real cell never does
        T = np.eye(4)
        for qi, d, a, al in zip(self.q, DH_D, DH_A, DH_ALPHA):
            T = T @ np_dh(qi, d, a, al)
        return T


def marker_poses(offset: float = 0.065, side: float = 0.087) -> np.ndarray:
    """T_ee_marker (3, 4, 4): three markers on the sides of a cube hanging below the flange.

    Marker frame: x right and y down in the printed image, z into the surface (outward normal -z)."""
    out = []
    for normal in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)):
        n = np.array(normal)
        y = np.array([0.0, 0.0, 1.0])
        z = -n
        out.append(np_T(np.stack([np.cross(y, z), y, z], 1), np.array([0, 0, offset]) + n * side / 2))
    return np.stack(out)


class FakeCamera:
    """Stands in for ``cv2.VideoCapture``: ``read() -> (True, BGR image)`` of the arm's markers."""

    def __init__(self, arm: FakeArm, K4, T_cam_world, size=(640, 480)):
        self.arm, self.K4, self.T_cam_world, self.size = arm, np.asarray(K4, float), T_cam_world, size
        self.T_ee_marker = marker_poses()
        self.textures = [marker_image(i, bit_px=16, white_bits=2) for i in MARKER_IDS]

    def read(self):
        import cv2

        W, H = self.size
        fx, fy, cx, cy = self.K4
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        img = np.full((H, W), 90, np.uint8)
        eye = np_inv(self.T_cam_world)[:3, 3]
        for T_ee_marker, tex in zip(self.T_ee_marker, self.textures):
            T_world_marker = self.arm.T_world_ee() @ T_ee_marker
            if -T_world_marker[:3, 2] @ (eye - T_world_marker[:3, 3]) <= 0:  # facing away
                continue
            T_cam_marker = self.T_cam_world @ T_world_marker
            S = tex.shape[0]
            half = MARKER_SIZE / 2 * 10 / 6  # 6 bits of marker, 2 white bits each side
            # texture pixel (x, y) -> marker plane (X, Y) -> image: a homography
            A = np.array([[2 * half / S, 0, -half + half / S], [0, 2 * half / S, -half + half / S], [0, 0, 1]])
            Hm = K @ T_cam_marker[:3][:, [0, 1, 3]] @ A
            warped = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            mask = cv2.warpPerspective(np.full_like(tex, 255), Hm, (W, H), flags=cv2.INTER_LINEAR, borderValue=0)
            a = mask.astype(float) / 255.0
            img = (a * warped + (1 - a) * img).astype(np.uint8)
        return True, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def make_fake_cell(n_cameras: int = 2) -> Cell:
    arm = FakeArm()
    target = arm.T_world_ee()[:3, 3] - np.array([0, 0, 0.065])
    cams = []
    for k in range(n_cameras):
        az = np.radians(-60 + 120 * k)
        eye = target + 0.75 * np.array([np.cos(az) * 0.9, np.sin(az) * 0.9, 0.42])
        f = 240 / np.tan(np.radians(22.5))
        cams.append(FakeCamera(arm, [f, f, 319.5, 239.5], look_at(eye, target)))
    # with hardware: OpenCVCameraRig([0, 1], marker_ids=MARKER_IDS) and your own robot adapter
    return Cell(arm, OpenCVCameraRig(cams, marker_ids=MARKER_IDS))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="dataset .npz to write (default: none)")
    args = ap.parse_args(argv)
    cell = make_fake_cell()
    try:
        got = collect(cell, args.samples, home=HOME, spread=0.25, seed=args.seed,
                      progress=progress_printer("real_robot example"))
    finally:
        cell.close()
    seen = np.isfinite(got.pixels).all(-1).mean()
    _, c, m, _ = got.pixels.shape
    print(f"{len(got.joints)} samples, {c} cameras, {m} features, {seen:.0%} observed")
    if args.out:
        save_npz(args.out, joints=got.joints, pixels=got.pixels, actions=got.actions,
                 image_size=np.array([[640.0, 480.0]] * got.pixels.shape[1]))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
