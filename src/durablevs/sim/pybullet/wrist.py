"""PyBullet cells with a wrist (hand) camera looking at a marker board on the table, optionally with fixed cameras.

Index letters: n joints, h hand cameras (here 1), f fixed cameras, c = h + f cameras, K = K_e + K_w markers
(K_e on the end effector, K_w on the board), m = 4K features, T samples.

The hand camera rides on the end-effector ("flange") link: its pose is T_world_cam(q) = T_world_ee(q) T_ee_cam
with a fixed T_ee_cam (``wrist_mount``: a few centimetres beside the flange, looking along the tool axis, tilted
outward by a few degrees). Every sample renders it with TinyRenderer (``p.DIRECT``) from that pose. The board
(``board_layout``: a grid of ArUco markers, ids ``BOARD_IDS`` by default, DICT_4X4_50, on a light plate) lies on the
table (z = 0) where the hand camera's optical axis meets it at home, so it is 0.3-0.7 m from the camera there.

A mixed rig keeps f fixed cameras and K_e markers on a cube on the flange as well (the usual fixed-camera cell).
Camera order: hand camera first, then the fixed ones; feature order: the end-effector markers first, then the
board's. The mounts follow the dataset convention (../shared/design.md): ``camera_mount`` "H" + "W" * f,
``feature_mount`` "E" * 4K_e + "W" * 4K_w.

Truth for evaluation (``true_params``): ``true_T_cam_world`` (c, 4, 4) as the model's parameter array (T_cam_ee
for the hand camera, T_cam_world for a fixed one) and ``true_p_ee`` (m, 3) likewise (the end-effector frame for E
rows, the world = robot base frame for W rows). The attribute ``true_T_cam_world`` of the cell itself is the
*current* world pose of every camera (what is rendered), as in ``PyBulletCell``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T
from durablevs.hardware.collection import collect
from durablevs.sim.pybullet.cell import PyBulletCell, default_cameras
from durablevs.sim.pybullet.client import (
    CameraSpec,
    R_to_quat_xyzw,
    URDFKinematics,
    import_pybullet,
    project_points,
    view_matrix,
)
from durablevs.sim.pybullet.collection import cell_arrays, save_sample_images
from durablevs.sim.pybullet.robots import cube_axes, cube_layout, robot_specs
from durablevs.sim.pybullet.world_markers import WorldMarkers
from durablevs.vision.markers import CORNERS_PER_MARKER, dictionary_bits

BOARD_IDS = tuple(range(10, 18))
"""Default board marker ids (DICT_4X4_50): distinct from the end-effector markers' 0..4."""

WRIST_OFFSET = {"ur5": (0.075, 0.0, 0.0), "xarm6": (0.075, 0.0, 0.0), "panda": (0.085, 0.0, 0.0)}
"""Camera centre in the end-effector frame (metres) per robot: beside the flange (Panda: beside the hand, across
its fingers' opening direction y so that the fingers stay out of view)."""
WRIST_TILT_DEG = 15.0
"""Outward tilt of the optical axis from the tool axis (about the ee y axis), degrees."""
WRIST_ROLL_DEG = 3.0
"""A small roll of the camera about its own optical axis (a real bracket is never exactly square)."""

HAND_SPREAD = {
    "ur5": (0.2, 0.15, 0.15, 0.25, 0.25, 0.8),
    "xarm6": (0.2, 0.15, 0.15, 0.25, 0.2, 0.8),
    "panda": (0.2, 0.15, 0.2, 0.15, 0.25, 0.2, 0.8),
}
"""Half-widths (rad) of the random joint actions of a hand-camera collection: small on the joints that swing the
view, large on the last one (a roll about the tool axis keeps the board in view)."""

MIN_BOARD_MARKERS = 2
"""A sample is kept only if every hand camera detects at least this many board markers."""


def wrist_mount(offset=(0.075, 0.0, 0.0), tilt_deg: float = WRIST_TILT_DEG, roll_deg: float = WRIST_ROLL_DEG):
    """T_ee_cam (4, 4): camera at ``offset`` (3,) in the ee frame, optical axis z along the tool axis turned outward
    by ``tilt_deg`` about ee y (toward +x), image x along ee x (before the roll), rolled by ``roll_deg``."""
    t = np.radians(tilt_deg)
    z = np.array([np.sin(t), 0.0, np.cos(t)])
    x = np.array([np.cos(t), 0.0, -np.sin(t)])
    y = np.cross(z, x)
    r = np.radians(roll_deg)
    x, y = np.cos(r) * x + np.sin(r) * y, -np.sin(r) * x + np.cos(r) * y
    return np_T(np.stack([x, y, z], 1), np.asarray(offset, dtype=np.float64))


def board_layout(centre, n_markers: int = 6, marker_size: float = 0.05, pitch: float | None = None,
                 yaw: float = 0.0) -> np.ndarray:
    """T_world_marker (K_w, 4, 4) of a board lying flat (facing up) centred at ``centre`` (3,): markers on a grid of
    2 rows by ceil(K_w / 2) columns (one row for K_w <= 3), ``pitch`` metres apart (default 1.9 marker sides),
    turned by ``yaw`` (rad) about the vertical. Marker frame: x right, y down in the printed image, z into the
    board (the outward normal is world +z)."""
    if not 1 <= n_markers <= 16:
        raise DVSError(f"a board holds 1 to 16 markers, asked for {n_markers}")
    pitch = 1.9 * marker_size if pitch is None else float(pitch)
    rows = 1 if n_markers <= 3 else 2
    cols = int(np.ceil(n_markers / rows))
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    R = np.stack([ex, -ey, [0.0, 0.0, -1.0]], 1)  # printed image x along ex, its "down" along -ey, z into the board
    out = []
    for k in range(n_markers):
        i, j = divmod(k, cols)
        dx = (j - (cols - 1) / 2.0) * pitch
        dy = ((rows - 1) / 2.0 - i) * pitch
        out.append(np_T(R, np.asarray(centre, dtype=np.float64) + dx * ex + dy * ey))
    return np.stack(out)


class WristCameraCell(WorldMarkers, PyBulletCell):
    """A PyBullet cell whose camera 0 is a wrist camera looking at a marker board on the table (module docstring).

    Parameters (the rest as ``PyBulletCell``)
    ----------
    env: "xarm6", "panda" or "ur5".
    fixed_cameras: f fixed cameras as well (default 0: a hand camera only), placed around the flange's marker
        cube at home as in ``PyBulletCell``.
    ee_markers: K_e markers on the flange's cube (default 3 with fixed cameras, 0 without).
    board_markers, board_ids, board_marker_size: the board's K_w markers (default 6, ids from ``BOARD_IDS``,
        5 cm black squares).
    T_ee_cam: the wrist camera's pose on the flange (default ``wrist_mount`` with this robot's offset).
    board_distance: None = put the board where the optical axis meets the table at home (it must lie 0.25-0.8 m
        from the camera); a number = along the axis at that distance instead (a board on a stand, facing up).
    """

    def __init__(self, env: str = "xarm6", *, fixed_cameras: int = 0, ee_markers: int | None = None,
                 board_markers: int = 6, board_ids: Sequence[int] | None = None, board_marker_size: float = 0.05,
                 T_ee_cam=None, home=None, image_size=(640, 480), fov_deg: float = 45.0, camera_distance: float = 0.75,
                 marker_size: float = 0.05, board_distance: float | None = None, seed: int = 0, **kw):
        specs = robot_specs()
        if env not in specs:
            raise DVSError(f"unknown env '{env}' for a wrist-camera cell; expected one of {', '.join(specs)}")
        spec = specs[env]
        f = int(fixed_cameras)
        if not 0 <= f <= 8:
            raise DVSError(f"fixed cameras must be between 0 and 8, found {fixed_cameras}")
        k_e = (3 if f else 0) if ee_markers is None else int(ee_markers)
        if not 0 <= k_e <= 5:
            raise DVSError(f"ee markers must be between 0 and 5 (faces of the flange cube), found {ee_markers}")
        if f and not k_e:
            raise DVSError("fixed cameras need markers on the end effector to look at (ee_markers >= 1)")
        k_w = int(board_markers)
        if board_ids is None:
            board_ids = BOARD_IDS[:k_w] if k_w <= len(BOARD_IDS) else tuple(range(10, 10 + k_w))
        board_ids = [int(i) for i in board_ids]
        if len(board_ids) != k_w:
            raise DVSError(f"board ids must be {k_w} numbers, found {len(board_ids)}")
        if set(board_ids) & set(range(k_e)):
            raise DVSError(f"board ids {board_ids} must differ from the end-effector marker ids 0..{k_e - 1}")
        self._wrist = None
        T_ee_cam = wrist_mount(WRIST_OFFSET.get(env, (0.075, 0.0, 0.0))) if T_ee_cam is None else np.asarray(
            T_ee_cam, dtype=np.float64)
        if T_ee_cam.shape != (4, 4) or not np.isfinite(T_ee_cam).all():
            raise DVSError(f"T_ee_cam must be a finite (4, 4) transform, found shape {T_ee_cam.shape}")

        # the home pose from the robot's own kinematics (a separate client), to place the board and the cameras
        _, pybullet_data = import_pybullet()
        home_q = np.asarray(spec.home if home is None else home, dtype=np.float64)
        kin = URDFKinematics(spec.urdf, spec.ee_link)
        try:
            T_world_ee0 = kin.pose(home_q)
        finally:
            kin.close()
        T_world_cam0 = T_world_ee0 @ T_ee_cam
        eye, axis = T_world_cam0[:3, 3], T_world_cam0[:3, 2]
        if board_distance is None:
            if axis[2] > -0.2:
                raise DVSError("the wrist camera does not look down at the table at home; pass board_distance")
            dist = float(-eye[2] / axis[2])
        else:
            dist = float(board_distance)
        if not 0.25 <= dist <= 0.8:
            raise DVSError(f"the board would be {dist:.2f} m from the wrist camera at home; expected 0.25-0.8 m")
        centre = eye + dist * axis
        if board_distance is None:
            centre[2] = 0.0
        bits = dictionary_bits() + 2
        quad_half = board_marker_size / 2.0 * (bits + 4) / bits
        plate_top = 0.004
        centre[2] += plate_top + 5e-4
        # the board's long side across the camera's image x, so that the grid fills the wider image axis
        yaw = float(np.arctan2(T_world_cam0[1, 0], T_world_cam0[0, 0]))
        T_world_board = board_layout(centre, k_w, board_marker_size, yaw=yaw)

        W, H = (int(x) for x in image_size)
        hand = CameraSpec(np.eye(4), width=W, height=H, fov_deg=fov_deg)
        cameras = [hand]
        ee_layout = np.zeros((0, 4, 4))
        cube_side = 2.0 * marker_size / 2.0 * (bits + 4) / bits + 0.004
        if f:
            target = T_world_ee0[:3, 3] + T_world_ee0[:3, :3] @ np.array([0, 0, spec.mount_offset])
            fixed = default_cameras(f, target, camera_distance, W, H, fov_deg)
            cameras += fixed
            eyes = np.stack([np_inv(c.T_cam_world)[:3, 3] for c in fixed])
            to_cams = (eyes - target) / np.linalg.norm(eyes - target, axis=1, keepdims=True)
            front_ee = T_world_ee0[:3, :3].T @ to_cams.mean(0)
            ee_layout = cube_layout(k_e, cube_side, spec.mount_offset, front_ee)
        if board_marker_size != marker_size and k_e:
            raise DVSError("the board markers and the flange markers share one size here (marker_size)")
        super().__init__(env, home=home_q, cameras=cameras, marker_ids=[*range(k_e), *board_ids],
                         marker_size=board_marker_size, layout=np.concatenate([ee_layout, T_world_board]), seed=seed,
                         **kw)
        self.spread = np.broadcast_to(np.asarray(HAND_SPREAD.get(env, 0.2), dtype=np.float64), (self.n_joints,)).copy()
        p, cid = self._p, self._cid
        self.n_ee_markers = k_e
        self.board_ids = board_ids
        self.T_world_board = T_world_board
        self.board_distance = dist
        self.camera_mount = "H" + "W" * f
        self.feature_mount = "E" * (CORNERS_PER_MARKER * k_e) + "W" * (CORNERS_PER_MARKER * k_w)
        self.T_ee_cam = T_ee_cam.copy()
        # the plate under the board (light grey, visual only) and the flange cube of a mixed rig
        lo = T_world_board[:, :3, 3].min(0) - quad_half - 0.02
        hi = T_world_board[:, :3, 3].max(0) + quad_half + 0.02
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=[(hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2, plate_top / 2],
                                 rgbaColor=[0.8, 0.8, 0.78, 1], physicsClientId=cid)
        p.createMultiBody(0, -1, vs, [(hi[0] + lo[0]) / 2, (hi[1] + lo[1]) / 2, plate_top / 2], physicsClientId=cid)
        self._cube = None
        if k_e:
            self._cube = self._make_mount(p, cube_side, spec.mount_offset, cube_axes(front_ee))
        self._wrist = True
        self.command_joints(self.home)

    # ----------------------------------------------------------------- markers and cameras
    @property
    def world_marker(self) -> np.ndarray:
        """(K,) bool: marker k is on the board (fixed in the world)."""
        return np.arange(len(self.marker_ids)) >= self.n_ee_markers

    def T_world_marker(self) -> np.ndarray:
        """(K, 4, 4) poses of the markers at the current joints: the flange's, then the board's."""
        k = self.n_ee_markers if self._wrist is not None else len(self.marker_ids)
        T = self.T_ee_marker.copy()
        T[:k] = self.T_world_ee() @ self.T_ee_marker[:k]
        return T

    def command_joints(self, q) -> None:
        super().command_joints(q)
        if self._wrist is None:  # still inside PyBulletCell.__init__
            return
        T_world_ee = self.T_world_ee()
        p = self._p
        if self._cube is not None:
            p.resetBasePositionAndOrientation(self._cube, T_world_ee[:3, 3].tolist(),
                                              R_to_quat_xyzw(T_world_ee[:3, :3]), physicsClientId=self._cid)
        for body, T in zip(self._marker_bodies, self.T_world_marker()):
            p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), R_to_quat_xyzw(T[:3, :3]),
                                              physicsClientId=self._cid)
        T_cam_world = np_inv(T_world_ee @ self.T_ee_cam)
        self.true_T_cam_world[0] = T_cam_world
        self.cameras[0].T_cam_world = T_cam_world.copy()
        self._view[0] = view_matrix(T_cam_world)
        self._last = None


    # ----------------------------------------------------------------- truth and sampling
    def true_params(self) -> dict:
        """The model's parameter arrays of the true geometry, under this cell's mounts: ``true_T_cam_world``
        (c, 4, 4) (T_cam_ee for the hand camera), ``true_p_ee`` (m, 3) (ee frame for E rows, world for W rows),
        ``true_T_ee_cam`` (4, 4), ``true_intrinsics`` (c, 4), ``board_corners_world`` (4 K_w, 3)."""
        T = self.true_T_cam_world.copy()
        T[0] = np_inv(self.T_ee_cam)
        k = self.n_ee_markers
        p_ee = (np.einsum("kij,lj->kli", self.T_ee_marker[:, :3, :3], self._corners_local)
                + self.T_ee_marker[:, None, :3, 3]).reshape(-1, 3)
        return {"true_T_cam_world": T, "true_p_ee": p_ee, "true_T_ee_cam": self.T_ee_cam.copy(),
                "true_intrinsics": self.true_intrinsics.copy(), "board_corners_world": p_ee[CORNERS_PER_MARKER * k:]}

    def board_in_view(self, q=None, margin: float = 2.0) -> int:
        """How many board markers project entirely inside the hand camera's image (in front of it, ``margin`` px
        from the border) at joints q (default: the current ones): an analytic pre-check, no rendering."""
        if q is not None:
            keep = self.read_joints()
            self.command_joints(q)
            try:
                return self.board_in_view(margin=margin)
            finally:
                self.command_joints(keep)
        k = self.n_ee_markers
        p = self.marker_corners_world()[CORNERS_PER_MARKER * k:]
        uv, z = project_points(self.true_intrinsics[:1], self.true_T_cam_world[:1], p)
        W, H = self.cameras[0].width, self.cameras[0].height
        ok = (z[0] > 0.05) & np.isfinite(uv[0]).all(-1)
        ok &= (uv[0, :, 0] >= margin) & (uv[0, :, 0] <= W - 1 - margin)
        ok &= (uv[0, :, 1] >= margin) & (uv[0, :, 1] <= H - 1 - margin)
        return int(ok.reshape(-1, CORNERS_PER_MARKER).all(1).sum())

    def board_detected(self, pixels: np.ndarray) -> int:
        """Board markers with all four corners detected by the hand camera in ``pixels`` (c, m, 2)."""
        seen = np.isfinite(pixels[0]).all(-1).reshape(-1, CORNERS_PER_MARKER).all(1)
        return int(seen[self.n_ee_markers:].sum())


def make_wrist_cell(env: str = "xarm6", **kw) -> WristCameraCell:
    """``WristCameraCell(env, **kw)``."""
    return WristCameraCell(env, **kw)


# ---------------------------------------------------------------------------------------------------
# collection


class _BoardPrecheck:
    """The ``Cell`` interface of a wrist cell whose ``observe`` skips the render (all NaN) when fewer than
    ``MIN_BOARD_MARKERS`` board markers project into the hand camera: such draws are redrawn anyway."""

    def __init__(self, cell: WristCameraCell):
        self.cell = cell
        self.n_joints = cell.n_joints
        self.joint_limits = cell.joint_limits

    def command_joints(self, q) -> None:
        self.cell.command_joints(q)

    def read_joints(self) -> np.ndarray:
        return self.cell.read_joints()

    def observe(self) -> np.ndarray:
        if self.cell.board_in_view() < MIN_BOARD_MARKERS:
            return np.full((self.cell.n_cameras, self.cell.n_features, 2), np.nan)
        return self.cell.observe()


def collect_wrist_dataset(cell: WristCameraCell, samples: int, *, seed: int = 0, spread=None, home=None,
                          images_dir: str | None = None, progress=None, floor_clearance: float = 0.02) -> dict:
    """Random joint actions around home -> the arrays of ``sim.pybullet.collection.collect_dataset`` for a wrist
    cell, plus its mounts and truth.

    A draw is kept when the hand camera detects >= ``MIN_BOARD_MARKERS`` board markers (draws whose board is not
    even in view analytically are not rendered), the flange's markers (if any) stay ``floor_clearance`` above the
    table and, with fixed cameras, some flange marker is seen by one of them. Keys added to those of
    ``collect_dataset``: ``camera_mount`` and ``feature_mount`` (0-d strings), ``true_T_world_ee`` (T, 4, 4),
    ``true_p_ee`` (m, 3), ``true_T_ee_cam`` (4, 4), ``board_corners_world`` (4 K_w, 3); ``true_T_cam_world``
    (c, 4, 4) is the parameter array of the mounts (T_cam_ee for the hand camera, see ``true_params``).
    """
    import os

    k = CORNERS_PER_MARKER * cell.n_ee_markers
    true_pixels, true_p, T_ee = [], [], []

    def accept(q, pix):
        if cell.board_detected(pix) < MIN_BOARD_MARKERS:
            return False
        if k and cell.marker_corners_world()[:k, 2].min() <= floor_clearance:
            return False
        return not (k and cell.n_cameras > 1 and not np.isfinite(pix[1:, :k]).all(-1).any())

    def on_sample(t, q, pix):
        true_pixels.append(cell.true_pixels())
        true_p.append(cell.marker_corners_world())
        T_ee.append(cell.T_world_ee())
        if images_dir is not None:
            save_sample_images(images_dir, t, cell.last_images, pix, true_pixels[-1])

    if images_dir is not None and not os.path.isdir(images_dir):
        os.makedirs(images_dir)
    got = collect(_BoardPrecheck(cell), samples, home=cell.home if home is None else home,
                  spread=cell.spread if spread is None else spread, seed=seed, accept=accept, on_sample=on_sample,
                  progress=progress, max_tries=400)
    truth = cell.true_params()
    return {
        **cell_arrays(cell, got.joints, got.pixels, got.actions, true_pixels, true_p, got.rejected),
        "true_T_cam_world": truth["true_T_cam_world"],
        "camera_mount": np.array(cell.camera_mount),
        "feature_mount": np.array(cell.feature_mount),
        "true_T_world_ee": np.stack(T_ee),
        "true_p_ee": truth["true_p_ee"],
        "true_T_ee_cam": truth["true_T_ee_cam"],
        "board_corners_world": truth["board_corners_world"],
    }
