"""Simulated cells for the servo loop, and the calibrated baseline's calibration of each.

Index letters: n joints, m features, c cameras.

``SyntheticRobotCell`` wraps a ``durablevs.sim.synthetic.SyntheticCell`` as a ``durablevs.hardware.interfaces.Cell``
(perfect position control, encoders, ``render`` with pixel noise), so the same loop
(``durablevs.control.servo``) runs on synthetic cells, PyBullet cells and real robots. ``synthetic_calibration``
and ``pybullet_calibration`` give ``durablevs.control.ibvs.CalibratedIBVS`` what a careful user would have
measured: the datasheet kinematics, the marker geometry as designed, and the true cameras with
``perturb_cameras`` error. ``ProjectedRobotCell`` does the same for any pixel function ``project(q)`` (the
independent generators of ``durablevs.sim.zoo`` / ``zoo_hand``, e.g. a wrist camera's cell).
"""

from __future__ import annotations

import numpy as np

from durablevs.control.ibvs import Calibration, DHKinematics, perturb_cameras
from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.client import URDFKinematics
from durablevs.sim.synthetic import SyntheticCell


def checked_command(q, joint_limits: np.ndarray) -> np.ndarray:
    """A commanded joint vector q (n,) as a float64 copy; one-line DVSError when it is not n finite numbers within
    ``joint_limits`` (n, 2)."""
    n = joint_limits.shape[0]
    q = np.array(q, dtype=np.float64).reshape(-1)
    if q.shape != (n,) or not np.isfinite(q).all():
        raise DVSError(f"joints must be {n} finite numbers, found {q}")
    if ((q < joint_limits[:, 0] - 1e-9) | (q > joint_limits[:, 1] + 1e-9)).any():
        raise DVSError(f"commanded joints {np.round(q, 4).tolist()} outside the joint limits")
    return q

class SyntheticRobotCell:
    """A ``durablevs.hardware.interfaces.Cell`` on a ``SyntheticCell``: perfect position control within the joint
    limits, encoders (unless ``encoders=False``), observations (c, m, 2) from ``SyntheticCell.render`` with
    N(0, noise^2) pixel noise. q0 (n,): the starting joints (default the robot's home). ``true_pixels()`` is the
    noise-free observation (for evaluation); ``commands`` counts the commands received."""

    def __init__(self, cell: SyntheticCell, q0=None, noise: float = 0.0, seed: int = 0, encoders: bool = True):
        self.cell = cell
        self.n_joints = cell.n
        self.joint_limits = np.asarray(cell.robot.limits, dtype=np.float64).copy()
        self.home = np.asarray(cell.robot.home, dtype=np.float64).copy()
        self.noise = float(noise)
        self.encoders = bool(encoders)
        self._rng = np.random.default_rng(seed)
        self._model = cell.true_model()
        self.q = self.home.copy() if q0 is None else np.asarray(q0, dtype=np.float64).reshape(self.n_joints).copy()
        self.commands = 0

    def replace_cell(self, cell: SyntheticCell) -> None:
        """Change the world under the robot (a bumped camera, a moved marker): later observations render ``cell``;
        the joints, the noise and its random stream go on."""
        self.cell, self._model = cell, cell.true_model()

    def read_joints(self) -> np.ndarray | None:
        return self.q.copy() if self.encoders else None

    def command_joints(self, q) -> None:
        self.q = checked_command(q, self.joint_limits)
        self.commands += 1

    def observe(self) -> np.ndarray:
        return self.cell.render(self.q[None], self._rng, self.noise, model=self._model)[0]

    def true_pixels(self) -> np.ndarray:
        return self.cell.render(self.q[None], model=self._model)[0]


class ProjectedRobotCell:
    """A ``durablevs.hardware.interfaces.Cell`` on a pixel function: ``project(q (T, n)) -> (T, c, m, 2)`` (NaN
    where not seen), perfect position control within ``limits`` (n, 2), encoders, observations with N(0, noise^2)
    pixel noise per coordinate. q0 (n,) the starting joints. ``true_pixels()`` is the noise-free observation."""

    def __init__(self, project, q0, limits, noise: float = 0.0, seed: int = 0):
        self.project = project
        self.q = np.asarray(q0, dtype=np.float64).reshape(-1).copy()
        self.n_joints = self.q.shape[0]
        self.joint_limits = np.asarray(limits, dtype=np.float64).reshape(self.n_joints, 2).copy()
        self.noise = float(noise)
        self._rng = np.random.default_rng(seed)
        self.commands = 0

    def read_joints(self) -> np.ndarray:
        return self.q.copy()

    def command_joints(self, q) -> None:
        self.q = checked_command(q, self.joint_limits)
        self.commands += 1

    def true_pixels(self) -> np.ndarray:
        return np.asarray(self.project(self.q[None]), dtype=np.float64)[0]

    def observe(self) -> np.ndarray:
        uv = self.true_pixels()
        return uv + self._rng.normal(0.0, self.noise, uv.shape) if self.noise > 0 else uv


def synthetic_calibration(cell: SyntheticCell, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                          seed: int = 0) -> Calibration:
    """The baseline's calibration of a synthetic cell: datasheet (true) DH, true marker geometry, cameras with
    ``perturb_cameras`` error."""
    K, T = perturb_cameras(cell.K, cell.T_cam_world, focal, trans, rot_deg, seed)
    return Calibration(K, T, DHKinematics(cell.robot.dh, cell.T_world_base), np.asarray(cell.p_ee, dtype=np.float64))


def pybullet_calibration(cell: PyBulletCell, focal: float = 0.01, trans: float = 0.005, rot_deg: float = 0.5,
                         seed: int = 0) -> Calibration:
    """The baseline's calibration of a PyBullet cell: the URDF's kinematics (``URDFKinematics``, its own PyBullet
    client: ``close()`` it when done), the marker corners on the mount as designed (true, at the cell's current
    joints), the true cameras with ``perturb_cameras`` error."""
    K, T = perturb_cameras(cell.true_intrinsics, cell.true_T_cam_world, focal, trans, rot_deg, seed)
    p_world = cell.marker_corners_world()
    T_ee_world = np_inv(cell.T_world_ee())
    p_ee = p_world @ T_ee_world[:3, :3].T + T_ee_world[:3, 3]
    spec = cell.spec
    return Calibration(K, T, URDFKinematics(spec.urdf, spec.ee_link), p_ee)
