"""The robot zoo: synthetic cells generated WITHOUT the model being fitted (plain numpy DH chain, cv2 cameras).

``sim/synthetic.py`` renders its cells with ``DVSModel`` itself, so a bug shared by the model and the
generator cannot show there. This module imports numpy, scipy, cv2, ``durablevs.io.dataset`` and
``durablevs.core.errors`` only (tests/sim/test_zoo.py checks it): its own standard-DH chain, its own camera
placement and ``cv2.projectPoints`` for the pixels.

Index letters: T samples, n joints, K markers, m = 4 K features (ordered by marker id, then corner), c cameras.

Families (``robot=``):

* ``ur5``, ``xarm6``, ``iiwa7``: standard DH from the public datasheets (UR5: Universal Robots' DH page;
  xArm6: UFACTORY user manual kinematic table, with its +/-1.3849 rad offsets of joints 2 and 3;
  KUKA LBR iiwa 7 R800: 0.34 / 0.40 / 0.40 / 0.126 m along alternating +/-90 deg twists).
* ``randomN`` (N in 3..7; ``random6``, ``random7``): random DH rows, lengths 0.05-0.45 m, twists mostly
  from {0, +-pi/2}; arms whose flange barely moves or whose Jacobian is rank deficient at home are redrawn.
* ``planar``: 3-4 revolute joints with all axes parallel (alpha = 0): every feature moves in its own
  horizontal plane.
* ``scara``: R R P R (two parallel vertical revolute axes, a vertical prismatic quill, a wrist roll).
* ``gantry``: three prismatic axes (mutually orthogonal) then 1-3 revolute wrist joints.

Prismatic rows: d = d0 + q with q in metres; revolute rows: theta = theta0 + q.

Why this module is long: the generator must stay independent of the model (its own chain, camera
placement, visibility and lens checks), so it cannot share code with core; splitting it would scatter one
self-contained truth.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset

PI = np.pi
FIXED_FAMILIES = ("ur5", "xarm6", "iiwa7", "planar", "scara", "gantry")
FAMILIES = FIXED_FAMILIES + tuple(f"random{k}" for k in range(3, 8))
ALIASES = {"7dof": "iiwa7", "kuka": "iiwa7", "iiwa": "iiwa7", "random": "random6"}
IMAGE_SIZES = ((640, 480), (1280, 720), (1200, 800))
LAYOUTS = ("fanned", "cube")


# ---------------------------------------------------------------------------------------------------
# the kinematic chain


@dataclass(frozen=True)
class ArmSpec:
    """One arm: standard DH rows ``dh`` (n, 4) = [theta0, d0, a, alpha], ``types`` (n letters R/P),
    ``home`` (n,), sampling half-range ``spread`` (n,) (radians / metres) and ``limits`` (n, 2)."""

    name: str
    dh: np.ndarray
    types: str
    home: np.ndarray
    spread: np.ndarray
    limits: np.ndarray

    @property
    def n(self) -> int:
        return self.dh.shape[0]


def dh_link(theta, d, a, alpha) -> np.ndarray:
    """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha), broadcast: (...) -> (..., 4, 4)."""
    theta, d, a, alpha = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (theta, d, a, alpha)))
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    T = np.zeros(theta.shape + (4, 4))
    T[..., 0, 0], T[..., 0, 1], T[..., 0, 2], T[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    T[..., 1, 0], T[..., 1, 1], T[..., 1, 2], T[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    T[..., 2, 1], T[..., 2, 2], T[..., 2, 3] = sa, ca, d
    T[..., 3, 3] = 1.0
    return T


def chain_fk(dh: np.ndarray, types: str, q: np.ndarray) -> np.ndarray:
    """q (T, n) -> T_base_flange (T, 4, 4) for DH rows ``dh`` (n, 4); revolute: theta0 + q, prismatic: d0 + q."""
    q = np.atleast_2d(np.asarray(q, np.float64))
    prism = np.array([t == "P" for t in types])
    theta = dh[:, 0] + np.where(prism, 0.0, q)
    d = dh[:, 1] + np.where(prism, q, 0.0)
    links = dh_link(theta, d, dh[:, 2], dh[:, 3])  # (T, n, 4, 4)
    T = np.tile(np.eye(4), (q.shape[0], 1, 1))
    for i in range(dh.shape[0]):
        T = T @ links[:, i]
    return T


def _spec(name, dh, types, home, spread, lo, hi) -> ArmSpec:
    dh = np.asarray(dh, np.float64)
    n = dh.shape[0]
    return ArmSpec(name, dh, types, np.asarray(home, np.float64), np.asarray(spread, np.float64),
                   np.stack([np.broadcast_to(lo, n), np.broadcast_to(hi, n)], 1).astype(np.float64))


def _datasheet_arm(name: str) -> ArmSpec:
    if name == "ur5":
        dh = [[0, 0.089159, 0, PI / 2], [0, 0, -0.425, 0], [0, 0, -0.39225, 0],
              [0, 0.10915, 0, PI / 2], [0, 0.09465, 0, -PI / 2], [0, 0.0823, 0, 0]]
        return _spec(name, dh, "R" * 6, [0.3, -1.7, 1.7, -1.5, -PI / 2, 0.2],
                     [0.45, 0.3, 0.35, 0.5, 0.5, 0.8], -2 * PI, 2 * PI)
    if name == "xarm6":
        dh = [[0, 0.267, 0, -PI / 2], [-1.3849179, 0, 0.28948866, 0], [1.3849179, 0, 0.0775, -PI / 2],
              [0, 0.3425, 0, PI / 2], [0, 0, 0.076, -PI / 2], [0, 0.097, 0, 0]]
        return _spec(name, dh, "R" * 6, [0.1, -0.4, -0.5, 0.1, 0.9, 0.1],
                     [0.45, 0.3, 0.3, 0.5, 0.45, 0.8], [-2 * PI, -2.06, -3.92, -2 * PI, -1.69, -2 * PI],
                     [2 * PI, 2.09, 0.19, 2 * PI, PI, 2 * PI])
    if name == "iiwa7":
        dh = [[0, 0.34, 0, -PI / 2], [0, 0, 0, PI / 2], [0, 0.40, 0, PI / 2], [0, 0, 0, -PI / 2],
              [0, 0.40, 0, -PI / 2], [0, 0, 0, PI / 2], [0, 0.126, 0, 0]]
        lim = np.radians([170, 120, 170, 120, 170, 120, 175])
        return _spec(name, dh, "R" * 7, [0.1, 0.7, 0.1, -1.4, 0.1, 1.0, 0.1],
                     [0.4, 0.3, 0.4, 0.3, 0.5, 0.45, 0.8], -lim, lim)
    raise AssertionError(name)


def _planar_arm(rng) -> ArmSpec:
    n = int(rng.integers(3, 5))
    a = rng.uniform(0.2, 0.4, n)
    a[-1] = rng.uniform(0.08, 0.15)
    dh = np.stack([np.zeros(n), np.r_[rng.uniform(0.05, 0.3), np.zeros(n - 1)], a, np.zeros(n)], 1)
    home = np.r_[rng.uniform(-0.5, 0.5), rng.choice([-1, 1]) * rng.uniform(0.6, 1.2, n - 1)]
    return _spec("planar", dh, "R" * n, home, np.full(n, 0.5), -PI, PI)


def _scara_arm(rng) -> ArmSpec:
    a1, a2 = rng.uniform(0.25, 0.4), rng.uniform(0.2, 0.35)
    # alpha = pi on row 2: the quill (z2) and the wrist axis point down, parallel to z0 and z1
    dh = [[0, rng.uniform(0.3, 0.5), a1, 0], [0, 0, a2, PI], [0, 0.05, 0, 0], [0, rng.uniform(0.05, 0.1), 0, 0]]
    home = [rng.uniform(-0.4, 0.4), rng.choice([-1, 1]) * rng.uniform(0.8, 1.4), 0.10, 0.0]
    return _spec("scara", dh, "RRPR", home, [0.5, 0.5, 0.08, 1.0], [-2.6, -2.6, 0.0, -2 * PI],
                 [2.6, 2.6, 0.2, 2 * PI])


def _gantry_arm(rng) -> ArmSpec:
    w = int(rng.integers(1, 4))
    # z0 vertical, z1 = base y, z2 = base x: three orthogonal prismatic axes (tests check it)
    rows = [[0, 0.3, 0, -PI / 2], [-PI / 2, 0.3, 0, -PI / 2], [0, 0.2, 0, 0]]
    d_w, d_f = rng.uniform(0.05, 0.12), rng.uniform(0.05, 0.1)
    wrist = {1: [[0, d_w, 0, 0]], 2: [[0, d_w, 0, PI / 2], [0, d_f, 0, 0]],
             3: [[0, d_w, 0, PI / 2], [0, 0, 0, -PI / 2], [0, d_f, 0, 0]]}[w]
    dh = rows + wrist
    home = np.r_[[0.25, 0.25, 0.25], rng.uniform(-0.3, 0.3, w)]
    spread = np.r_[[0.15, 0.15, 0.1], np.full(w, 0.6)]
    return _spec("gantry", dh, "PPP" + "R" * w, home, spread, np.r_[[0.0] * 3, [-PI] * w],
                 np.r_[[0.5] * 3, [PI] * w])


def _random_arm(n: int, rng) -> ArmSpec:
    for _ in range(500):
        d = np.where(rng.random(n) < 0.5, rng.uniform(0.05, 0.45, n), 0.0)
        a = np.where(rng.random(n) < 0.5, rng.uniform(0.05, 0.45, n), 0.0)
        both0 = (d == 0) & (a == 0)
        d[both0] = rng.uniform(0.05, 0.45, int(both0.sum()))
        alpha = rng.choice([0.0, PI / 2, -PI / 2], n)
        odd = rng.random(n) < 0.15
        alpha[odd] = rng.uniform(-PI, PI, int(odd.sum()))
        dh = np.stack([rng.uniform(-PI, PI, n), d, a, alpha], 1)
        spec = _spec(f"random{n}", dh, "R" * n, rng.uniform(-1.0, 1.0, n), np.full(n, 0.4), -PI, PI)
        if _moves_enough(spec, rng):
            return spec
    raise DVSError(f"robot 'random{n}': no random arm with a moving flange was found")


def _moves_enough(spec: ArmSpec, rng) -> bool:
    """The flange moves > 5 cm (std over samples) and the 6 x n Jacobian at home has full rank min(n, 6)."""
    q = spec.home + rng.uniform(-1, 1, (40, spec.n)) * spec.spread
    p = chain_fk(spec.dh, spec.types, q)[:, :3, 3]
    if np.linalg.norm(p.std(0)) < 0.05:
        return False
    sv = np.linalg.svd(flange_jacobian(spec.dh, spec.types, spec.home), compute_uv=False)
    return bool(sv[min(spec.n, 6) - 1] > 0.03)


def flange_jacobian(dh: np.ndarray, types: str, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(6, n) central-difference Jacobian of [flange position, rotation vector] at one q (n,)."""
    q = np.asarray(q, np.float64)
    n = q.shape[0]
    J = np.zeros((6, n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = h
        Tp, Tm = chain_fk(dh, types, np.stack([q + dq, q - dq]))
        J[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        J[3:, i] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * h)
    return J


def make_arm(robot: str, seed: int = 0) -> ArmSpec:
    """The arm of family ``robot`` (see the module docstring); random families draw from ``seed``."""
    name = ALIASES.get(str(robot).lower(), str(robot).lower())
    rng = np.random.default_rng(50_000 + seed)
    if name in ("ur5", "xarm6", "iiwa7"):
        return _datasheet_arm(name)
    if name == "planar":
        return _planar_arm(rng)
    if name == "scara":
        return _scara_arm(rng)
    if name == "gantry":
        return _gantry_arm(rng)
    mt = re.fullmatch(r"random([3-7])", name)
    if mt:
        return _random_arm(int(mt.group(1)), rng)
    raise DVSError(f"robot {robot!r}: expected one of {', '.join(FAMILIES)} (or randomN, N in 3..7)")


# ---------------------------------------------------------------------------------------------------
# markers


def marker_mount(markers: int, layout: str, size: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Square markers on a mount at the flange: corners p_flange (4 K, 3) and normals (K, 3), flange frame.

    ``fanned``: centres on a ring around the tool axis (flange z), normals tilted outward and back towards
    the flange, so the markers are seen from the side and from behind the tool. ``cube``: the faces of a cube
    on a short stalk along the tool axis (bottom, then the four sides, then the top)."""
    if layout not in LAYOUTS:
        raise DVSError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
    if not 1 <= markers <= 6:
        raise DVSError(f"markers must be in 1..6, found {markers}")
    z = np.array([0.0, 0.0, 1.0])
    centres, normals, ups = [], [], []
    if layout == "fanned":
        radius, height, tilt = rng.uniform(0.04, 0.07), rng.uniform(0.02, 0.06), np.radians(rng.uniform(35, 60))
        phase = rng.uniform(0, 2 * PI)
        for k in range(markers):
            phi = phase + 2 * PI * k / markers
            radial = np.array([np.cos(phi), np.sin(phi), 0.0])
            tang = np.array([-np.sin(phi), np.cos(phi), 0.0])
            nrm = np.cos(tilt) * radial - np.sin(tilt) * z
            centres.append(radius * radial + height * z)
            normals.append(nrm)
            ups.append(np.cross(nrm, tang))
    else:
        half = max(size * 0.75, 0.03)
        centre = np.array([0.0, 0.0, rng.uniform(0.04, 0.08) + half])
        faces = [z, np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([-1.0, 0, 0]),
                 np.array([0, -1.0, 0]), -z]
        for nrm in faces[:markers]:
            up = z if abs(nrm[2]) < 0.5 else np.array([1.0, 0, 0])
            up = up - (up @ nrm) * nrm
            centres.append(centre + half * nrm)
            normals.append(nrm)
            ups.append(up / np.linalg.norm(up))
    h = size / 2
    corners = []
    for ctr, nrm, up in zip(centres, normals, ups):
        right = np.cross(up, nrm)
        # corner order as ArUco: top-left, top-right, bottom-right, bottom-left
        for su, sv in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
            corners.append(ctr + su * h * right + sv * h * up)
    return np.array(corners), np.array(normals)


# ---------------------------------------------------------------------------------------------------
# cameras


def look_at_camera(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """T_cam_world (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``,
    rolled by ``roll`` radians about its optical axis."""
    zc = np.asarray(target, np.float64) - eye
    zc /= np.linalg.norm(zc)
    up = np.array([0.0, 0.0, 1.0]) if abs(zc[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    xc = np.cross(zc, up)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    R_world_cam = np.stack([xc, yc, zc], 1) @ Rotation.from_rotvec([0, 0, roll]).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R_world_cam.T
    T[:3, 3] = -R_world_cam.T @ eye
    return T


def _sphere_directions(k: int = 400) -> np.ndarray:
    """(k, 3) roughly uniform unit vectors (a Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    zc = 1 - 2 * i / k
    r = np.sqrt(1 - zc**2)
    phi = PI * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), zc], 1)


# ---------------------------------------------------------------------------------------------------
# the cell


@dataclass
class ZooCell:
    """A generated cell and its true parameters. Pixels come from ``chain_fk`` and ``cv2.projectPoints``."""

    arm: ArmSpec
    T_world_base: np.ndarray  # (4, 4)
    p_flange: np.ndarray  # (m, 3) marker corners in the flange frame
    normals_flange: np.ndarray  # (K, 3)
    K_true: np.ndarray  # (c, 4) [fx, fy, cx, cy]
    intrinsics: np.ndarray  # (c, 4) nominal (factory) values, ~2% off
    distortion: np.ndarray  # (c, 5) OpenCV plumb_bob (zero unless ``make_distorted_zoo_cell``)
    T_cam_world: np.ndarray  # (c, 4, 4)
    image_size: np.ndarray  # (c, 2) [width, height]
    max_view_angle: float = 75.0
    info: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.arm.name

    @property
    def n(self) -> int:
        return self.arm.n

    @property
    def m(self) -> int:
        return self.p_flange.shape[0]

    @property
    def c(self) -> int:
        return self.K_true.shape[0]

    @property
    def joint_types(self) -> str:
        return self.arm.types

    def fk(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> T_base_flange (T, 4, 4)."""
        return chain_fk(self.arm.dh, self.arm.types, self._q(q))

    def _q(self, q) -> np.ndarray:
        q = np.atleast_2d(np.asarray(q, np.float64))
        if q.ndim != 2 or q.shape[1] != self.n:
            raise DVSError(f"q must have shape (T, {self.n}), found {q.shape}")
        return q

    def features_world(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> p_world (T, m, 3)."""
        T_world_flange = self.T_world_base @ self.fk(q)
        return np.einsum("tij,mj->tmi", T_world_flange[:, :3, :3], self.p_flange) + T_world_flange[:, None, :3, 3]

    def visible(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> (T, c, m) bool: the marker's 4 corners are in the image and in front of the camera,
        and its normal is within ``max_view_angle`` of the ray to the camera."""
        return np.isfinite(self.render(q))[..., 0]

    def _project(self, p_world: np.ndarray, i: int) -> np.ndarray:
        """p_world (T, m, 3) -> camera i's pixels (T, m, 2) through ``cv2.projectPoints`` (its distortion)."""
        T = self.T_cam_world[i]
        fx, fy, cx, cy = self.K_true[i]
        Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        uv = cv2.projectPoints(p_world.reshape(-1, 3), cv2.Rodrigues(T[:3, :3])[0], T[:3, 3].copy(), Km,
                               self.distortion[i])[0]
        return uv.reshape(p_world.shape[:-1] + (2,))

    def _unfolded(self, p_world: np.ndarray, i: int) -> np.ndarray:
        """(T, m) bool: camera i's radial distortion r (1 + k1 r^2 + k2 r^4 + k3 r^6) still grows with r at the
        point's radius and at every quarter of it (no fold back between the centre and the point)."""
        T = self.T_cam_world[i]
        Y = p_world @ T[:3, :3].T + T[:3, 3]
        r2 = (Y[..., :2] ** 2).sum(-1) / np.maximum(Y[..., 2], 1e-9) ** 2
        k1, k2, _, _, k3 = self.distortion[i][:5]
        ok = np.ones(r2.shape, bool)
        for f in (0.25, 0.5, 0.75, 1.0):
            s = f * f * r2
            ok &= 1 + 3 * k1 * s + 5 * k2 * s * s + 7 * k3 * s ** 3 > 0.2
        return ok

    def project(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> pixels (T, c, m, 2) of every feature, seen or not (NaN only behind a camera)."""
        p_world = self.features_world(q)
        out = np.stack([self._project(p_world, i) for i in range(self.c)], 1)
        depth = np.einsum("cj,tmj->tcm", self.T_cam_world[:, 2, :3], p_world) + self.T_cam_world[None, :, 2, 3, None]
        out[depth <= 0] = np.nan
        return out

    def render(self, q: np.ndarray, noise: float = 0.0, rng=None) -> np.ndarray:
        """q (T, n) -> pixels (T, c, m, 2), NaN where a marker is not seen; + N(0, noise^2) per coordinate."""
        q = self._q(q)
        Tn, K4 = q.shape[0], self.m // 4
        T_world_flange = self.T_world_base @ self.fk(q)
        p_world = self.features_world(q)
        n_world = np.einsum("tij,kj->tki", T_world_flange[:, :3, :3], self.normals_flange)
        centres = p_world.reshape(Tn, K4, 4, 3).mean(2)
        out = np.full((Tn, self.c, self.m, 2), np.nan)
        cos_max = np.cos(np.radians(self.max_view_angle))
        for i in range(self.c):
            T = self.T_cam_world[i]
            uv = self._project(p_world, i)
            depth = (p_world @ T[2, :3] + T[2, 3])  # (T, m)
            W, H = self.image_size[i]
            ok = (depth > 0.05) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
            if np.any(self.distortion[i]):  # beyond the radius where the lens folds back no real camera sees
                ok &= self._unfolded(p_world, i)
            eye = -T[:3, :3].T @ T[:3, 3]
            ray = eye - centres  # (T, K, 3)
            facing = (ray * n_world).sum(-1) > cos_max * np.linalg.norm(ray, axis=-1)
            seen = np.repeat(ok.reshape(Tn, K4, 4).all(-1) & facing, 4, axis=1)
            out[:, i][seen] = uv[seen]
        if noise > 0:
            rng = rng if rng is not None else np.random.default_rng(0)
            out = out + rng.normal(0.0, noise, out.shape)  # NaN stays NaN
        return out

    def _cameras_seeing(self, q: np.ndarray, min_features: int) -> np.ndarray:
        """(T,) number of cameras that see >= min_features features."""
        return (np.isfinite(self.render(q))[..., 0].sum(-1) >= min_features).sum(-1)

    def sample_joints(self, T: int, rng, min_features: int = 4, spread_scale: float = 1.0) -> np.ndarray:
        """T joint vectors (T, n) uniform around home (clipped to the limits), each seen by >= min(2, c)
        cameras with >= ``min_features`` features each."""
        need = min(2, self.c)
        out: list[np.ndarray] = []
        for _ in range(200):
            q = self.arm.home + rng.uniform(-1, 1, (max(4 * T, 64), self.n)) * self.arm.spread * spread_scale
            q = np.clip(q, self.arm.limits[:, 0], self.arm.limits[:, 1])
            out.extend(q[self._cameras_seeing(q, min_features) >= need])
            if len(out) >= T:
                return np.array(out[:T])
        raise DVSError(f"robot {self.name!r}: could not find {T} joint samples seen by {need} cameras")

    def dataset(self, T: int, seed: int, noise: float = 0.4, min_features: int = 4) -> Dataset:
        """T samples: joints, noisy pixels (``noise`` px), image_size, nominal intrinsics, actions (the joint
        deltas between consecutive samples, as ``dvs synth`` always wrote), joint_types (when any joint is
        prismatic); ``extra`` holds ``true_pixels`` (noise-free) and ``noise_sigma``."""
        rng = np.random.default_rng(seed)
        q = self.sample_joints(T, rng, min_features)
        true_px = self.render(q)
        px = true_px + rng.normal(0.0, noise, true_px.shape) if noise > 0 else true_px.copy()
        types = self.joint_types if "P" in self.joint_types else None
        return Dataset(q, px, self.image_size.copy(), self.intrinsics.copy(), np.diff(q, axis=0),
                       {"true_pixels": true_px, "noise_sigma": np.array(float(noise))}, types)

    def other_branch(self, q: np.ndarray, min_change: float = 1.0, starts: int = 24,
                     seed: int = 0) -> np.ndarray | None:
        """A joint vector (n,) with the same flange pose as ``q`` (n,) (within 1e-6 m / rad), inside the
        limits, and > ``min_change`` (rad or m) from q in some joint (revolute differences wrapped to
        (-pi, pi]); None when none is found (planar arms, gantries). scipy least_squares on this module's FK
        from flipped and random starts."""
        q = np.asarray(q, np.float64).reshape(self.n)
        target = self.fk(q[None])[0]
        R_t = target[:3, :3]
        lo, hi = self.arm.limits[:, 0], self.arm.limits[:, 1]
        rev = np.array([t == "R" for t in self.joint_types])

        def resid(x):
            T = self.fk(x[None])[0]
            return np.r_[T[:3, 3] - target[:3, 3], 0.2 * (T[:3, :3] - R_t).ravel()]

        rng = np.random.default_rng(seed)
        cands = []
        for i in range(self.n):  # flip one or two revolute joints
            if rev[i]:
                x = q.copy()
                x[i] += PI if q[i] < 0 else -PI
                cands.append(x)
                if i + 2 < self.n and rev[i + 2]:
                    x = x.copy()
                    x[i + 2] = -x[i + 2]
                    cands.append(x)
        cands.append(np.where(rev, -q, q))
        while len(cands) < starts:
            cands.append(rng.uniform(np.maximum(lo, -PI), np.minimum(hi, PI)))
        for x0 in cands[:starts]:
            x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
            sol = least_squares(resid, x0, bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=60)
            if np.abs(resid(sol.x)).max() > 1e-6:
                continue
            diff = sol.x - q
            diff[rev] = (diff[rev] + PI) % (2 * PI) - PI
            change = np.abs(diff).max()
            if change > min_change:
                return sol.x
        return None


def _workspace(arm: ArmSpec, T_world_base, p_flange, normals_flange, rng):
    """Sampled marker centres (S, K, 3), normals (S, K, 3) in the world around home."""
    q = arm.home + rng.uniform(-1, 1, (200, arm.n)) * arm.spread
    q = np.clip(q, arm.limits[:, 0], arm.limits[:, 1])
    T = T_world_base @ chain_fk(arm.dh, arm.types, q)
    K4 = p_flange.shape[0] // 4
    ctr = np.einsum("tij,kj->tki", T[:, :3, :3], p_flange.reshape(K4, 4, 3).mean(1)) + T[:, None, :3, 3]
    nrm = np.einsum("tij,kj->tki", T[:, :3, :3], normals_flange)
    return ctr, nrm


def _place_cameras(cameras, ctr, nrm, distance, image_size, rng, focal=(500.0, 1300.0)):
    """Camera directions where many markers face, spread >= 25 deg apart; focal lengths that fit the workspace."""
    dirs = _sphere_directions()
    centre = ctr.reshape(-1, 3).mean(0)
    radius = float(np.percentile(np.linalg.norm(ctr.reshape(-1, 3) - centre, axis=1), 95)) + 0.05
    score = (np.einsum("skj,dj->dsk", nrm, dirs) > np.cos(np.radians(55))).sum((1, 2)).astype(float)
    order = np.argsort(-score)
    good = order[: max(8, len(dirs) // 5)]
    chosen: list[int] = []
    for _ in range(cameras):
        pool = [d for d in good if all(dirs[d] @ dirs[e] < np.cos(np.radians(25)) for e in chosen)]
        if not pool:
            pool = [d for d in order if all(dirs[d] @ dirs[e] < np.cos(np.radians(20)) for e in chosen)]
        chosen.append(int(rng.choice(pool[:40])))
    W, H = image_size
    half = 0.85 * min(W, H) / 2
    Ks, Ts = [], []
    for d in chosen:
        dist = rng.uniform(*distance)
        f = rng.uniform(*focal)
        f_fit = half * dist / radius
        if f_fit < focal[0]:
            dist = min(distance[1], focal[0] * radius / half)
            f = float(focal[0])
        else:
            f = min(f, f_fit)
        eye = centre + dist * dirs[d]
        aim = centre + rng.normal(0, 0.02 * dist, 3)
        Ts.append(look_at_camera(eye, aim, rng.uniform(-0.4, 0.4)))
        Ks.append([f * rng.uniform(0.99, 1.01), f, W / 2 + rng.uniform(-0.02, 0.02) * W,
                   H / 2 + rng.uniform(-0.02, 0.02) * H])
    return np.array(Ks), np.array(Ts)


def make_zoo_cell(robot: str, cameras: int = 2, seed: int = 0, markers: int = 3, layout: str = "fanned",
                  distance: tuple = (0.6, 3.0), image_size=None, marker_size=None,
                  intrinsics_error: float = 0.02, focal: tuple = (500.0, 1300.0)) -> ZooCell:
    """A random cell of family ``robot`` with ``cameras`` (1-4) cameras and ``markers`` (1-6) square markers.

    Per seed: the arm (random families), base pose (yaw and offset), marker mount (size 3-6 cm unless
    ``marker_size``), image size (one of IMAGE_SIZES unless given), camera distances in ``distance`` metres
    from the workspace centre (lengthened where even a ``focal[0]`` px focal length cannot fit the workspace),
    focal lengths in ``focal`` (default 500-1300 px), principal points within 2% of the centre. Nominal
    intrinsics are the true ones with ``intrinsics_error`` relative error (focal) and 1% of the image size
    (principal point). Placements whose cameras see too few samples are redrawn."""
    if not 1 <= int(cameras) <= 4:
        raise DVSError(f"cameras must be in 1..4, found {cameras}")
    if len(distance) != 2 or not 0 < distance[0] <= distance[1]:
        raise DVSError(f"distance must be (near, far) metres with 0 < near <= far, found {distance}")
    arm = make_arm(robot, seed)
    rng = np.random.default_rng(20_000 + seed)
    size = float(marker_size) if marker_size is not None else rng.uniform(0.03, 0.06)
    p_flange, normals = marker_mount(int(markers), layout, size, rng)
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = Rotation.from_rotvec([0, 0, rng.uniform(-PI, PI)]).as_matrix()
    T_world_base[:3, 3] = rng.uniform(-0.2, 0.2, 3)
    wh = np.asarray(image_size if image_size is not None else IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))], float)
    ctr, nrm = _workspace(arm, T_world_base, p_flange, normals, rng)
    best = None
    for attempt in range(12):
        K, Tc = _place_cameras(int(cameras), ctr, nrm, distance, wh, rng, focal)
        err = rng.normal(0, intrinsics_error, (len(K), 2))
        Kn = K.copy()
        Kn[:, :2] *= 1 + err
        Kn[:, 2:] += rng.normal(0, 0.01, (len(K), 2)) * wh
        cell = ZooCell(arm, T_world_base, p_flange, normals, K, Kn, np.zeros((len(K), 5)), Tc,
                       np.tile(wh, (len(K), 1)), info={"seed": seed, "layout": layout, "marker_size": size})
        q = arm.home + np.random.default_rng(attempt).uniform(-1, 1, (100, arm.n)) * arm.spread
        q = np.clip(q, arm.limits[:, 0], arm.limits[:, 1])
        share = float((cell._cameras_seeing(q, 4) >= min(2, cell.c)).mean())
        if best is None or share > best[0]:
            best = (share, cell)
        if share >= 0.25:
            break
    assert best is not None
    return best[1]


DISTORTED_SIZES = ((1280, 720), (1200, 800))


def make_distorted_zoo_cell(robot: str, cameras: int = 2, seed: int = 0, k1=(-0.4, 0.2), k2=(-0.2, 0.2),
                            p_max: float = 0.002, k3=(0.0, 0.0), image_sizes=DISTORTED_SIZES,
                            focal=(800.0, 1300.0), distance=(0.3, 1.0), **kw) -> ZooCell:
    """A zoo cell whose cameras have OpenCV plumb_bob distortion (issue 16): per camera k1, k2 (and k3) uniform
    in their ranges, p1, p2 uniform in [-p_max, p_max]; image size one of ``image_sizes``, focal lengths in
    ``focal``, cameras ``distance`` metres from the workspace (near: the markers fill the image). The pixels go
    through ``cv2.projectPoints`` with these coefficients (``ZooCell._project``), and features beyond the
    radius where the lens folds back are not seen. The default cells are unchanged (these draws use their own
    random stream)."""
    rng = np.random.default_rng(50_000 + seed)
    wh = image_sizes[int(rng.integers(len(image_sizes)))]
    cell = make_zoo_cell(robot, cameras, seed, image_size=wh, focal=focal, distance=distance, **kw)
    c = cell.c
    d = np.zeros((c, 5))
    d[:, 0] = rng.uniform(k1[0], k1[1], c)
    d[:, 1] = rng.uniform(k2[0], k2[1], c)
    d[:, 2:4] = rng.uniform(-p_max, p_max, (c, 2))
    d[:, 4] = rng.uniform(k3[0], k3[1], c)
    cell.distortion = d
    cell.info["distortion"] = d.tolist()
    return cell


def shuffled(ds: Dataset, seed: int = 0) -> Dataset:
    """A copy of ``ds`` with its joint rows permuted across samples (pixels kept): data no model explains."""
    if ds.joints is None:
        raise DVSError("shuffled: the dataset has no 'joints' to shuffle")
    rng = np.random.default_rng(seed)
    perm = rng.permutation(ds.T)
    while ds.T > 1 and (perm == np.arange(ds.T)).mean() > 0.2:
        perm = rng.permutation(ds.T)
    return Dataset(ds.joints[perm].copy(), None if ds.pixels is None else ds.pixels.copy(), ds.image_size,
                   ds.intrinsics, None, {}, ds.joint_types, ds.distortion, ds.camera_mount, ds.feature_mount)
