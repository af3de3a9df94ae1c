"""Synthetic robot cells: pure numpy/torch geometry, no rendering.

A cell = a robot (standard DH table from public datasheet dimensions), square markers (4 corners each)
on a mount at the flange, c pinhole cameras around the workspace, Gaussian pixel noise. A marker is
detected only if all four corners are inside the image, it is in front of the camera and it faces the
camera (normal within ``max_view_angle`` of the viewing ray). Index letters: T samples, n joints,
m features (= 4 * markers, ordered by marker id then corner), c cameras.

DH sources (standard DH, metres / radians):
* UR5: Universal Robots, "DH parameters for calculations of kinematics and dynamics" (UR5 column).
* xArm6: UFACTORY xArm user manual, kinematic parameters (standard DH, with the +/-1.3849 rad offsets
  of joints 2 and 3).
* iiwa7: KUKA LBR iiwa 7 R800 dimensions (d = 0.34, 0.40, 0.40, 0.126; alternating +/-90 deg twists).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import look_at, matrix_from_rotvec, np_T
from durablevs.core.model import DVSModel
from durablevs.io.dataset import Dataset

PI = np.pi


@dataclass(frozen=True)
class DHRobotSpec:
    name: str
    dh: np.ndarray  # (n, 4) [theta_offset, d, a, alpha]
    home: np.ndarray  # (n,)
    spread: np.ndarray  # (n,) half-range of random joint samples around home, radians
    limits: np.ndarray  # (n, 2)


def _spec(name, dh, home, spread, limit=2 * PI):
    dh = np.asarray(dh, float)
    n = dh.shape[0]
    return DHRobotSpec(name, dh, np.asarray(home, float), np.asarray(spread, float),
                     np.tile([-limit, limit], (n, 1)).astype(float))


ROBOTS = {
    "ur5": _spec(
        "ur5",
        [[0, 0.089159, 0, PI / 2], [0, 0, -0.425, 0], [0, 0, -0.39225, 0],
         [0, 0.10915, 0, PI / 2], [0, 0.09465, 0, -PI / 2], [0, 0.0823, 0, 0]],
        [0.0, -1.9, 1.9, -1.6, -PI / 2, 0.0],
        [0.45, 0.3, 0.35, 0.5, 0.5, 0.8],
    ),
    "xarm6": _spec(
        "xarm6",
        [[0, 0.267, 0, -PI / 2], [-1.3849179, 0, 0.28948866, 0], [1.3849179, 0, 0.0775, -PI / 2],
         [0, 0.3425, 0, PI / 2], [0, 0, 0.076, -PI / 2], [0, 0.097, 0, 0]],
        [0.0, -0.3, -0.6, 0.0, 0.9, 0.0],
        [0.45, 0.3, 0.3, 0.5, 0.45, 0.8],
    ),
    "iiwa7": _spec(
        "iiwa7",
        [[0, 0.34, 0, -PI / 2], [0, 0, 0, PI / 2], [0, 0.40, 0, PI / 2], [0, 0, 0, -PI / 2],
         [0, 0.40, 0, -PI / 2], [0, 0, 0, PI / 2], [0, 0.126, 0, 0]],
        [0.0, 0.6, 0.0, -1.5, 0.0, 1.05, 0.0],
        [0.4, 0.3, 0.4, 0.3, 0.5, 0.45, 0.8],
    ),
}
ROBOT_ALIASES = {"7dof": "iiwa7", "kuka": "iiwa7", "iiwa": "iiwa7"}


def marker_layout(n_markers: int = 3, size: float = 0.04, radius: float = 0.045, height: float = 0.04,
                  tilt_deg: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Markers around the tool axis (ee z). Returns corners p_ee (4K, 3) and normals (K, 3).

    Marker k is centred at angle 2 pi k / K around the tool axis, facing outward and tilted
    ``tilt_deg`` back towards the flange (-z), so the markers are seen from the side and from above.
    """
    corners, normals = [], []
    h = size / 2
    for k in range(n_markers):
        phi = 2 * PI * k / n_markers
        radial = np.array([np.cos(phi), np.sin(phi), 0.0])
        tang = np.array([-np.sin(phi), np.cos(phi), 0.0])
        t = np.radians(tilt_deg)
        normal = np.cos(t) * radial - np.sin(t) * np.array([0, 0, 1.0])
        up = np.cross(normal, tang)  # in-plane second axis
        centre = radius * radial + np.array([0, 0, height])
        # corner order as ArUco: top-left, top-right, bottom-right, bottom-left
        for su, sv in ((-1, 1), (1, 1), (1, -1), (-1, -1)):
            corners.append(centre + su * h * tang + sv * h * up)
        normals.append(normal)
    return np.array(corners), np.array(normals)


@dataclass
class SyntheticCell:
    """A synthetic cell with its true parameters. ``true_model`` is a DVSModel in the robot's true frame."""

    robot: DHRobotSpec
    T_world_base: np.ndarray  # (4, 4)
    p_ee: np.ndarray  # (m, 3)
    normals_ee: np.ndarray  # (K, 3)
    K: np.ndarray  # (c, 4) true intrinsics
    K_nominal: np.ndarray  # (c, 4) factory values
    T_cam_world: np.ndarray  # (c, 4, 4)
    image_size: np.ndarray  # (c, 2)
    max_view_angle: float = 75.0

    @property
    def n(self):
        return self.robot.dh.shape[0]

    @property
    def m(self):
        return self.p_ee.shape[0]

    @property
    def c(self):
        return self.K.shape[0]

    def true_model(self) -> DVSModel:
        return DVSModel.from_arrays(self.T_world_base, self.robot.dh, self.p_ee, self.K, self.T_cam_world,
                                    gauge="true", image_size=self.image_size,
                                    meta={"source": f"synthetic {self.robot.name}"})

    def render(self, q: np.ndarray, rng=None, noise: float = 0.0, model: DVSModel | None = None) -> np.ndarray:
        """q (T, n) -> pixels (T, c, m, 2), NaN where a marker is not detected; + N(0, noise^2) per coordinate."""
        model = model or self.true_model()
        import torch

        with torch.no_grad():
            qt = torch.as_tensor(np.asarray(q, float))
            T_world_ee = model.kinematics(qt).numpy()
            uv, front = model(qt)
            uv, front = uv.numpy().copy(), front.numpy()
        Tn = uv.shape[0]
        K4 = self.m // 4
        R = T_world_ee[:, :3, :3]
        n_world = np.einsum("tij,kj->tki", R, self.normals_ee)  # (T, K, 3)
        centres = np.einsum("tij,kj->tki", R, self.p_ee.reshape(K4, 4, 3).mean(1)) + T_world_ee[:, None, :3, 3]
        cam_centres = np.stack([-(Tc[:3, :3].T @ Tc[:3, 3]) for Tc in self.T_cam_world])  # (c, 3)
        view = cam_centres[None, :, None, :] - centres[:, None, :, :]  # (T, c, K, 3)
        cosang = (view * n_world[:, None]).sum(-1) / np.linalg.norm(view, axis=-1)
        facing = cosang > np.cos(np.radians(self.max_view_angle))
        W, H = self.image_size[:, 0], self.image_size[:, 1]
        inside = ((uv[..., 0] >= 0) & (uv[..., 0] <= W[None, :, None] - 1)
                  & (uv[..., 1] >= 0) & (uv[..., 1] <= H[None, :, None] - 1))
        ok = (inside & front).reshape(Tn, self.c, K4, 4).all(-1) & facing
        ok = np.repeat(ok, 4, axis=-1)
        if noise > 0:
            rng = rng if rng is not None else np.random.default_rng(0)
            uv = uv + rng.normal(0.0, noise, uv.shape)
        uv[~ok] = np.nan
        return uv

    def sample_joints(self, T: int, rng, min_features: int = 4, spread_scale: float = 1.0) -> np.ndarray:
        """T joint configurations uniformly around home; each has >= min_features features in some camera."""
        out = []
        tries = 0
        while len(out) < T:
            tries += 1
            if tries > 200 * T + 1000:
                raise DVSError(f"could not find {T} joint samples with visible markers for {self.robot.name}")
            q = self.robot.home + rng.uniform(-1, 1, self.n) * self.robot.spread * spread_scale
            q = np.clip(q, self.robot.limits[:, 0], self.robot.limits[:, 1])
            px = self.render(q[None])[0]
            if np.isfinite(px).all(-1).sum(-1).max() >= min_features:
                out.append(q)
        return np.array(out)

    def dataset(self, T: int, seed: int, noise: float, random_walk: bool = False) -> Dataset:
        rng = np.random.default_rng(seed)
        q = self.sample_joints(T, rng)
        px = self.render(q, rng, noise)
        true_px = self.render(q)
        return Dataset(q, px, self.image_size.copy(), self.K_nominal.copy(), np.diff(q, axis=0),
                       {"true_pixels": true_px, "noise_sigma": np.array(noise)})


def make_synthetic_cell(robot: str = "ur5", cameras: int = 2, seed: int = 0, n_markers: int = 3,
              intrinsics_error: float = 0.02, image_size=(640, 480)) -> SyntheticCell:
    """A random cell: cameras on an arc 1.0-1.4 m from the home end-effector position, looking at it.

    ``intrinsics_error``: relative error of the nominal focal lengths (and 1% of the image size for the
    principal point) with respect to the true ones, as factory values would be.
    """
    name = ROBOT_ALIASES.get(robot, robot)
    if name not in ROBOTS:
        raise DVSError(f"unknown robot {robot!r}; expected one of {sorted(ROBOTS) + sorted(ROBOT_ALIASES)}")
    if cameras < 1:
        raise DVSError(f"--cameras must be >= 1, found {cameras}")
    spec = ROBOTS[name]
    rng = np.random.default_rng(10_000 + seed)
    p_ee, normals = marker_layout(n_markers)
    T_world_base = np.eye(4)
    m0 = DVSModel.from_arrays(T_world_base, spec.dh, p_ee, np.tile([500.0, 500, 320, 240], (1, 1)),
                              np.eye(4)[None], gauge="true")
    import torch

    with torch.no_grad():
        T_home = m0.kinematics(torch.as_tensor(spec.home)).numpy()
    target = T_home[:3, 3]
    # the robot looks outward from the base: put cameras on the far side of the ee, facing the base
    out_dir = target[:2] / max(np.linalg.norm(target[:2]), 1e-6)
    base_az = np.arctan2(out_dir[1], out_dir[0])
    W, H = image_size
    Ks, Kn, Tcs = [], [], []
    span = np.radians(100.0)
    for i in range(cameras):
        frac = 0.5 if cameras == 1 else i / (cameras - 1)
        az = base_az - span / 2 + span * frac + rng.uniform(-0.15, 0.15)
        dist = rng.uniform(1.0, 1.4)
        elev = rng.uniform(0.25, 0.6)
        eye = target + dist * np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
        aim = target + rng.normal(0, 0.03, 3)
        Tc = look_at(eye, aim)
        roll = matrix_from_rotvec(np.array([0, 0, rng.uniform(-0.1, 0.1)]))
        Tc = np_T(roll, np.zeros(3)) @ Tc
        f = rng.uniform(550, 700)
        K = np.array([f * rng.uniform(0.99, 1.01), f, W / 2 + rng.uniform(-8, 8), H / 2 + rng.uniform(-8, 8)])
        err = rng.normal(0, intrinsics_error, 2)
        Knom = np.array([K[0] * (1 + err[0]), K[1] * (1 + err[1]), K[2] + rng.normal(0, 0.01 * W),
                         K[3] + rng.normal(0, 0.01 * H)])
        Ks.append(K)
        Kn.append(Knom)
        Tcs.append(Tc)
    return SyntheticCell(spec, T_world_base, p_ee, normals, np.array(Ks), np.array(Kn), np.array(Tcs),
                         np.tile(np.asarray(image_size, float), (cameras, 1)))
