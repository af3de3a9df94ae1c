"""Eye-in-hand and mixed cells for the zoo: a camera on the flange looking at a marker board fixed in the world.

Like ``sim/zoo.py`` these cells are generated WITHOUT the model being fitted: the arm is zoo's numpy
standard-DH chain (``chain_fk``), the pixels come from ``cv2.projectPoints``; this module imports numpy, scipy,
cv2, ``durablevs.sim.zoo`` (its public helpers), ``durablevs.io.dataset`` and ``durablevs.core.errors`` only
(tests/sim/test_zoo_hand.py checks it).

Index letters: T samples, n joints, c cameras, m features (ordered by marker id, then corner; 4 per marker).

Rigs (``rig=``):

* ``hand``: one hand camera ``H`` rigidly on the flange (T_ee_cam: 3-10 cm from the flange, optical axis within
  ~20 deg of the tool axis, random roll) and a board of 4-8 square markers (3-6 cm, on a ~25 x 25 cm plane)
  fixed in the world, 0.3-0.7 m in front of the camera at the arm's home configuration.
  ``camera_mount = "H"``, ``feature_mount = "W" * m``.
* ``mixed``: the same, plus one camera fixed in the world 0.6-2 m from the flange, looking at markers on the
  flange (zoo's ``marker_mount``). The flange (E) markers come first, then the board (W) markers; the hand
  camera is camera 0, the fixed camera camera 1. ``camera_mount = "HW"``, ``feature_mount = "E" * k + "W" * l``.
  The fixed camera sees the board where the board is in its view (constant pixels: valid data).

The flange frame is the DH chain's last frame (as in the zoo), so it is the model's end-effector frame. The world
frame is the robot base (``T_world_base`` = identity): the gauge a hand-camera model is learned in.

Visibility (per marker, all four corners): in front of the camera by more than ``min_depth`` (0.2 m: a hand
camera does not focus on its own flange), inside the image, and the marker's normal within ``max_view_angle``
(75 deg) of the ray to the camera. Joint samples keep the board in front of the hand camera 0.25-0.9 m away with
>= 2 board markers fully seen (mixed: and >= 1 flange marker seen by the fixed camera). To see the board from
many directions (hand-eye calibration needs rotations about different axes), half of the samples are drawn
around viewpoints on a cone of up to ``view_cone`` degrees about the board normal (a quarter of them aimed
8-18 cm off the board centre: the board at the edge of the image), reached by a damped least-squares IK on the
zoo chain from near home, then perturbed; the other half are plain draws around home (half the zoo's joint
spread).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset
from durablevs.sim.zoo import IMAGE_SIZES, LAYOUTS, ArmSpec, chain_fk, look_at_camera, make_arm, marker_mount

PI = np.pi
RIGS = ("hand", "mixed")
# the generator's ranges (metres, degrees, pixels), recorded by experiments/zoo_hand_stats.py
CAMERA_OFFSET = (0.03, 0.10)  # hand camera centre from the flange origin
CAMERA_TILT = 20.0  # max angle between the optical axis and the tool axis
HAND_FOCAL = (500.0, 1000.0)
BOARD_MARKERS = (4, 8)
MARKER_SIZE = (0.03, 0.06)
BOARD_SIDE = 0.25
HOME_DISTANCE = (0.3, 0.7)  # board centre from the hand camera at home
FIXED_DISTANCE = (0.6, 2.0)  # fixed camera from the flange markers
EDGE_SHIFT = (0.08, 0.18)  # aim offset of the edge views from the board centre


# ---------------------------------------------------------------------------------------------------
# small geometry helpers


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    out = np.zeros_like(T)
    out[..., :3, :3] = np.swapaxes(R, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def sphere_directions(k: int = 400) -> np.ndarray:
    """(k, 3) roughly uniform unit vectors (a Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    zc = 1 - 2 * i / k
    r = np.sqrt(1 - zc**2)
    phi = PI * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), zc], 1)


def hand_camera_mount(rng, offset=CAMERA_OFFSET, max_tilt: float = CAMERA_TILT) -> np.ndarray:
    """T_ee_cam (4, 4): the camera centre 3-10 cm from the flange origin (mostly forward along the tool axis,
    some sideways), optical axis within ``max_tilt`` deg of the tool axis (flange z), random roll."""
    r = rng.uniform(*offset)
    side = rng.uniform(0.2, 0.8)  # share of the offset that is sideways
    phi = rng.uniform(0, 2 * PI)
    t = r * np.array([side * np.cos(phi), side * np.sin(phi), np.sqrt(1 - side**2)])
    tilt = np.radians(rng.uniform(0, max_tilt))
    axis_phi = rng.uniform(0, 2 * PI)
    R_tilt = Rotation.from_rotvec(tilt * np.array([np.cos(axis_phi), np.sin(axis_phi), 0.0]))
    R_ee_cam = (R_tilt * Rotation.from_rotvec([0, 0, rng.uniform(-PI, PI)])).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_ee_cam, t
    return T


def board_markers(markers: int, size: float, rng, board: float = BOARD_SIDE, tilt: float = 0.0):
    """``markers`` square markers of side ``size`` placed without overlap on a ``board`` x ``board`` plane (its
    frame: z = the board normal, towards the viewer): corners p_board (4 K, 3) in ArUco order (top-left,
    top-right, bottom-right, bottom-left seen from the front) and normals (K, 3). ``tilt`` > 0 tilts each marker
    out of the plane by up to ``tilt`` degrees about its centre."""
    h = size / 2
    for _ in range(50):
        centres: list[np.ndarray] = []
        for _ in range(4000):
            c = rng.uniform(-board / 2 + h, board / 2 - h, 2)
            if all(np.abs(c - o).max() > size + 0.004 for o in centres):
                centres.append(c)
                if len(centres) == markers:
                    break
        if len(centres) == markers:
            break
        h *= 0.95
        size = 2 * h
    else:  # pragma: no cover - a 25 cm board holds 8 markers of 6 cm
        raise DVSError(f"markers: could not place {markers} markers of {size:.3f} m on the board")
    corners, normals = [], []
    for c in centres:
        R = np.eye(3)
        if tilt > 0:
            R = Rotation.from_rotvec(np.r_[rng.normal(0, 1, 2), 0.0] / np.sqrt(2) * np.radians(rng.uniform(0, tilt)))
            R = R.as_matrix()
        ctr = np.r_[c, 0.0]
        right, up, nrm = R[:, 0], R[:, 1], R[:, 2]
        for su, sv in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
            corners.append(ctr + su * h * right + sv * h * up)
        normals.append(nrm)
    return np.array(corners), np.array(normals), size


# ---------------------------------------------------------------------------------------------------
# the cell


@dataclass
class HandCell:
    """A generated eye-in-hand (``H``) or mixed (``HW``) cell and its true parameters.

    Camera 0 is the hand camera (``T_ee_cam``); cameras 1.. are fixed (``T_cam_world[1:]``; ``T_cam_world[0]``
    is unused and holds the hand camera's pose at home). Features: ``p_flange`` (k, 3) flange markers first
    (mixed only), then ``p_world`` (l, 3) board corners in the world frame."""

    arm: ArmSpec
    T_world_base: np.ndarray  # (4, 4)
    T_ee_cam: np.ndarray  # (4, 4) the hand camera's pose in the flange frame
    p_world: np.ndarray  # (l, 3) board corners, world frame
    normals_world: np.ndarray  # (l / 4, 3)
    p_flange: np.ndarray  # (k, 3) flange marker corners (k = 0 for rig "hand")
    normals_flange: np.ndarray  # (k / 4, 3)
    K_true: np.ndarray  # (c, 4) [fx, fy, cx, cy]
    intrinsics: np.ndarray  # (c, 4) nominal values, ~2 % off
    T_cam_world: np.ndarray  # (c, 4, 4) fixed cameras' poses (row 0: the hand camera at home, for reference)
    image_size: np.ndarray  # (c, 2) [width, height]
    rig: str = "hand"
    max_view_angle: float = 75.0
    min_depth: float = 0.2
    board_distance: tuple = (0.25, 0.9)
    min_board_markers: int = 2
    min_flange_markers: int = 1
    view_cone: float = 45.0
    edge_share: float = 0.25
    info: dict = field(default_factory=dict)

    # -- sizes and mounts
    @property
    def name(self) -> str:
        return self.arm.name

    @property
    def n(self) -> int:
        return self.arm.n

    @property
    def c(self) -> int:
        return self.K_true.shape[0]

    @property
    def k(self) -> int:
        """Number of flange (E) features."""
        return self.p_flange.shape[0]

    @property
    def m(self) -> int:
        return self.p_flange.shape[0] + self.p_world.shape[0]

    @property
    def joint_types(self) -> str:
        return self.arm.types

    @property
    def camera_mount(self) -> str:
        return "H" + "W" * (self.c - 1)

    @property
    def feature_mount(self) -> str:
        return "E" * self.k + "W" * self.p_world.shape[0]

    @property
    def T_cam_ee(self) -> np.ndarray:
        """(4, 4) maps flange-frame points into the hand camera."""
        return inv_T(self.T_ee_cam)

    @property
    def board_centre(self) -> np.ndarray:
        """(3,) the centroid of the board corners, world frame."""
        return self.p_world.mean(0)

    @property
    def board_normal(self) -> np.ndarray:
        """(3,) the mean marker normal of the board, world frame."""
        nrm = self.normals_world.mean(0)
        return nrm / np.linalg.norm(nrm)

    # -- kinematics and cameras
    def _q(self, q) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, np.float64))
        if q.ndim != 2 or q.shape[1] != self.n:
            raise DVSError(f"q must have shape (T, {self.n}), found {q.shape}")
        return q

    def T_world_ee(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> T_world_ee (T, 4, 4) (zoo's chain; flange = the last DH frame)."""
        return self.T_world_base @ chain_fk(self.arm.dh, self.arm.types, self._q(q))

    def camera_poses(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> T_cam_world (T, c, 4, 4) per sample: the hand camera moves, fixed ones stay."""
        T_world_ee = self.T_world_ee(q)
        out = np.tile(self.T_cam_world[None], (T_world_ee.shape[0], 1, 1, 1))
        out[:, 0] = self.T_cam_ee @ inv_T(T_world_ee)
        return out

    def features_world(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> every feature in the world (T, m, 3) (flange markers move, the board stays)."""
        T_world_ee = self.T_world_ee(q)
        pe = np.einsum("tij,mj->tmi", T_world_ee[:, :3, :3], self.p_flange) + T_world_ee[:, None, :3, 3]
        pw = np.broadcast_to(self.p_world, (T_world_ee.shape[0],) + self.p_world.shape)
        return np.concatenate([pe, pw], 1)

    def normals(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> marker normals (T, m / 4, 3) in the world."""
        T_world_ee = self.T_world_ee(q)
        ne = np.einsum("tij,kj->tki", T_world_ee[:, :3, :3], self.normals_flange)
        nw = np.broadcast_to(self.normals_world, (T_world_ee.shape[0],) + self.normals_world.shape)
        return np.concatenate([ne, nw], 1)

    def _cv_project(self, p_cam: np.ndarray, i: int) -> np.ndarray:
        """Camera-frame points (..., 3) -> camera i's pixels (..., 2) by ``cv2.projectPoints`` (no distortion)."""
        fx, fy, cx, cy = self.K_true[i]
        Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        uv = cv2.projectPoints(p_cam.reshape(-1, 3), np.zeros(3), np.zeros(3), Km, np.zeros(5))[0]
        return uv.reshape(p_cam.shape[:-1] + (2,))

    def project_all(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> pixels (T, c, m, 2) of every feature, seen or not (NaN only at or behind a camera)."""
        Tc = self.camera_poses(q)  # (T, c, 4, 4)
        p = self.features_world(q)
        p_cam = np.einsum("tcij,tmj->tcmi", Tc[..., :3, :3], p) + Tc[..., None, :3, 3]
        out = np.stack([self._cv_project(p_cam[:, i], i) for i in range(self.c)], 1)
        out[p_cam[..., 2] <= 1e-9] = np.nan
        return out

    def project(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> noise-free pixels (T, c, m, 2), NaN where a marker is not seen (see the module docstring)."""
        q = self._q(q)
        Tn, M4 = q.shape[0], self.m // 4
        Tc = self.camera_poses(q)
        p = self.features_world(q)
        p_cam = np.einsum("tcij,tmj->tcmi", Tc[..., :3, :3], p) + Tc[..., None, :3, 3]  # (T, c, m, 3)
        n_cam = np.einsum("tcij,tkj->tcki", Tc[..., :3, :3], self.normals(q))  # (T, c, K, 3)
        centres = p_cam.reshape(Tn, self.c, M4, 4, 3).mean(3)
        cos_max = np.cos(np.radians(self.max_view_angle))
        facing = -(centres * n_cam).sum(-1) > cos_max * np.linalg.norm(centres, axis=-1)
        out = np.full((Tn, self.c, self.m, 2), np.nan)
        for i in range(self.c):
            W, H = self.image_size[i]
            front = p_cam[:, i, :, 2] > self.min_depth
            uv = self._cv_project(np.where(front[..., None], p_cam[:, i], 1.0), i)
            ok = front & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
            seen = np.repeat(ok.reshape(Tn, M4, 4).all(-1) & facing[:, i], 4, axis=1)
            out[:, i][seen] = uv[seen]
        return out

    def visible(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> (T, c, m) bool."""
        return np.isfinite(self.project(q))[..., 0]

    def accepted(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> (T,) bool: the sampling rules (board in front of the hand camera, 0.25-0.9 m, >= 2 board
        markers fully seen; mixed: >= 1 flange marker seen by every fixed camera)."""
        q = self._q(q)
        T_cam_world = self.camera_poses(q)[:, 0]
        ctr = T_cam_world[:, :3, :3] @ self.board_centre + T_cam_world[:, :3, 3]
        dist = np.linalg.norm(ctr, axis=1)
        ok = (ctr[:, 2] > 0) & (dist >= self.board_distance[0]) & (dist <= self.board_distance[1])
        seen = self.visible(q)
        k4 = self.k // 4
        ok &= seen[:, 0, self.k:].reshape(q.shape[0], -1, 4).all(-1).sum(-1) >= self.min_board_markers
        if self.k:
            for i in range(1, self.c):
                ok &= seen[:, i, : self.k].reshape(q.shape[0], k4, 4).all(-1).sum(-1) >= self.min_flange_markers
        return ok

    # -- sampling
    def _random_draws(self, B: int, rng, scale: float = 0.5) -> np.ndarray:
        q = self.arm.home + rng.uniform(-1, 1, (B, self.n)) * self.arm.spread * scale
        return np.clip(q, self.arm.limits[:, 0], self.arm.limits[:, 1])

    def _viewpoint_draws(self, B: int, rng) -> np.ndarray:
        """B joint vectors near camera poses that look at the board from directions on a cone about its normal."""
        nrm = self.board_normal
        ref = np.array([1.0, 0, 0]) if abs(nrm[0]) < 0.9 else np.array([0, 1.0, 0])
        e1 = np.cross(nrm, ref)
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(nrm, e1)
        ang = np.radians(self.view_cone) * np.sqrt(rng.uniform(0, 1, B))
        phi = rng.uniform(0, 2 * PI, B)
        d = (np.cos(ang)[:, None] * nrm + np.sin(ang)[:, None] * (np.cos(phi)[:, None] * e1
                                                                  + np.sin(phi)[:, None] * e2))
        dist = rng.uniform(0.3, 0.75, B)
        aim = self.board_centre + rng.normal(0, 0.03, (B, 3))
        # hard cases: a share of the views aims 8-18 cm off the board centre, so the board sits at the image edge
        edge = rng.random(B) < self.edge_share
        psi = rng.uniform(0, 2 * PI, B)
        shift = rng.uniform(*EDGE_SHIFT, B)[:, None] * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
        aim[edge] += shift[edge]
        eye = aim + dist[:, None] * d
        axis = (aim - eye) / dist[:, None]
        q0 = self._random_draws(B, rng, 0.15)
        q = ik_look_at(self.arm, self.T_world_base, self.T_ee_cam, eye, axis, q0)
        q = q + rng.normal(0, 0.03, q.shape)
        return np.clip(q, self.arm.limits[:, 0], self.arm.limits[:, 1])

    def sample_joints(self, T: int, rng, viewpoint_share: float = 0.5) -> np.ndarray:
        """T joint vectors (T, n) that pass ``accepted``: a share ``viewpoint_share`` from the viewpoint cone
        (IK), the rest uniform around home (half the zoo's spread), in random order."""
        want_v = int(round(T * viewpoint_share))
        got_v: list[np.ndarray] = []
        got_r: list[np.ndarray] = []
        for it in range(200):
            if it == 20 and not got_v and not got_r:
                break  # nothing passes at all: give up early
            if len(got_v) < want_v:
                q = self._viewpoint_draws(64, rng)
                got_v.extend(q[self.accepted(q)])
            if len(got_r) < T - want_v:
                q = self._random_draws(max(4 * T, 64), rng)
                got_r.extend(q[self.accepted(q)])
            if len(got_v) >= want_v and len(got_r) >= T - want_v:
                out = np.array(got_v[:want_v] + got_r[: T - want_v]).reshape(T, self.n)
                return out[rng.permutation(T)]
        if len(got_v) + len(got_r) >= T:  # one kind is rare on this arm: fill with the other
            return np.array((got_v + got_r)[:T])[rng.permutation(T)]
        raise DVSError(f"robot {self.name!r}: could not find {T} joint samples where the hand camera sees the board")

    def dataset(self, T: int, seed: int, noise: float = 0.4) -> Dataset:
        """T samples: joints, noisy pixels (``noise`` px), image_size, nominal intrinsics, actions (joint deltas
        between consecutive samples), joint_types (when any joint is prismatic), the mounts; ``extra`` holds
        ``true_pixels`` (noise-free) and ``noise_sigma``."""
        rng = np.random.default_rng(seed)
        q = self.sample_joints(T, rng)
        true_px = self.project(q)
        px = true_px + rng.normal(0.0, noise, true_px.shape) if noise > 0 else true_px.copy()
        types = self.joint_types if "P" in self.joint_types else None
        extra = {"true_pixels": true_px, "noise_sigma": np.array(float(noise))}
        return Dataset(q, px, self.image_size.copy(), self.intrinsics.copy(), np.diff(q, axis=0), extra, types,
                       camera_mount=self.camera_mount, feature_mount=self.feature_mount)

    def target_views(self, K: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """K joint targets (K, n) from the sampling distribution and their noise-free pixels (K, c, m, 2)."""
        q = self.sample_joints(K, np.random.default_rng(7_000_000 + seed))
        return q, self.project(q)

    def true_arrays(self) -> dict:
        """The true parameters in the mount convention (../shared/design.md): ``p_ee`` rows are flange-frame for
        E features and world-frame for W features; ``T_cam_world`` row 0 is T_cam_ee (the hand camera), the others
        T_cam_world. Keys: T_world_base, dh, p_ee, K, T_cam_world, joint_types, camera_mount, feature_mount."""
        Tc = self.T_cam_world.copy()
        Tc[0] = self.T_cam_ee
        return {"T_world_base": self.T_world_base.copy(), "dh": self.arm.dh.copy(),
                "p_ee": np.concatenate([self.p_flange, self.p_world], 0), "K": self.K_true.copy(),
                "T_cam_world": Tc, "joint_types": self.joint_types, "camera_mount": self.camera_mount,
                "feature_mount": self.feature_mount}

    def view_directions(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> (T, 3) unit vectors from the board centre to the hand camera, in a board frame whose z is
        the board normal (x, y: the board's first marker's right / up)."""
        T_cam_world = self.camera_poses(q)[:, 0]
        eye = -np.einsum("tji,tj->ti", T_cam_world[:, :3, :3], T_cam_world[:, :3, 3])
        d = eye - self.board_centre
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        z = self.board_normal
        x = self.p_world[1] - self.p_world[0]
        x = x - (x @ z) * z
        x /= np.linalg.norm(x)
        return d @ np.stack([x, np.cross(z, x), z], 1)


def ik_look_at(arm: ArmSpec, T_world_base: np.ndarray, T_ee_cam: np.ndarray, eye: np.ndarray, axis: np.ndarray,
               q0: np.ndarray, iters: int = 25, reg: float = 0.02) -> np.ndarray:
    """Batched damped least squares on zoo's chain: joints (B, n) that bring the hand camera's centre to ``eye``
    (B, 3) with its optical axis along ``axis`` (B, 3), from ``q0`` (B, n), pulled weakly (``reg``) to q0 (which
    leaves the roll about the axis to the start). Not exact where the arm cannot reach: callers check the result."""
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    B, n = q0.shape
    h = 1e-6

    def resid(q):  # (B', n) -> (B', 6)
        T = T_world_base @ chain_fk(arm.dh, arm.types, q) @ T_ee_cam
        reps = (len(q) // B, 1)  # q stacks (n + 1) blocks of B rows
        return np.concatenate([T[:, :3, 3] - np.tile(eye, reps), 0.3 * (T[:, :3, 2] - np.tile(axis, reps))], 1)

    q = q0.copy()
    for _ in range(iters):
        stacked = np.concatenate([q[None]] + [(q + h * np.eye(n)[j])[None] for j in range(n)], 0)
        r_all = resid(stacked.reshape(-1, n)).reshape(n + 1, B, 6)
        r = r_all[0]
        J = np.moveaxis((r_all[1:] - r) / h, 0, -1)  # (B, 6, n)
        A = np.einsum("bki,bkj->bij", J, J) + (reg**2 + 1e-4) * np.eye(n)
        g = np.einsum("bki,bk->bi", J, r) + reg**2 * (q - q0)
        step = np.linalg.solve(A, g[..., None])[..., 0]
        step *= np.minimum(1.0, 0.3 / np.maximum(np.abs(step).max(1, keepdims=True), 1e-12))  # trust region
        q = np.clip(q - step, lo, hi)
    return q


def _intrinsics(wh, rng, focal, error):
    f = rng.uniform(*focal)
    K = np.array([f * rng.uniform(0.99, 1.01), f, wh[0] / 2 + rng.uniform(-0.02, 0.02) * wh[0],
                  wh[1] / 2 + rng.uniform(-0.02, 0.02) * wh[1]])
    Kn = K.copy()
    Kn[:2] *= 1 + rng.normal(0, error, 2)
    Kn[2:] += rng.normal(0, 0.01, 2) * np.asarray(wh)
    return K, Kn


def _place_fixed_camera(cell: HandCell, rng, distance, wh, focal):
    """A fixed camera looking at the flange markers from where many face it, over samples of the hand rig."""
    q = cell.sample_joints(60, rng)
    T_world_ee = cell.T_world_ee(q)
    k4 = cell.k // 4
    ctr = np.einsum("tij,kj->tki", T_world_ee[:, :3, :3], cell.p_flange.reshape(k4, 4, 3).mean(1))
    ctr = ctr + T_world_ee[:, None, :3, 3]
    nrm = np.einsum("tij,kj->tki", T_world_ee[:, :3, :3], cell.normals_flange)
    dirs = sphere_directions()
    centre = ctr.reshape(-1, 3).mean(0)
    radius = float(np.percentile(np.linalg.norm(ctr.reshape(-1, 3) - centre, axis=1), 95)) + 0.05
    score = (np.einsum("skj,dj->dsk", nrm, dirs) > np.cos(np.radians(50))).sum((1, 2))
    d = dirs[int(rng.choice(np.argsort(-score)[:30]))]
    dist = rng.uniform(*distance)
    half = 0.85 * min(wh) / 2
    K, Kn = _intrinsics(wh, rng, focal, cell.info.get("intrinsics_error", 0.02))
    f_fit = half * dist / radius
    if f_fit < focal[0]:
        dist = min(distance[1], focal[0] * radius / half)
        s = focal[0] / K[1]
    else:
        s = min(1.0, f_fit / K[1])
    K[:2] *= s
    Kn[:2] *= s
    T = look_at_camera(centre + dist * d, centre + rng.normal(0, 0.02 * dist, 3), rng.uniform(-0.4, 0.4))
    return K, Kn, T


def make_hand_cell(robot: str, seed: int = 0, rig: str = "hand", markers: int | None = None,
                   flange_markers: int = 3, layout: str = "fanned", image_size=None, focal=HAND_FOCAL,
                   distance=HOME_DISTANCE, fixed_distance=FIXED_DISTANCE, intrinsics_error: float = 0.02,
                   board_tilt: float = 0.0, marker_size: float | None = None, view_cone: float = 45.0,
                   edge_share: float = 0.25) -> HandCell:
    """An eye-in-hand (``rig="hand"``) or mixed (``rig="mixed"``) cell of zoo family ``robot`` (see the module
    docstring). Per seed: the arm (random families), the hand camera's mount, its intrinsics (focal in ``focal``
    px, one of IMAGE_SIZES unless ``image_size``, principal point within 2 % of the centre; nominal values
    ``intrinsics_error`` off), the board (``markers`` 4-8, random when None; side 3-6 cm unless
    ``marker_size``; ``board_tilt`` degrees out of plane per marker) ``distance`` m in front of the hand camera
    at home; mixed: ``flange_markers`` markers on zoo's ``marker_mount`` (``layout``) and one fixed camera
    ``fixed_distance`` m from them. Samples: ``view_cone`` and ``edge_share`` (see the module docstring). Cells whose
    joint samples are too rare are redrawn."""
    if rig not in RIGS:
        raise DVSError(f"rig {rig!r}: expected one of {', '.join(RIGS)}")
    if markers is not None and not 2 <= int(markers) <= 8:
        raise DVSError(f"markers must be in 2..8 (board markers; samples need 2 in view), found {markers}")
    if rig == "mixed" and not 1 <= int(flange_markers) <= 6:
        raise DVSError(f"flange_markers must be in 1..6, found {flange_markers}")
    if layout not in LAYOUTS:
        raise DVSError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    arm = make_arm(robot, seed)
    rng = np.random.default_rng(60_000 + seed)
    wh = np.asarray(image_size if image_size is not None else IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))], float)
    nb = int(markers) if markers is not None else int(rng.integers(BOARD_MARKERS[0], BOARD_MARKERS[1] + 1))
    size = float(marker_size) if marker_size is not None else rng.uniform(*MARKER_SIZE)
    best = None
    for attempt in range(20):
        T_ee_cam = hand_camera_mount(rng)
        K, Kn = _intrinsics(wh, rng, focal, intrinsics_error)
        p_board, n_board, size_b = board_markers(nb, size, rng, tilt=board_tilt)
        T_world_cam = chain_fk(arm.dh, arm.types, arm.home[None])[0] @ T_ee_cam
        # the board: its centre near the optical axis at home, facing the camera within 25 deg, random spin
        off = Rotation.from_rotvec(np.r_[rng.normal(0, 1, 2), 0] * np.radians(4)).as_matrix()
        axis = T_world_cam[:3, :3] @ off[:, 2]
        centre = T_world_cam[:3, 3] + rng.uniform(*distance) * axis
        t = np.radians(rng.uniform(0, 25))
        R_tilt = Rotation.from_rotvec(t * np.r_[np.cos(a := rng.uniform(0, 2 * PI)), np.sin(a), 0.0]).as_matrix()
        R_board = T_world_cam[:3, :3] @ Rotation.from_rotvec([PI, 0, 0]).as_matrix() @ R_tilt
        R_board = R_board @ Rotation.from_rotvec([0, 0, rng.uniform(-PI, PI)]).as_matrix()
        p_world = p_board @ R_board.T + centre
        n_world = n_board @ R_board.T
        cell = HandCell(arm, np.eye(4), T_ee_cam, p_world, n_world, np.zeros((0, 3)), np.zeros((0, 3)), K[None],
                        Kn[None], inv_T(T_world_cam)[None], wh[None].copy(), rig, view_cone=view_cone,
                        edge_share=edge_share,
                        info={"seed": seed, "rig": rig, "marker_size": size_b, "board_markers": nb,
                              "intrinsics_error": intrinsics_error})
        qs = cell._random_draws(200, np.random.default_rng(attempt))
        share = float(cell.accepted(qs).mean())
        if rig == "mixed":
            p_fl, n_fl = marker_mount(int(flange_markers), layout, rng.uniform(*MARKER_SIZE), rng)
            cell.p_flange, cell.normals_flange = p_fl, n_fl
            try:
                Kf, Knf, Tf = _place_fixed_camera(cell, rng, fixed_distance, wh, (500.0, 1300.0))
            except DVSError:
                continue
            cell.K_true = np.stack([K, Kf])
            cell.intrinsics = np.stack([Kn, Knf])
            cell.T_cam_world = np.stack([inv_T(T_world_cam), Tf])
            cell.image_size = np.tile(wh, (2, 1))
            share = float(cell.accepted(qs).mean())
        if best is None or share > best[0]:
            best = (share, cell)
        if share >= 0.1:
            break
    if best is None or best[0] == 0:
        raise DVSError(f"robot {robot!r}: no {rig} cell whose camera sees the board around home was found")
    return best[1]
