"""A PyBullet manipulation cell: the Panda with gear-coupled fingers, a table, a block, a peg and a fixture.

Index letters: n = 7 arm joints, K markers, m = 4K features, c cameras.

The robot is ``franka_panda/panda.urdf`` from pybullet_data, end-effector link ``panda_hand`` (z along the fingers,
the fingers open along its y). Three ArUco markers (ids ``FLANGE_IDS``) sit on a cube carried by the hand, beside
and above it (``FLANGE_CUBE_CENTRE`` in the hand frame), where neither a grasped object nor the table reaches it.
The two finger joints are coupled by a gear constraint (ratio -1, as a real Panda's single motor couples them),
so a closed gripper centres what it holds.

Two task cells (``task``):

* ``"grasp"``: a block ``BLOCK_SIZE`` (x, y, z; gripped across y) with two markers (ids ``BLOCK_IDS``) on its +x
  face, lying at a random pose (``place_object``) on the table;
* ``"insert"``: a peg ``PEG_SIZE`` (square section, no markers) held in the gripper, and a fixture (a slab with a
  square through-hole of side ``PEG_SIZE[0] + clearance``) with four markers (ids ``FIXTURE_IDS``) on its top
  face at a random pose on the table.

Features are ordered flange first, then the object's (or fixture's) markers, as the model learned online is.
Markers fixed to an object body are re-posed from that body (``sync_markers``) after every physics step batch.

Contact parameters (chosen so that a correct grasp holds, tested by ``tests/test_tasks.py``): time step 1/240 s,
150 solver iterations, finger and object lateral friction 1.2 (rubber pads on wood), spinning friction 0.002,
finger force 40 N each through the gear constraint (a Panda's continuous grip force is 70 N), object masses 0.12 kg
(block) and 0.05 kg (peg). Arm joints follow position targets with the URDF's effort limits.
"""

from __future__ import annotations

import os

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_inv, np_T
from durablevs.sim.pybullet.cell import PyBulletCell
from durablevs.sim.pybullet.client import CameraSpec, R_to_quat_xyzw, import_pybullet, quat_xyzw_to_R, view_matrix
from durablevs.sim.pybullet.robots import cube_layout
from durablevs.sim.pybullet.world_markers import WorldMarkers

PANDA_URDF = "franka_panda/panda.urdf"
FINGER_JOINTS = (9, 10)
GRASP_TARGET_Z = 0.105  # fingertip centre along the hand's z (panda_grasptarget)
FLANGE_IDS = (0, 1, 2)
BLOCK_IDS = (10, 11)
FIXTURE_IDS = (20, 21, 22, 23)
MARKER_SIZE = 0.03  # black square side, metres (the printed quad with its white margin is 5/3 of it)
QUAD_SIDE = MARKER_SIZE * 10.0 / 6.0
FLANGE_CUBE_CENTRE = np.array([0.10, 0.0, -0.06])
BLOCK_SIZE = np.array([0.06, 0.052, 0.12])
BLOCK_GRASP_BELOW_TOP = 0.025  # the designed grasp: fingertip centre this far below the block's top
PEG_SIZE = np.array([0.02, 0.02, 0.10])
PEG_GRASP_BELOW_TOP = 0.02
FIXTURE_SIDE, FIXTURE_HEIGHT = 0.16, 0.05
INSERT_DEPTH = 0.03  # the learned insertion: peg bottom this far below the fixture's top
HOME = np.array([0.0, -0.5, 0.0, -2.2, 0.0, 1.7, 0.785])
FINGER_FORCE = 40.0
FRICTION = 1.2
TIME_STEP = 1.0 / 240.0
SOLVER_ITERATIONS = 150
ARM_FORCES = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]) * 3.0
TASKS = ("grasp", "insert")


def R_hand_down(yaw: float) -> np.ndarray:
    """(3, 3) hand orientation pointing down (z = -world z) with its x axis at ``yaw`` about the vertical."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def T_hand_block() -> np.ndarray:
    """The designed grasp of the block: block frame (centre, x out of its marker face, z up) in the hand frame."""
    z = GRASP_TARGET_Z - BLOCK_GRASP_BELOW_TOP + BLOCK_SIZE[2] / 2.0
    return np_T(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, z]))


def T_hand_peg() -> np.ndarray:
    z = GRASP_TARGET_Z - PEG_GRASP_BELOW_TOP + PEG_SIZE[2] / 2.0
    return np_T(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, z]))


def T_peg_fixture_inserted() -> np.ndarray:
    """Fixture frame (centre of the hole's top opening, z up) in the peg frame when the peg is INSERT_DEPTH in."""
    return np_T(np.eye(3), np.array([0.0, 0.0, -PEG_SIZE[2] / 2.0 + INSERT_DEPTH]))


def face_marker(centre, normal, down) -> np.ndarray:
    """T_body_marker (4, 4) of a marker centred at ``centre`` on a face with outward ``normal``, image "down"
    along ``down`` (marker frame as ``robots.cube_layout``: x right, y down, z into the surface)."""
    z = -np.asarray(normal, float)
    y = np.asarray(down, float)
    return np_T(np.stack([np.cross(y, z), y, z], 1), np.asarray(centre, float) - z * 5e-4)


def block_markers() -> np.ndarray:
    x = BLOCK_SIZE[0] / 2.0
    return np.stack([face_marker([x, 0, z], [1, 0, 0], [0, 0, -1]) for z in (0.03, -0.03)])


def fixture_markers() -> np.ndarray:
    a = 0.052
    return np.stack([face_marker([sx * a, sy * a, 0.0], [0, 0, 1], [-1, 0, 0])
                     for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1))])


def default_task_cameras(width: int = 640, height: int = 480, fov_deg: float = 45.0) -> list:
    target = [0.45, 0.0, 0.18]
    return [CameraSpec.looking_at([1.05, y, 0.70], target, width=width, height=height, fov_deg=fov_deg)
            for y in (0.32, -0.32)]


class ManipulationCell(WorldMarkers, PyBulletCell):
    """The manipulation cell of one task (see the module docstring). ``clearance``: the hole's diametral
    clearance over the peg (metres, insert only). Physics: ``move_joints``, ``set_gripper``, ``settle``."""

    def __init__(self, task: str = "grasp", *, clearance: float = 0.001, seed: int = 0, image_size=(640, 480),
                 supersample: int = 2, **kw):
        if task not in TASKS:
            raise DVSError(f"task must be one of {', '.join(TASKS)}, found {task!r}")
        if not 0 < clearance < 0.01:
            raise DVSError(f"clearance must be in (0, 0.01) m, found {clearance}")
        p, pybullet_data = import_pybullet()
        self.task = task
        self.clearance = float(clearance)
        self._body_of_marker: list[int] | None = None
        obj_ids = BLOCK_IDS if task == "grasp" else FIXTURE_IDS
        obj_layout = block_markers() if task == "grasp" else fixture_markers()
        R = R_hand_down(0.0)
        front_ee = R.T @ np.array([1.0, 0.0, 0.35])
        side = QUAD_SIDE + 0.004
        flange = cube_layout(3, side, 0.0, front_ee)
        flange[:, :3, 3] += FLANGE_CUBE_CENTRE
        self.groups = {"flange": list(range(4 * len(FLANGE_IDS))),
                       ("object" if task == "grasp" else "fixture"):
                           list(range(4 * len(FLANGE_IDS), 4 * (len(FLANGE_IDS) + len(obj_ids))))}
        super().__init__(urdf=os.path.join(pybullet_data.getDataPath(), PANDA_URDF), ee_link="panda_hand",
                         home=HOME, cameras=default_task_cameras(*image_size), marker_ids=[*FLANGE_IDS, *obj_ids],
                         marker_size=MARKER_SIZE, layout=np.concatenate([flange, obj_layout]), seed=seed,
                         supersample=supersample, floor=False, **kw)
        self.spread = np.array([0.35, 0.3, 0.35, 0.3, 0.35, 0.35, 0.6])
        self._build_world(p, side)

    # ----------------------------------------------------------------- the scene
    def _build_world(self, p, side: float) -> None:
        cid = self._cid
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=TIME_STEP, numSolverIterations=SOLVER_ITERATIONS,
                                    physicsClientId=cid)
        half = [0.45, 0.6, 0.02]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.55, 0.45, 1], physicsClientId=cid)
        self.table = p.createMultiBody(0, col, vis, [0.55, 0.0, -0.02], physicsClientId=cid)
        # the flange's marker cube (visual only)
        vs = p.createVisualShape(p.GEOM_BOX, halfExtents=[side / 2.0 - 0.001] * 3, rgbaColor=[0.3, 0.3, 0.33, 1],
                                 physicsClientId=cid)
        self._flange_cube = p.createMultiBody(0, -1, vs, [0, 0, 0], physicsClientId=cid)
        # fingers: gear-coupled, friction
        r = self._robot
        gear = p.createConstraint(r, FINGER_JOINTS[0], r, FINGER_JOINTS[1], p.JOINT_GEAR, [1, 0, 0], [0, 0, 0],
                                  [0, 0, 0], physicsClientId=cid)
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=cid)
        for j in FINGER_JOINTS:
            p.changeDynamics(r, j, lateralFriction=FRICTION, spinningFriction=0.002, frictionAnchor=1,
                             physicsClientId=cid)
        self.obj = -1  # the block (grasp) or the fixture (insert)
        self.peg = -1
        if self.task == "grasp":
            self.obj = self._box(BLOCK_SIZE, 0.12, [0.75, 0.72, 0.6, 1])
            self._body_of_marker = [-1] * len(FLANGE_IDS) + [self.obj] * len(BLOCK_IDS)
        else:
            self.peg = self._box(PEG_SIZE, 0.05, [0.8, 0.3, 0.2, 1])
            self.obj = self._fixture(p)
            self._body_of_marker = [-1] * len(FLANGE_IDS) + [self.obj] * len(FIXTURE_IDS)
        self.command_joints(self.home)
        self.set_gripper(False, steps=0)

    def _box(self, size, mass: float, rgba) -> int:
        p, cid = self._p, self._cid
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=(np.asarray(size) / 2).tolist(), physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=(np.asarray(size) / 2).tolist(), rgbaColor=rgba,
                                  physicsClientId=cid)
        body = p.createMultiBody(mass, col, vis, [0.5, 0.4, size[2] / 2.0], physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=FRICTION, spinningFriction=0.002, physicsClientId=cid)
        return body

    def _fixture(self, p) -> int:
        """A static slab with a square through-hole (4 boxes), frame at the hole's top centre, z up."""
        cid = self._cid
        h = (PEG_SIZE[0] + self.clearance) / 2.0
        a, H = FIXTURE_SIDE / 2.0, FIXTURE_HEIGHT
        parts = [((a - h) / 2, [(a + h) / 2, 0.0]), ((a - h) / 2, [-(a + h) / 2, 0.0])]
        halves, centres = [], []
        for hx, (cx, cy) in parts:  # the two full-width slabs along x
            halves.append([hx, a, H / 2])
            centres.append([cx, cy, -H / 2])
        for sy in (1, -1):  # the two short slabs between them
            halves.append([h, (a - h) / 2, H / 2])
            centres.append([0.0, sy * (a + h) / 2, -H / 2])
        col = p.createCollisionShapeArray([p.GEOM_BOX] * 4, halfExtents=halves, collisionFramePositions=centres,
                                          physicsClientId=cid)
        vis = p.createVisualShapeArray([p.GEOM_BOX] * 4, halfExtents=halves, visualFramePositions=centres,
                                       rgbaColors=[[0.45, 0.5, 0.6, 1]] * 4, physicsClientId=cid)
        body = p.createMultiBody(0, col, vis, [0.5, -0.4, H], physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=cid)
        return body

    def body_pose(self, body: int) -> np.ndarray:
        pos, quat = self._p.getBasePositionAndOrientation(body, physicsClientId=self._cid)
        return np_T(quat_xyzw_to_R(quat), np.asarray(pos, dtype=np.float64))

    def set_body_pose(self, body: int, T: np.ndarray) -> None:
        self._p.resetBasePositionAndOrientation(body, np.asarray(T)[:3, 3].tolist(), R_to_quat_xyzw(T[:3, :3]),
                                                physicsClientId=self._cid)
        self._p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self._cid)
        self.sync_markers()

    def place_object(self, rng: np.random.Generator) -> np.ndarray:
        """Put the block (or the fixture) at a random pose on the table: x 0.42..0.56 m, y -0.1..0.1 m, yaw
        +-20 deg. Returns its T_world_body (4, 4)."""
        yaw = rng.uniform(-np.radians(20), np.radians(20))
        c, s = np.cos(yaw), np.sin(yaw)
        z = BLOCK_SIZE[2] / 2.0 if self.task == "grasp" else FIXTURE_HEIGHT
        T = np_T(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]),
                 np.array([rng.uniform(0.42, 0.56), rng.uniform(-0.1, 0.1), z + 1e-4]))
        self.set_body_pose(self.obj, T)
        self.settle(60)
        return self.body_pose(self.obj)

    # ----------------------------------------------------------------- markers on bodies
    def T_world_marker(self) -> np.ndarray:
        """(K, 4, 4) poses of the markers: the hand's, then the object's."""
        T_ee = self.T_world_ee()
        if self._body_of_marker is None:
            return T_ee @ self.T_ee_marker
        out = []
        for b, T_m in zip(self._body_of_marker, self.T_ee_marker):
            out.append((T_ee if b < 0 else self.body_pose(b)) @ T_m)
        return np.stack(out)

    def sync_markers(self) -> None:
        T_ee = self.T_world_ee()
        self._p.resetBasePositionAndOrientation(self._flange_cube, (T_ee[:3, :3] @ FLANGE_CUBE_CENTRE
                                                                    + T_ee[:3, 3]).tolist(),
                                                R_to_quat_xyzw(T_ee[:3, :3]), physicsClientId=self._cid)
        for body, T in zip(self._marker_bodies, self.T_world_marker()):
            self._p.resetBasePositionAndOrientation(body, T[:3, 3].tolist(), R_to_quat_xyzw(T[:3, :3]),
                                                    physicsClientId=self._cid)
        self._last = None

    def command_joints(self, q) -> None:
        """Move to q (n,) at once, kinematically (no dynamics); the motors then hold q."""
        super().command_joints(q)
        if self._body_of_marker is not None:
            self._hold(np.asarray(q, dtype=np.float64).reshape(-1))
            self.sync_markers()


    # ----------------------------------------------------------------- physics
    def _hold(self, q: np.ndarray) -> None:
        p = self._p
        p.setJointMotorControlArray(self._robot, self._joints, p.POSITION_CONTROL, targetPositions=q.tolist(),
                                    forces=ARM_FORCES.tolist(), physicsClientId=self._cid)

    def settle(self, steps: int) -> None:
        for _ in range(int(steps)):
            self._p.stepSimulation(physicsClientId=self._cid)
        self.sync_markers()

    def move_joints(self, q, speed: float = 0.6, settle: int = 30, guard_nm: float | None = None) -> bool:
        """Move to q (n,) under physics: joint targets interpolated at ``speed`` rad/s (largest joint), then
        ``settle`` steps. What the arm carries moves with it (friction), what it hits stops it. ``guard_nm``: a
        guarded move, stopped where it is (targets held there) once any joint's torque differs by more (N m)
        from its value 8 steps into the move (past the start's transient), checked every 8 steps. Returns
        whether it stopped so."""
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self.n_joints,) or not np.isfinite(q).all():
            raise DVSError(f"joints must be finite with shape ({self.n_joints},), found {q.shape}")
        q = np.clip(q, self.joint_limits[:, 0], self.joint_limits[:, 1])
        q0 = self.read_joints()
        tau0 = None
        steps = max(int(np.ceil(np.abs(q - q0).max() / (speed * TIME_STEP))), 1)
        for k in range(1, steps + 1):
            self._hold(q0 + (q - q0) * k / steps)
            self._p.stepSimulation(physicsClientId=self._cid)
            if guard_nm is None or k % 8:
                continue
            if tau0 is None:  # the reference: once moving (not the start's transient)
                tau0 = self.joint_torques()
            elif np.abs(self.joint_torques() - tau0).max() > guard_nm:
                self._hold(self.read_joints())
                self.settle(settle)
                return True
        self.settle(settle)
        return False

    def set_gripper(self, closed: bool, steps: int = 120) -> None:
        """Close (force-limited, FINGER_FORCE per finger) or open the gear-coupled fingers, then step."""
        p = self._p
        target = 0.0 if closed else 0.04
        if steps == 0:
            for j in FINGER_JOINTS:
                p.resetJointState(self._robot, j, target, physicsClientId=self._cid)
        p.setJointMotorControlArray(self._robot, list(FINGER_JOINTS), p.POSITION_CONTROL,
                                    targetPositions=[target, target], forces=[FINGER_FORCE] * 2,
                                    physicsClientId=self._cid)
        self.settle(steps)

    def joint_torques(self) -> np.ndarray:
        """(n,) the arm's motor torques (N m) now, as a Panda's joint torque sensors read them."""
        st = self._p.getJointStates(self._robot, self._joints, physicsClientId=self._cid)
        return np.array([s[3] for s in st], dtype=np.float64)

    def finger_contacts(self, body: int) -> int:
        """How many of the two fingers touch ``body``."""
        return sum(bool(self._p.getContactPoints(self._robot, body, j, -1, physicsClientId=self._cid))
                   for j in FINGER_JOINTS)

    def put_in_hand(self, body: int, T_hand_body: np.ndarray, close: bool = True) -> None:
        """Place ``body`` at T_hand_body in the (current) hand, and close the gripper on it (or not). While the
        fingers close the body is held where it was put (as a hand holds a part until the gripper has it)."""
        p = self._p
        T = self.T_world_ee() @ T_hand_body
        self.set_body_pose(body, T)
        if close:
            hold = p.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], T[:3, 3].tolist(),
                                      childFrameOrientation=R_to_quat_xyzw(T[:3, :3]), physicsClientId=self._cid)
            self.set_gripper(True, steps=120)
            p.removeConstraint(hold, physicsClientId=self._cid)
            self.settle(60)

    # ----------------------------------------------------------------- disturbances
    def bump_camera(self, k: int, rot_deg: float = 3.0, trans: float = 0.05, seed: int = 0) -> None:
        """Move camera k by a rotation of ``rot_deg`` about a random axis and ``trans`` metres in a random
        direction (about its optical centre)."""
        rng = np.random.default_rng(seed)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        d = rng.normal(size=3)
        d *= trans / np.linalg.norm(d)
        T_world_cam = np_inv(self.true_T_cam_world[k])
        T_world_cam[:3, :3] = Rotation.from_rotvec(np.radians(rot_deg) * axis).as_matrix() @ T_world_cam[:3, :3]
        T_world_cam[:3, 3] += d
        self.true_T_cam_world[k] = np_inv(T_world_cam)
        self.cameras[k].T_cam_world = self.true_T_cam_world[k].copy()
        self._view[k] = view_matrix(self.true_T_cam_world[k])
        self._last = None
