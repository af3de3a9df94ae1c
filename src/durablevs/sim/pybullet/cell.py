"""PyBullet robot cells: rendered camera images, ArUco detection, and the true geometry behind them.

Index letters: n joints, K markers, m = 4K features, c cameras, T samples, H x W images, s super-sampling.

A cell is a robot arm (``ur5``, ``xarm6``, ``panda`` or any URDF) with K ArUco markers rigidly attached to
its end-effector link, watched by c pinhole cameras. It satisfies ``durablevs.hardware.interfaces.Cell``:
``command_joints(q)`` moves the arm (kinematically, instantly), ``read_joints()`` reads it back,
``observe()`` renders every camera with PyBullet's software renderer (``ER_TINY_RENDERER``, headless,
``p.DIRECT``) and runs the shared detector (``durablevs.vision.markers.detect_markers``) -> (c, m, 2) pixels, NaN
where a corner was not found.

For evaluation the cell also exposes the *true* geometry: ``marker_corners_world()`` (m, 3) from the link
state, ``true_intrinsics`` (c, 4) ``[fx, fy, cx, cy]`` and ``true_T_cam_world`` (c, 4, 4) (OpenCV camera
frame: x right, y down, z forward), and ``true_pixels()``, the analytic projection of the true corners.
``nominal_intrinsics`` (made by :func:`datasheet_intrinsics`) are what a data sheet would give: focal lengths
and principal point a few percent /
pixels off (seeded), the values a dataset stores under ``intrinsics``.

Pixel convention of the renderer (measured, see ``tinyrenderer_pixel_offset``): TinyRenderer samples the
pixel in column i, row j at window coordinates (x, y_from_top) = (i, j + 1) of the OpenGL projection, not
at the pixel centre (i + 1/2, j + 1/2). Its images are therefore shifted by (+1/2, -1/2) px against the
usual OpenGL -> OpenCV conversion. The true camera built here accounts for that (and for the super-sampling
that anti-aliases the images), so analytic projections and detections agree without bias.

PyBullet is an optional dependency (``pip install durablevs[sim]``); it is imported only when a cell is made.
Clients and camera conventions: ``sim.pybullet.client``; robots and marker layouts: ``sim.pybullet.robots``;
dataset collection: ``sim.pybullet.collection``.

Why this module is long: one cell owns its scene, its renderer (full frame, super-sampled marker windows,
the lens warp) and the ground truth behind every image; the pieces share the camera state and are
tested together.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T
from durablevs.sim.pybullet.client import (
    CameraSpec,
    PyBulletClient,
    R_to_quat_xyzw,
    import_pybullet,
    intrinsics_from_projection,
    movable_chain,
    project_points,
    projection_from_intrinsics,
    quat_xyzw_to_R,
    view_matrix,
)
from durablevs.sim.pybullet.robots import URDFRobotSpec, cube_axes, cube_layout, marker_corners_local, robot_specs
from durablevs.vision.markers import (
    CORNERS_PER_MARKER,
    DEFAULT_DICTIONARY,
    detect_markers,
    dictionary_bits,
    dictionary_size,
    make_detector,
    marker_image,
)

# ---------------------------------------------------------------------------------------------------
# the cell


@dataclass
class _Render:
    images: np.ndarray  # (c, H, W, 3) uint8 RGB
    segmentation: list  # per camera (object ids (h, w) int32, window x0, y0, super-sampling s)
    q: np.ndarray  # (n,) joints at which it was rendered




class PyBulletCell(PyBulletClient):
    """A simulated robot cell. See the module docstring; all arrays are float64.

    Parameters
    ----------
    env: "ur5", "xarm6" or "panda" (ignored when ``urdf`` is given).
    urdf, ee_link: any fixed-base URDF and the link that carries the markers; the robot's joints are the
        movable joints on the chain from the base to that link (others, e.g. gripper fingers, stay put).
    home: (n,) joints the data collection moves around; default per robot.
    n_cameras, cameras: number of default cameras (placed around the end effector's home position, looking
        at it) or an explicit list of ``CameraSpec``.
    n_markers, marker_ids, marker_size, layout: K markers of ``dictionary`` (ids 0..K-1 by default), black
        square side in metres, and their poses T_ee_marker (K, 4, 4) (default: faces of a cube, ``cube_layout``).
    nominal_focal_error, nominal_pp_error: how far the nominal ("factory") intrinsics are from the true ones:
        focal lengths scaled by 1 +- e, principal point moved by e px in a random direction (seeded).
    supersample: render the window around the markers at s times the resolution and average s x s blocks
        (anti-aliasing; see ``render``).
    max_facing_deg, min_side_px: when a marker counts as "in view" (``visibility``): angle between its
        outward normal and the ray to the camera, and shortest projected side.
    floor: draw a grey floor at z = 0 (off by default: TinyRenderer shades every floor pixel, 3x slower).
    distortion: OpenCV lens distortion of the cameras, (5,) / (8,) for all or (c, 5) / (c, 8) per camera
        (k1, k2, p1, p2, k3[, k4, k5, k6]); None: pinholes. A distorted camera renders a pinhole image larger
        than its frame (the undistorted field of view, at s times the resolution, Gaussian-smoothed by s / 2)
        and every output pixel is looked up through the exact model with ``cv2.remap`` (bilinear; the
        segmentation nearest): its images are what a real lens gives, ``true_pixels`` are
        ``cv2.projectPoints`` with the same coefficients.
    background, ambient: RGB of the empty background; ambient share of the light (the rest is diffuse).
    """

    def __init__(self, env: str = "ur5", *, urdf: str | None = None, ee_link: str | None = None, home=None,
                 n_cameras: int = 2, cameras: Sequence[CameraSpec] | None = None, image_size=(640, 480),
                 fov_deg: float = 45.0, camera_distance: float = 0.75, n_markers: int = 3,
                 marker_ids: Sequence[int] | None = None, marker_size: float = 0.05, layout=None,
                 dictionary: str = DEFAULT_DICTIONARY, nominal_focal_error: float = 0.02,
                 nominal_pp_error: float = 3.0, seed: int = 0, supersample: int = 2,
                 max_facing_deg: float = 70.0, min_side_px: float = 8.0, floor: bool = False,
                 background=(110, 110, 110), ambient: float = 0.7, distortion=None):
        p, pybullet_data = import_pybullet()
        self._p = p
        specs = robot_specs()
        if urdf is None:
            if env not in specs:
                raise DVSError(f"unknown env '{env}'; expected one of {', '.join(specs)} "
                               "or urdf=FILE with ee_link=LINK")
            spec = specs[env]
            if ee_link is not None:
                spec = URDFRobotSpec(spec.urdf, ee_link, spec.home, spec.mount_offset, spec.spread, spec.description)
        else:
            if not ee_link:
                raise DVSError("a user URDF needs ee_link=LINK (the link that carries the markers)")
            if not os.path.isfile(urdf):
                raise DVSError(f"{urdf}: no such URDF file")
            spec = URDFRobotSpec(os.path.abspath(urdf), ee_link, None, 0.07, 0.3, os.path.basename(urdf))
            env = "urdf"
        self.env = env
        self.spec = spec
        self.supersample = int(supersample)
        if self.supersample < 1:
            raise DVSError(f"supersample must be >= 1, found {supersample}")
        self.max_facing_deg = float(max_facing_deg)
        self.background = np.asarray(background, dtype=np.uint8).reshape(3)
        self.ambient = float(np.clip(ambient, 0.0, 1.0))
        self.min_side_px = float(min_side_px)

        self._cid = p.connect(p.DIRECT)
        try:
            self._distortion_arg = distortion
            self._build(p, pybullet_data, spec, home, n_cameras, cameras, image_size, fov_deg, camera_distance,
                        n_markers, marker_ids, marker_size, layout, dictionary, nominal_focal_error,
                        nominal_pp_error, seed, floor)
        except BaseException:
            self.close()
            raise

    # ----------------------------------------------------------------- construction
    def _build(self, p, pybullet_data, spec, home, n_cameras, cameras, image_size, fov_deg, camera_distance,
               n_markers, marker_ids, marker_size, layout, dictionary, focal_err, pp_err, seed, floor):
        cid = self._cid
        path = spec.urdf if os.path.isabs(spec.urdf) else os.path.join(pybullet_data.getDataPath(), spec.urdf)
        try:
            self._robot = p.loadURDF(path, useFixedBase=True, physicsClientId=cid)
        except p.error:
            raise DVSError(f"{path}: PyBullet could not load this URDF") from None
        self._joints, self._ee = movable_chain(p, self._robot, self._cid, spec.ee_link)
        n = len(self._joints)
        lim = []
        for j in self._joints:
            info = p.getJointInfo(self._robot, j, physicsClientId=cid)
            lo, hi = float(info[8]), float(info[9])
            if hi < lo:  # continuous joint: PyBullet reports (0, -1)
                lo, hi = -np.pi, np.pi
            lim.append((lo, hi))
        self.joint_limits = np.array(lim).reshape(n, 2)
        if home is None:
            home = spec.home if spec.home is not None else np.zeros(n)
        home = np.asarray(home, dtype=np.float64).reshape(-1)
        if home.shape != (n,):
            raise DVSError(f"home must have shape ({n},) for this robot, found {home.shape}")
        self.home = np.clip(home, self.joint_limits[:, 0], self.joint_limits[:, 1])
        spread = np.broadcast_to(np.asarray(spec.spread, dtype=np.float64), (n,)).copy()
        self.spread = spread
        # other movable joints (fingers) open and fixed
        for j in range(p.getNumJoints(self._robot, physicsClientId=cid)):
            info = p.getJointInfo(self._robot, j, physicsClientId=cid)
            if j not in self._joints and info[2] == p.JOINT_PRISMATIC:
                p.resetJointState(self._robot, j, float(info[9]), physicsClientId=cid)

        if floor:
            vs = p.createVisualShape(p.GEOM_BOX, halfExtents=[2.0, 2.0, 0.005], rgbaColor=[0.55, 0.55, 0.52, 1],
                                     physicsClientId=cid)
            p.createMultiBody(0, -1, vs, [0.0, 0.0, -0.005], physicsClientId=cid)

        # marker geometry
        if marker_ids is None:
            marker_ids = list(range(int(n_markers)))
        marker_ids = [int(i) for i in marker_ids]
        if len(marker_ids) < 1 or len(set(marker_ids)) != len(marker_ids):
            raise DVSError(f"marker ids must be distinct and at least one, found {marker_ids}")
        size = dictionary_size(dictionary)
        if min(marker_ids) < 0 or max(marker_ids) >= size:
            raise DVSError(f"marker ids must be in 0..{size - 1} for {dictionary}, found {marker_ids}")
        if not marker_size > 0:
            raise DVSError(f"marker size must be positive (metres), found {marker_size}")
        self.marker_ids = marker_ids
        self.dictionary = dictionary
        self.marker_size = float(marker_size)
        bits = dictionary_bits(dictionary) + 2  # data bits and the black frame
        white_bits = 2  # white margin, in bits: wide enough that corner refinement never snaps to its outline
        quad_half = self.marker_size / 2.0 * (bits + 2 * white_bits) / bits
        self._quad_half = quad_half
        cube_side = 2.0 * quad_half + 0.004
        self._corners_local = marker_corners_local(self.marker_size)
        self._detector = make_detector(dictionary)
        self._mount = None
        self._marker_bodies = []
        self.T_ee_marker = np.zeros((0, 4, 4))

        # cameras, looking at the mount at home
        self.command_joints(self.home)
        T_world_ee = self.T_world_ee()
        target = T_world_ee[:3, 3] + T_world_ee[:3, :3] @ np.array([0, 0, spec.mount_offset])
        if cameras is None:
            c = int(n_cameras)
            if not 1 <= c <= 16:
                raise DVSError(f"cameras must be between 1 and 16, found {n_cameras}")
            W, H = (int(x) for x in image_size)
            cameras = default_cameras(c, target, camera_distance, W, H, fov_deg)
        cameras = list(cameras)
        for cam in cameras:
            if cam.width < 16 or cam.height < 16:
                raise DVSError(f"image size must be at least 16x16 px, found {cam.width}x{cam.height}")
        self.cameras = cameras
        self._proj1 = []  # full frames are rendered at their resolution, marker windows at s times it
        Ks = []
        for cam in cameras:
            proj = projection_from_intrinsics(cam.intrinsics(), cam.width, cam.height, 1)
            self._proj1.append(proj)
            Ks.append(intrinsics_from_projection(proj, cam.width, cam.height, 1))  # == cam.intrinsics()
        self.true_intrinsics = np.stack(Ks)
        self.true_T_cam_world = np.stack([np.asarray(cam.T_cam_world, dtype=np.float64) for cam in cameras])
        self._view = [view_matrix(T) for T in self.true_T_cam_world]
        self.image_size = np.array([[cam.width, cam.height] for cam in cameras], dtype=np.float64)
        self.nominal_intrinsics = datasheet_intrinsics(self.true_intrinsics, focal_err, pp_err, seed)
        self.true_distortion = _distortion_table(self._distortion_arg, len(cameras))  # (c, 8)
        for i, cam in enumerate(cameras):
            check_lens_unfolded(self.true_intrinsics[i], self.true_distortion[i], cam.width, cam.height, i)
        # per distorted camera: (canvas projection, (Wc, Hc), map_x, map_y, blur sigma), made on first use
        self._warp: list[tuple | None] = [None] * len(cameras)

        # markers: by default on a cube whose middle face looks at the cameras (at home)
        use_cube = layout is None
        if use_cube:
            eyes = np.stack([np_inv(T)[:3, 3] for T in self.true_T_cam_world])
            to_cams = (eyes - target) / np.linalg.norm(eyes - target, axis=1, keepdims=True)
            front_ee = T_world_ee[:3, :3].T @ to_cams.mean(0)
            layout = cube_layout(len(marker_ids), cube_side, spec.mount_offset, front_ee)
        layout = np.asarray(layout, dtype=np.float64)
        if layout.shape != (len(marker_ids), 4, 4):
            raise DVSError(f"layout must have shape ({len(marker_ids)}, 4, 4) (T_ee_marker per marker), "
                           f"found {layout.shape}")
        self.T_ee_marker = layout
        if use_cube:
            self._mount = self._make_mount(p, cube_side, spec.mount_offset, cube_axes(front_ee))
        import cv2

        with tempfile.TemporaryDirectory(prefix="dvs-markers-") as tmp:
            for mid in marker_ids:
                img = marker_image(mid, bit_px=16, dictionary=dictionary, white_bits=white_bits)
                fn = os.path.join(tmp, f"marker{mid}.png")
                cv2.imwrite(fn, cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
                tex = p.loadTexture(fn, physicsClientId=cid)
                vs = p.createVisualShape(p.GEOM_MESH, physicsClientId=cid, **_quad_mesh(quad_half))
                body = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)
                p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=cid)
                self._marker_bodies.append(body)
        self.command_joints(self.home)
        self._last: _Render | None = None

    def _make_mount(self, p, cube_side: float, offset: float, R_ee_cube: np.ndarray) -> int:
        """The grey cube that carries the markers, on a stalk from the link origin (one body, posed like the link)."""
        stalk = max(offset - cube_side / 2.0, 1e-3)
        vs = p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX, p.GEOM_CYLINDER], halfExtents=[[cube_side / 2.0] * 3, [0, 0, 0]],
            radii=[0, 0.015], lengths=[0, stalk], visualFramePositions=[[0, 0, offset], [0, 0, stalk / 2.0]],
            visualFrameOrientations=[R_to_quat_xyzw(R_ee_cube), [0, 0, 0, 1]],
            rgbaColors=[[0.35, 0.35, 0.38, 1], [0.3, 0.3, 0.3, 1]], physicsClientId=self._cid)
        return p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=self._cid)

    # ----------------------------------------------------------------- the Robot interface
    @property
    def n_joints(self) -> int:
        return len(self._joints)

    @property
    def n_cameras(self) -> int:
        return len(self.cameras)

    @property
    def n_features(self) -> int:
        return CORNERS_PER_MARKER * len(self.marker_ids)

    def read_joints(self) -> np.ndarray:
        """(n,) joint positions read back from the simulator (perfect encoders)."""
        p = self._p
        return np.array([p.getJointState(self._robot, j, physicsClientId=self._cid)[0] for j in self._joints])

    def command_joints(self, q) -> None:
        """Move to joints q (n,) at once (kinematic: no dynamics, no collisions)."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self.n_joints,):
            raise DVSError(f"joints must have shape ({self.n_joints},), found {q.shape}")
        if not np.isfinite(q).all():
            raise DVSError("joints must be finite")
        p = self._p
        for j, x in zip(self._joints, q):
            p.resetJointState(self._robot, j, float(x), physicsClientId=self._cid)
        T_world_ee = self.T_world_ee()
        if self._mount is not None:
            p.resetBasePositionAndOrientation(self._mount, T_world_ee[:3, 3].tolist(),
                                              R_to_quat_xyzw(T_world_ee[:3, :3]),
                                              physicsClientId=self._cid)
        for body, T_ee_marker in zip(self._marker_bodies, self.T_ee_marker):
            T = T_world_ee @ T_ee_marker
            p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), R_to_quat_xyzw(T[:3, :3]),
                                              physicsClientId=self._cid)
        self._last = None

    # ----------------------------------------------------------------- the CameraRig interface
    def render(self) -> np.ndarray:
        """Render every camera at the current joints -> (c, H, W, 3) uint8 RGB (all cameras the same size).

        The whole frame is rendered once at its resolution; the window around the markers (their projected
        quads plus ``ROI_MARGIN_PX``) is rendered again at s times the resolution, averaged over s x s blocks
        and pasted in. The detector sees anti-aliased markers for a fraction of the cost of super-sampling the
        whole frame; pixels of both renders sit on the same grid (``projection_from_intrinsics``).
        """
        import cv2

        s = self.supersample
        quads = self._marker_quads_world()
        images, segs = [], []
        for i, cam in enumerate(self.cameras):
            W, H = cam.width, cam.height
            K4 = self.true_intrinsics[i]
            if self.true_distortion[i].any():
                rgb, seg = self._render_distorted(i)
                images.append(rgb)
                segs.append((seg, 0, 0, 1))
                continue
            rgb, seg = self._render_window(self._view[i], self._proj1[i], W, H)
            roi = None
            if s > 1:
                roi = _bounding_window(K4, self.true_T_cam_world[i], quads, W, H, ROI_MARGIN_PX)
            if roi is None:
                segs.append((seg, 0, 0, 1))
            else:
                x0, y0, x1, y1 = roi
                w, h = x1 - x0, y1 - y0
                proj = projection_from_intrinsics([K4[0], K4[1], K4[2] - x0, K4[3] - y0], w, h, s)
                hi, seg_hi = self._render_window(self._view[i], proj, w * s, h * s)
                rgb[y0:y1, x0:x1] = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA)
                segs.append((seg_hi, x0, y0, s))
            images.append(rgb)
        if len({im.shape for im in images}) != 1:
            images_arr = np.empty(len(images), dtype=object)
            images_arr[:] = images
        else:
            images_arr = np.stack(images)
        self._last = _Render(images_arr, segs, self.read_joints())
        return images_arr

    def _render_distorted(self, i: int):
        """Camera i through its lens: the pinhole canvas rendered once, then every output pixel looked up."""
        import cv2

        if self._warp[i] is None:
            self._warp[i] = _warp_maps(self.true_intrinsics[i], self.true_distortion[i], self.cameras[i].width,
                                       self.cameras[i].height, self.supersample)
        warp = self._warp[i]
        assert warp is not None
        proj, (Wc, Hc), mx, my, sigma = warp
        rgb, seg = self._render_window(self._view[i], proj, Wc, Hc)
        rgb = cv2.GaussianBlur(rgb, (0, 0), sigma) if sigma > 0 else rgb
        out = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=tuple(int(x) for x in self.background))
        seg_out = cv2.remap(seg.astype(np.float32), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=-1.0)
        return out, np.rint(seg_out).astype(np.int32)

    def project_true(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_world (k, 3) -> uv (c, k, 2) through the true cameras (their distortion: ``cv2.projectPoints``),
        depth (c, k)."""
        import cv2

        uv, z = project_points(self.true_intrinsics, self.true_T_cam_world, p_world)
        for i in range(len(self.cameras)):
            if self.true_distortion[i].any():
                T = self.true_T_cam_world[i]
                fx, fy, cx, cy = self.true_intrinsics[i]
                Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
                d = cv2.projectPoints(np.asarray(p_world, np.float64).reshape(-1, 3), cv2.Rodrigues(T[:3, :3])[0],
                                      T[:3, 3].copy(), Km, self.true_distortion[i])[0].reshape(-1, 2)
                uv[i] = np.where(np.isfinite(uv[i]), d, np.nan)
        return uv, z

    def _render_window(self, view, proj, W: int, H: int):
        """One TinyRenderer call -> (H, W, 3) uint8 RGB with the background painted, (H, W) int32 object ids."""
        p = self._p
        _, _, rgba, _, seg = p.getCameraImage(
            W, H, view, proj, lightDirection=[0.4, -0.3, 1.0], shadow=0, lightAmbientCoeff=self.ambient,
            lightDiffuseCoeff=1.0 - self.ambient, lightSpecularCoeff=0.0, renderer=p.ER_TINY_RENDERER,
            physicsClientId=self._cid)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[..., :3].copy()
        seg = np.asarray(seg, dtype=np.int32).reshape(H, W)
        # TinyRenderer clears to white, brighter than any lit surface, which no lab looks like: a white
        # background glued to a shaded white marker margin hides the black frame's outline from the detector
        rgb[seg < 0] = self.background
        return rgb, seg

    def _marker_quads_world(self) -> np.ndarray:
        """(4K, 3) world corners of the textured quads (black square plus white margin)."""
        h = self._quad_half
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        T = self.T_world_ee() @ self.T_ee_marker
        return (np.einsum("kij,lj->kli", T[:, :3, :3], local) + T[:, None, :3, 3]).reshape(-1, 3)

    def detect(self, images) -> np.ndarray:
        """(c, H, W, 3) images -> (c, m, 2) detected corner pixels, NaN where not found."""
        return np.stack([detect_markers(im, self.marker_ids, self._detector) for im in images])

    def observe(self) -> np.ndarray:
        """Render and detect: (c, m, 2) pixels, NaN where not found. The images stay in ``last_images``."""
        return self.detect(self.render())

    @property
    def last_images(self):
        return None if self._last is None else self._last.images

    # ----------------------------------------------------------------- true geometry
    def T_world_ee(self) -> np.ndarray:
        """(4, 4) pose of the end-effector link frame at the current joints (from PyBullet's link state)."""
        st = self._p.getLinkState(self._robot, self._ee, computeForwardKinematics=True, physicsClientId=self._cid)
        return np_T(quat_xyzw_to_R(st[5]), np.asarray(st[4], dtype=np.float64))

    def marker_corners_world(self, q=None) -> np.ndarray:
        """(m, 3) true world positions of the marker corners at joints q (n,) (default: the current joints)."""
        if q is not None:
            keep = self.read_joints()
            self.command_joints(q)
            try:
                return self.marker_corners_world()
            finally:
                self.command_joints(keep)
        T_world_marker = self.T_world_ee() @ self.T_ee_marker  # (K, 4, 4)
        p = np.einsum("kij,lj->kli", T_world_marker[:, :3, :3], self._corners_local) + T_world_marker[:, None, :3, 3]
        return p.reshape(-1, 3)

    def marker_normals_world(self) -> np.ndarray:
        """(K, 3) outward unit normals of the markers at the current joints."""
        return -(self.T_world_ee()[:3, :3] @ self.T_ee_marker[:, :3, 2].T).T

    def true_pixels(self, q=None, mask: bool = True) -> np.ndarray:
        """(c, m, 2) analytic projection of the true corners at joints q with the true cameras.

        With ``mask`` (default), NaN where the marker is not ``visibility()``-visible (needs a render at the
        current joints, made here if missing); without, every corner in front of the camera is projected.
        """
        if q is not None:
            keep = self.read_joints()
            self.command_joints(q)
            try:
                return self.true_pixels(mask=mask)
            finally:
                self.command_joints(keep)
        uv, z = self.project_true(self.marker_corners_world())
        uv[~(z > 0)] = np.nan
        if mask:
            vis = np.repeat(self.visibility(), CORNERS_PER_MARKER, axis=1)
            uv[~vis] = np.nan
        return uv

    def visibility(self) -> np.ndarray:
        """(c, K) bool: marker k is in view of camera i at the current joints, meaning all of

        * its four corners project inside the image (2 px margin) in front of the camera,
        * it faces the camera: angle between its outward normal and the ray to the camera < max_facing_deg,
        * its shortest projected side is >= min_side_px,
        * nothing hides it: >= 99% of the (super-sampled) pixels of the black square and half its white margin
          show the marker in the renderer's segmentation mask.
        """
        import cv2

        if self._last is None or not np.array_equal(self._last.q, self.read_joints()):
            self.render()
        p_world = self.marker_corners_world()
        uv, z = self.project_true(p_world)
        K = len(self.marker_ids)
        uvk = uv.reshape(len(self.cameras), K, 4, 2)
        normals = self.marker_normals_world()
        centres = p_world.reshape(K, 4, 3).mean(1)
        vis = np.zeros((len(self.cameras), K), dtype=bool)
        cos_max = np.cos(np.radians(self.max_facing_deg))
        bits = dictionary_bits(self.dictionary) + 2
        grow = 1.0 + 2.0 * 1.0 / bits  # black square plus one white bit on each side
        for i, cam in enumerate(self.cameras):
            eye = np_inv(self.true_T_cam_world[i])[:3, 3]
            for k in range(K):
                pts = uvk[i, k]
                if not (z.reshape(-1, K, 4)[i, k] > 0).all() or not np.isfinite(pts).all():
                    continue
                if (pts < 2).any() or (pts[:, 0] > cam.width - 3).any() or (pts[:, 1] > cam.height - 3).any():
                    continue
                ray = eye - centres[k]
                if normals[k] @ ray / np.linalg.norm(ray) < cos_max:
                    continue
                if np.linalg.norm(pts - np.roll(pts, 1, 0), axis=1).min() < self.min_side_px:
                    continue
                # occlusion test in the (super-sampled) segmentation:
                # hi-res pixel = s (uv - window origin) + (s - 1) / 2
                seg, x0, y0, ss = self._last.segmentation[i]
                c0 = pts.mean(0)
                poly = (ss * (c0 + grow * (pts - c0) - [x0, y0]) + (ss - 1) / 2.0) * 16.0
                mask = np.zeros_like(seg, dtype=np.uint8)
                cv2.fillConvexPoly(mask, np.rint(poly).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
                inside = mask.astype(bool)
                if inside.sum() == 0:
                    continue
                seen = (seg[inside] == self._marker_bodies[k]).mean()
                vis[i, k] = seen >= 0.99
        return vis

    # ----------------------------------------------------------------- housekeeping
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


ROI_MARGIN_PX = 8
"""Pixels around the markers' projected quads that are rendered super-sampled too."""


def _distortion_table(d, c: int) -> np.ndarray:
    """The ``distortion`` argument -> (c, 8) OpenCV coefficients (zeros: a pinhole)."""
    if d is None:
        return np.zeros((c, 8))
    a = np.asarray(d, dtype=np.float64)
    if a.ndim == 1:
        a = np.tile(a, (c, 1))
    if a.ndim != 2 or a.shape[0] != c or a.shape[1] not in (4, 5, 8) or not np.isfinite(a).all():
        raise DVSError(f"distortion must have shape (5,), (8,), ({c}, 5) or ({c}, 8), found {np.shape(d)}")
    return np.concatenate([a, np.zeros((c, 8 - a.shape[1]))], 1)


def radial_fold(dist8) -> tuple[float, float]:
    """Where the exact radial model r_d = r (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) of
    ``dist8`` (8,) first turns back: (r, r_d) in normalised units at its first maximum, (inf, inf) when it
    keeps rising up to r = 10 (84 deg off the axis, beyond any lens this cell renders)."""
    k1, k2, _, _, k3, k4, k5, k6 = (float(x) for x in np.asarray(dist8, dtype=np.float64).reshape(8))
    r = np.linspace(0.0, 10.0, 200001)
    r2 = r * r
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    rd = r * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / np.where(den > 0, den, np.nan)
    bad = ~(np.diff(rd) > 0)  # falling, or a pole of the rational denominator
    if not bad.any():
        return float("inf"), float("inf")
    j = int(np.argmax(bad))
    return float(r[j]), float(rd[j])


def check_lens_unfolded(K4, dist8, W: int, H: int, camera: int = 0) -> None:
    """Refuse (DVSError, one line with the numbers) a lens and focal length whose exact model folds back inside
    the W x H image: some image pixel would then be the image of two rays, and the warp of a render through
    the model would be wrong there. The test is on the radial part (the tangential terms this project uses,
    |p| <= 0.002, move the fold by far less than a pixel); ``_warp_maps`` also checks its inverse pixel by pixel."""
    d = np.asarray(dist8, dtype=np.float64).reshape(-1)
    if not d.any():
        return
    fx, fy, cx, cy = (float(x) for x in K4)
    xs = np.array([0.0, W - 1.0]) - cx
    ys = np.array([0.0, H - 1.0]) - cy
    r_img = float(np.sqrt(np.max(xs**2) / fx**2 + np.max(ys**2) / fy**2))  # the farthest image corner
    r_fold, rd_fold = radial_fold(np.concatenate([d, np.zeros(8 - d.size)]))
    if r_img >= rd_fold:
        f_min = float(np.sqrt(np.max(xs**2) + np.max(ys**2)) / rd_fold)
        coeffs = ",".join(f"{x:g}" for x in (d[:5] if not d[5:].any() else d))
        raise DVSError(f"camera {camera}: lens {coeffs} folds back at normalised radius {rd_fold:.3f} "
                       f"(r = {r_fold:.3f}), inside the {W}x{H} image, whose corner is at {r_img:.3f} with "
                       f"f = {fx:.0f} px; use f >= {f_min:.0f} px, a smaller image or a milder lens")


def _warp_maps(K4, dist8, W: int, H: int, s: int):
    """The pinhole canvas that covers a distorted W x H frame and the lookup of every output pixel in it.

    Each output pixel (u, v) is undistorted exactly (``cv2.undistortPoints``, iterated to 1e-12) to normalised
    (x, y); the canvas is the pinhole with focal lengths s fx, s fy whose pixel grid holds all of them (plus
    2 px), so output pixel (u, v) reads canvas pixel (s fx x + cx_c, s fy y + cy_c). Returns (the canvas's
    OpenGL projection, (Wc, Hc), map_x, map_y (H, W) float32, the Gaussian sigma that smooths the canvas to
    the output's resolution)."""
    import cv2

    fx, fy, cx, cy = (float(x) for x in K4)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xy = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), Km, dist8, None, None, None,
                             crit).reshape(H, W, 2)
    # the inverse must be exact everywhere (no second branch of a nearly folding lens): project it back
    back = cv2.projectPoints(np.concatenate([xy.reshape(-1, 2), np.ones((H * W, 1))], 1), np.zeros(3), np.zeros(3),
                             Km, np.asarray(dist8, dtype=np.float64))[0].reshape(H, W, 2)
    miss = float(np.abs(back - np.stack([u, v], -1)).max())
    if not miss < 1e-3:
        coeffs = ",".join(f"{x:g}" for x in np.asarray(dist8)[:5])
        raise DVSError(f"the lens {coeffs}... with f = {fx:.0f} px has no exact inverse over the {W}x{H} image "
                       f"(round trip off by {miss:.3g} px); use a longer focal length")
    sfx, sfy = s * fx, s * fy
    x0, x1 = float(xy[..., 0].min()), float(xy[..., 0].max())
    y0, y1 = float(xy[..., 1].min()), float(xy[..., 1].max())
    cxc, cyc = -sfx * x0 + 2.0, -sfy * y0 + 2.0
    Wc, Hc = int(np.ceil(sfx * (x1 - x0))) + 5, int(np.ceil(sfy * (y1 - y0))) + 5
    Kc = [sfx, sfy, cxc, cyc]
    proj = projection_from_intrinsics(Kc, Wc, Hc, 1)
    mx = (sfx * xy[..., 0] + cxc).astype(np.float32)
    my = (sfy * xy[..., 1] + cyc).astype(np.float32)
    return proj, (Wc, Hc), mx, my, 0.5 * s if s > 1 else 0.0


def _bounding_window(K4, T_cam_world, p_world, W: int, H: int, margin: int):
    """Integer pixel window (x0, y0, x1, y1), x1/y1 exclusive, around the projections of p_world (k, 3),
    grown by ``margin`` and clipped to the W x H image; None if no point is in front and inside."""
    uv, z = project_points(np.asarray(K4)[None], np.asarray(T_cam_world)[None], p_world)
    uv = uv[0][z[0] > 1e-6]
    if len(uv) == 0:
        return None
    x0 = max(int(np.floor(uv[:, 0].min())) - margin, 0)
    y0 = max(int(np.floor(uv[:, 1].min())) - margin, 0)
    x1 = min(int(np.ceil(uv[:, 0].max())) + margin + 1, W)
    y1 = min(int(np.ceil(uv[:, 1].max())) + margin + 1, H)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return x0, y0, x1, y1


def _quad_mesh(half: float) -> dict:
    """A textured square of side 2 half in its z = 0 plane, facing -z, as createVisualShape mesh arguments.

    Texture coordinates: image column -> u, image row -> 1 - v (PyBullet's v = 0 is the image's bottom row,
    measured); the image's top-left corner sits at (-half, -half), i.e. x right, y down as in the marker frame.
    """
    N = 4  # a small grid rather than 2 triangles: keeps texture interpolation well-behaved at grazing angles
    g = np.linspace(-half, half, N + 1)
    verts, uvs = [], []
    for i in range(N + 1):  # rows, top (y = -half) to bottom
        for j in range(N + 1):
            verts.append([g[j], g[i], 0.0])
            uvs.append([j / N, 1.0 - i / N])
    idx = []
    for i in range(N):
        for j in range(N):
            a = i * (N + 1) + j
            b, c, d = a + 1, a + N + 1, a + N + 2
            # counter-clockwise seen from -z (the front): (a, b, c) goes x+ then y+, whose cross product is +z,
            # so list (a, c, b) to make the front face point at -z
            idx += [a, c, b, b, c, d]
    return dict(vertices=verts, indices=idx, uvs=uvs, normals=[[0.0, 0.0, -1.0]] * len(verts))


def default_cameras(c: int, target, distance: float = 1.0, width: int = 640, height: int = 480, fov_deg: float = 45.0,
                    elevation_deg: float = 25.0) -> list:
    """c cameras on an arc in front of the robot (seen from its base), ``distance`` from ``target``, looking at it.

    The arc's centre is the horizontal direction from the base (world origin) to the target; the cameras are
    spread over +-40 deg (c = 2), wider for more cameras, at ``elevation_deg`` above the target.
    """
    target = np.asarray(target, dtype=np.float64)
    az0 = np.arctan2(target[1], target[0]) if np.hypot(target[0], target[1]) > 1e-3 else 0.0
    half = np.radians(min(40.0 + 15.0 * max(c - 2, 0), 150.0))
    az = az0 + (np.linspace(-half, half, c) if c > 1 else np.array([np.radians(20.0)]))
    el = np.radians(elevation_deg)
    out = []
    for a in az:
        eye = target + distance * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        out.append(CameraSpec.looking_at(eye, target, width=width, height=height, fov_deg=fov_deg))
    return out


def datasheet_intrinsics(K4: np.ndarray, focal_error: float = 0.02, pp_error: float = 3.0, seed: int = 0) -> np.ndarray:
    """Factory intrinsics (c, 4): true focal lengths scaled by (1 +- focal_error) (one random sign per camera,
    the same for fx and fy) and the principal point moved by ``pp_error`` px in a random direction."""
    rng = np.random.default_rng([int(seed), 7919])
    K4 = np.asarray(K4, dtype=np.float64)
    out = K4.copy()
    sign = rng.choice([-1.0, 1.0], size=len(K4))
    ang = rng.uniform(0, 2 * np.pi, size=len(K4))
    out[:, 0] *= 1.0 + sign * focal_error
    out[:, 1] *= 1.0 + sign * focal_error
    out[:, 2] += pp_error * np.cos(ang)
    out[:, 3] += pp_error * np.sin(ang)
    return out


def make_pybullet_cell(env: str = "ur5", **kw) -> PyBulletCell:
    """``PyBulletCell(env, **kw)``."""
    return PyBulletCell(env, **kw)


