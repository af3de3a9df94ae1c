"""The robots of the PyBullet cells (URDF, end-effector link, home) and the marker cube on their end-effector.

Index letters: n joints, K markers (m = 4K corners).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_T

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets")


# ---------------------------------------------------------------------------------------------------
# robots and marker layouts


@dataclass
class URDFRobotSpec:
    """A robot model: URDF file, end-effector link, home joints, where the marker mount sits on the link."""

    urdf: str
    ee_link: str
    home: Sequence[float] | None = None  # (n,); None = zeros clipped to the joint limits
    mount_offset: float = 0.07  # distance of the marker cube's centre from the link origin along its z axis
    spread: float | Sequence[float] = 0.3  # half-width (rad) of the random joint actions around home
    description: str = ""


def robot_specs() -> dict:
    return {
        # UR5 from its published DH table (assets/ur5_dh.urdf); tool pointing down, arm along -x.
        "ur5": URDFRobotSpec(
            os.path.join(ASSETS, "ur5_dh.urdf"), "tool0", [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0],
            0.065, [0.35, 0.3, 0.3, 0.35, 0.35, 0.8], "UR5 (standard DH dimensions, own URDF)"),
        "xarm6": URDFRobotSpec(
            "xarm/xarm6_robot.urdf", "link6", [0.0, -0.3, -0.9, 0.0, 1.2, 0.0],
            0.065, [0.35, 0.25, 0.25, 0.35, 0.35, 0.8], "UFactory xArm6 (pybullet_data)"),
        # the cube hangs below the fingertips of the hand (panda_hand frame); the fingers are not joints here
        "panda": URDFRobotSpec(
            "franka_panda/panda.urdf", "panda_hand", [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785],
            0.19, [0.35, 0.25, 0.35, 0.3, 0.35, 0.3, 0.8], "Franka Emika Panda (pybullet_data), 7 arm joints"),
    }


ROBOTS = tuple(robot_specs())

def cube_layout(n_markers: int, cube_side: float, offset: float, front=(0.0, 1.0, 0.0)) -> np.ndarray:
    """T_ee_marker (K, 4, 4) for K <= 5 markers on the faces of a cube centred at (0, 0, offset) in the ee frame.

    ``front`` (3,) is a direction in the ee frame (made perpendicular to the tool axis z): the face the cameras
    look at. Faces in order: left of front, front, right of front, back (the sides, with the printed image's
    "down" along the tool axis), and the far end (+z). So with K = 3 a camera anywhere within +-90 deg of the
    front sees one marker within 45 deg of face-on and usually a second one.
    Marker frame: origin at the marker centre, x right and y down in the printed image, z into the surface
    (the OpenCV camera frame of a camera looking straight at it), so the outward normal is -z.
    """
    if not 1 <= n_markers <= 5:
        raise DVSError(f"the cube layout holds 1 to 5 markers, asked for {n_markers}; pass layout=(K, 4, 4) for more")
    R_ee_cube = cube_axes(front)
    f, left, tool = R_ee_cube.T
    faces = ((left, tool), (f, tool), (-left, tool), (-f, tool), (tool, f))
    out = []
    centre = np.array([0.0, 0.0, offset])
    for nrm, y in faces[:n_markers]:
        z = -nrm
        x = np.cross(y, z)
        out.append(np_T(np.stack([x, y, z], 1), centre + nrm * (cube_side / 2.0 + 5e-4)))
    return np.stack(out)


def cube_axes(front) -> np.ndarray:
    """R_ee_cube (3, 3): columns front (made perpendicular to the tool axis z), left (front turned +90 deg
    about z) and z. A front along z falls back to x."""
    f = np.asarray(front, dtype=np.float64).copy()
    f[2] = 0.0
    if np.linalg.norm(f) < 1e-6:
        f = np.array([1.0, 0.0, 0.0])
    f /= np.linalg.norm(f)
    tool = np.array([0.0, 0.0, 1.0])
    return np.stack([f, np.cross(tool, f), tool], 1)


def marker_corners_local(marker_size: float) -> np.ndarray:
    """(4, 3) corners of the black square in the marker frame, OpenCV order TL, TR, BR, BL."""
    h = marker_size / 2.0
    return np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])


