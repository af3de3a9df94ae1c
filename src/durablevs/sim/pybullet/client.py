"""PyBullet clients: the optional import, the camera conventions of its renderer, and a URDF chain's kinematics.

Index letters: n joints, c cameras, N points. Transforms (4, 4) float64; OpenCV camera frame (x right, y down,
z forward) unless named GL.

PyBullet is an optional dependency (``pip install durablevs[sim]``); :func:`import_pybullet` imports it only
when a client is made.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.core.geometry import look_at

# OpenCV camera (x right, y down, z forward) -> OpenGL camera (x right, y up, z backward)
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def import_pybullet():
    """(pybullet, pybullet_data), or a DVSError that says how to install them."""
    try:
        import pybullet
        import pybullet_data
    except ImportError:
        raise DVSError("PyBullet cells need the simulator: install durablevs[sim] (pip install pybullet)") from None
    return pybullet, pybullet_data


# ---------------------------------------------------------------------------------------------------
# camera conventions


def tinyrenderer_pixel_offset(supersample: int = 1) -> tuple[float, float]:
    """(dx, dy): OpenCV principal point = OpenGL window-coordinate principal point - (dx, dy), in px.

    Measured (tests/sim/test_pybullet_cell.py::test_renderer_pixel_convention, and an edge sweep at 64x48,
    320x240, 640x480, centred and off-centre principal points): TinyRenderer fills pixel (i, j) with the
    surface seen at window coordinates (i, j + 1), where the OpenGL convention would be (i + 1/2, j + 1/2).
    Rendering at s times the resolution and averaging s x s blocks (``cv2.INTER_AREA``) puts the low-res
    pixel's sample centroid at (i + (s-1)/(2s), j + (s+1)/(2s)); s = 1 gives (0, 1), s -> inf gives (1/2, 1/2).
    """
    s = int(supersample)
    return (s - 1) / (2.0 * s), (s + 1) / (2.0 * s)


def projection_from_intrinsics(K4, width: int, height: int, supersample: int = 1, near: float = 0.02,
                               far: float = 10.0) -> list:
    """OpenGL projection matrix (16 floats, column-major, as PyBullet wants) whose rendered images have the
    OpenCV intrinsics ``K4`` = [fx, fy, cx, cy] at ``width`` x ``height`` (after super-sampling by s)."""
    fx, fy, cx, cy = (float(x) for x in K4)
    dx, dy = tinyrenderer_pixel_offset(supersample)
    cxw, cyw = cx + dx, cy + dy  # window coordinates (origin at the top-left image corner)
    P = np.zeros((4, 4))
    # x_ndc = P00 x/z - P02 and y_ndc = -P11 y/z - P12 for an OpenCV point (x, y, z); u_w = (x_ndc+1) W/2 and
    # v_w = (1-y_ndc) H/2 give the four entries below.
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 1.0 - 2.0 * cxw / width
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * cyw / height - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.reshape(-1).tolist()


def intrinsics_from_projection(proj, width: int, height: int, supersample: int = 1) -> np.ndarray:
    """Inverse of ``projection_from_intrinsics``: (16,) column-major OpenGL matrix -> [fx, fy, cx, cy] (4,)."""
    P = np.asarray(proj, dtype=np.float64).reshape(4, 4).T
    dx, dy = tinyrenderer_pixel_offset(supersample)
    fx = P[0, 0] * width / 2.0
    fy = P[1, 1] * height / 2.0
    cx = (1.0 - P[0, 2]) * width / 2.0 - dx
    cy = (1.0 + P[1, 2]) * height / 2.0 - dy
    return np.array([fx, fy, cx, cy])


def view_matrix(T_cam_world: np.ndarray) -> list:
    """PyBullet view matrix (16 floats, column-major) of an OpenCV camera pose T_cam_world (4, 4)."""
    return (CV_TO_GL @ np.asarray(T_cam_world, dtype=np.float64)).T.reshape(-1).tolist()


def project_points(K4: np.ndarray, T_cam_world: np.ndarray, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Analytic pinhole projection. K4 (c, 4), T_cam_world (c, 4, 4), p_world (m, 3) -> uv (c, m, 2), depth (c, m)."""
    p_cam = np.einsum("cij,mj->cmi", T_cam_world[:, :3, :3], p_world) + T_cam_world[:, None, :3, 3]
    z = p_cam[..., 2]
    zs = np.where(z > 1e-9, z, np.nan)
    u = K4[:, None, 0] * p_cam[..., 0] / zs + K4[:, None, 2]
    v = K4[:, None, 1] * p_cam[..., 1] / zs + K4[:, None, 3]
    return np.stack([u, v], -1), z


@dataclass
class CameraSpec:
    """One camera: pose (OpenCV T_cam_world), resolution, and either intrinsics K4 or a vertical FOV.

    With ``K4`` None the principal point is the centre of the image and fx = fy = (H/2) / tan(fov/2).
    """

    T_cam_world: np.ndarray
    width: int = 640
    height: int = 480
    fov_deg: float = 45.0
    K4: np.ndarray | None = None

    @staticmethod
    def looking_at(eye, target, up=(0.0, 0.0, 1.0), **kw) -> CameraSpec:
        return CameraSpec(look_at(np.asarray(eye, float), np.asarray(target, float), up), **kw)

    def intrinsics(self) -> np.ndarray:
        if self.K4 is not None:
            return np.asarray(self.K4, dtype=np.float64).reshape(4)
        f = 0.5 * self.height / np.tan(np.radians(self.fov_deg) / 2.0)
        return np.array([f, f, (self.width - 1) / 2.0, (self.height - 1) / 2.0])



# ---------------------------------------------------------------------------------------------------
# clients and URDF chains


def quat_xyzw_to_R(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def R_to_quat_xyzw(R) -> list:
    return Rotation.from_matrix(R).as_quat().tolist()  # SciPy order is [x, y, z, w], as PyBullet's


class PyBulletClient:
    """Owns one PyBullet client (``self._p`` the module, ``self._cid`` the client id): ``close`` disconnects
    it once, and so does garbage collection."""

    def close(self) -> None:
        if getattr(self, "_cid", None) is not None:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            except Exception:
                pass
            self._cid = None

    def __del__(self):
        self.close()


def movable_chain(p, body: int, cid: int, ee_link: str) -> tuple[list[int], int]:
    """The revolute / prismatic joints from the base of ``body`` to the link named ``ee_link``, base first, and
    that link's index."""
    names, parents = {}, {}
    for j in range(p.getNumJoints(body, physicsClientId=cid)):
        info = p.getJointInfo(body, j, physicsClientId=cid)
        names[info[12].decode()] = j
        parents[j] = info[16]
    if ee_link not in names:
        raise DVSError(f"link '{ee_link}' is not in the URDF; its links are {', '.join(sorted(names))}")
    ee = names[ee_link]
    chain = []
    j = ee
    while j >= 0:
        if p.getJointInfo(body, j, physicsClientId=cid)[2] in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
            chain.append(j)
        j = parents[j]
    if not chain:
        raise DVSError(f"link '{ee_link}' has no movable joint between it and the base")
    return chain[::-1], ee


class URDFKinematics(PyBulletClient):
    """Kinematics of a URDF chain evaluated by its own PyBullet client (no rendering, not the cell's): the
    "datasheet" model of a simulated arm. Jacobian by central differences of the link pose, h = 1e-3 rad
    (PyBullet reports link poses in single precision, ~1e-7 m, so a smaller h would amplify that)."""

    def __init__(self, urdf: str, ee_link: str):
        p, pybullet_data = import_pybullet()
        self._p = p
        self._cid = p.connect(p.DIRECT)
        path = urdf if os.path.isabs(urdf) else os.path.join(pybullet_data.getDataPath(), urdf)
        try:
            self._body = p.loadURDF(path, useFixedBase=True, physicsClientId=self._cid)
        except p.error:
            self.close()
            raise DVSError(f"{path}: PyBullet could not load this URDF") from None
        self._joints, self._ee = movable_chain(p, self._body, self._cid, ee_link)
        self.n = len(self._joints)

    def pose(self, q) -> np.ndarray:
        p = self._p
        for j, x in zip(self._joints, np.asarray(q, dtype=np.float64)):
            p.resetJointState(self._body, j, float(x), physicsClientId=self._cid)
        st = p.getLinkState(self._body, self._ee, computeForwardKinematics=True, physicsClientId=self._cid)
        T = np.eye(4)
        T[:3, :3] = quat_xyzw_to_R(st[5])
        T[:3, 3] = st[4]
        return T

    def pose_jacobian(self, q, h: float = 1e-3):
        q = np.asarray(q, dtype=np.float64)
        T = self.pose(q)
        J = np.zeros((6, self.n))
        for i in range(self.n):
            d = np.zeros(self.n)
            d[i] = h
            Tp, Tm = self.pose(q + d), self.pose(q - d)
            J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T  # = [omega]x
            J[3:, i] = [W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]
            J[3:, i] *= 0.5
        return T, J


