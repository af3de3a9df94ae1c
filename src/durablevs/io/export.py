"""Metric export of a learned model for ROS: camera_info, extrinsics, URDF, marker corners, easy_handeye files.

Index letters: T samples, n joints, m = 4 K features (K markers; ordered by marker id, then corner), c cameras.

Frames (REP-103 / REP-105 names):

* ``dvs_base``: the learned gauge (``core.gauge``): z on joint 1's axis (positive = the joint's positive turn),
  origin at the foot on that axis of the common normal with joint 2's axis, x along that common normal at
  q1 = 0. Images cannot tell where along joint 1's axis the user's base frame sits, nor how far beyond the
  last joint the flange is or how it is rolled about the last axis.
* ``base_link``: the user's base frame = ``dvs_base`` shifted by ``base_height`` along z (``--base-height``:
  the height of dvs_base above the user's base origin, e.g. a UR5's d1 = 0.089159 m); dvs_base when not given.
* ``dvs_ee``: the learned end-effector frame, frame n-1 of the DH chain turned by q_n (the last DH row is zero
  in the gauge): z on the last joint's axis, origin at the foot of the common normal with the joint before.
* ``flange``: ``dvs_ee`` unless a datasheet URDF gives it (``--flange-from``: the same construction is made on
  the URDF's last two joint axes, and the URDF's tip link is placed relative to it).
* ``camera_<k>_optical_frame``: OpenCV / REP-103 optical convention (z forward, x right, y down).
* ``marker_<k>_corner_<j>``: corner j (ArUco order: top-left, top-right, bottom-right, bottom-left) of the
  k-th marker in id order, fixed in the flange frame (a world-fixed marker, ``feature_mount`` ``W``: in
  ``base_link``).

Mounts (issue 20): a hand camera (``camera_mount`` ``H``) is exported as the pose of its optical frame in the
``flange`` frame (``extrinsics.yaml`` parent_frame ``flange``; ``handeye_camera_<k>.yaml`` with
``eye_on_hand: true``, the easy_handeye eye-in-hand result; a fixed link under ``flange`` in ``robot.urdf``).

Scale: an all-revolute model is learned in arbitrary units (camera 0 at distance 1); the printed marker edge
(``marker_size`` metres) over the learned edge gives metres per model unit (:func:`marker_edge`). A model with a
prismatic joint is metric already (a slide of q moves q model units).
"""

from __future__ import annotations

import os
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.core.geometry import np_dh, np_inv
from durablevs.core.model import DVSModel, prismatic_mask
from durablevs.core.mounts import camera_letters, feature_letters, hand_cameras, world_features

EXPORT_FILES = ("extrinsics.yaml", "robot.urdf", "markers.yaml")  # plus camera_<k>.yaml, handeye_camera_<k>.yaml
EDGE_OUTLIER = 0.05  # a marker whose edge is > 5 % from the median edge is left out of the scale estimate


# ---------------------------------------------------------------------------------------------------
# the metric calibration (pure numpy)


def marker_edge(p_ee: np.ndarray) -> tuple[float, np.ndarray]:
    """The learned marker edge length in model units, robust over markers.

    p_ee (m, 3), m = 4 K corners in cyclic order. Each marker's edge is the mean of its two diagonals over
    sqrt(2) (the square's least-squares size; its four sides are noisier); markers more than 5 % from the
    median are left out and the rest averaged. Returns (edge, per-marker edges (K,))."""
    p = np.asarray(p_ee, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] % 4 or p.shape[0] == 0:
        raise DVSError(f"marker scale needs the features as 4 corners per marker, found p_ee of shape {p.shape}")
    c = p.reshape(-1, 4, 3)
    diag = 0.5 * (np.linalg.norm(c[:, 2] - c[:, 0], axis=1) + np.linalg.norm(c[:, 3] - c[:, 1], axis=1))
    edges = diag / np.sqrt(2.0)
    med = float(np.median(edges))
    if not med > 0:
        raise DVSError("marker scale: the learned markers have zero size")
    keep = np.abs(edges / med - 1.0) <= EDGE_OUTLIER
    return float(edges[keep].mean()), edges


def model_distortion(model: DVSModel, k: int) -> tuple[str, list[float]]:
    """Camera k's lens distortion as (ROS distortion_model, coefficients): ``rational_polynomial`` and its 8
    OpenCV coefficients [k1, k2, p1, p2, k3, k4, k5, k6] for a rational lens, else ``plumb_bob`` and the first 5
    (zeros for a camera without a lens model). ROS and OpenCV use the same order. The one place the export
    reads a model's distortion; distortion is dimensionless, so the metric scale leaves it unchanged."""
    d = [float(v) for v in model.cameras.distortion[k].detach().numpy()]
    if model.cameras.dist_models[k] == "rational":
        return "rational_polynomial", d[:8]
    return "plumb_bob", d[:5]


@dataclass
class MetricCalibration:
    """A model in metres, in the frames of the module docstring. Joints: radians / metres (``joint_types``).

    dh (n, 4) [theta_offset, d, a, alpha] metric; T_base_dvs (4, 4) dvs_base in base_link; T_ee_flange (4, 4);
    T_base_cam (c, 4, 4) optical frames in base_link; p_flange (m, 3) corners in the flange frame; K (c, 4)
    [fx, fy, cx, cy]; image_size (c, 2) or None; limits (n, 2) or None (lower, upper)."""

    scale: float  # metres per model unit
    edge_model: float  # the learned marker edge (model units), NaN when the scale did not come from markers
    joint_types: str
    dh: np.ndarray
    T_base_dvs: np.ndarray
    T_ee_flange: np.ndarray
    T_base_cam: np.ndarray
    p_flange: np.ndarray
    K: np.ndarray
    image_size: np.ndarray | None
    distortion: list = field(default_factory=list)  # per camera (model name, coefficients)
    limits: np.ndarray | None = None
    notes: list = field(default_factory=list)
    # mounts (``core.mounts``): c letters W/H and m letters E/W. A hand camera's row of T_base_cam is NaN and its
    # pose is T_flange_cam (c, 4, 4) (NaN rows for fixed cameras); a world feature's row of p_flange is its point
    # in base_link
    camera_mount: str = ""
    feature_mount: str = ""
    T_flange_cam: np.ndarray | None = None

    def __post_init__(self):
        self.camera_mount = self.camera_mount or "W" * self.c
        self.feature_mount = self.feature_mount or "E" * self.p_flange.shape[0]
        if self.T_flange_cam is None:
            self.T_flange_cam = np.full((self.c, 4, 4), np.nan)

    @property
    def n(self) -> int:
        return self.dh.shape[0]

    @property
    def c(self) -> int:
        return self.K.shape[0]

    def fk(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> T_base_flange (T, 4, 4), metres."""
        q = np.atleast_2d(np.asarray(q, np.float64))
        pm = prismatic_mask(self.joint_types if "P" in self.joint_types else None, self.n)
        L = np_dh(self.dh[:, 0] + np.where(pm, 0.0, q), self.dh[:, 1] + np.where(pm, q, 0.0),
                  self.dh[:, 2] + 0.0 * q, self.dh[:, 3] + 0.0 * q)
        T = np.broadcast_to(self.T_base_dvs, q.shape[:1] + (4, 4)).copy()
        for i in range(self.n):
            T = T @ L[:, i]
        return T @ self.T_ee_flange

    def corners_base(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> marker corners in base_link (T, m, 3), metres (world-fixed ones do not move)."""
        T = self.fk(q)
        p = np.einsum("tij,mj->tmi", T[:, :3, :3], self.p_flange) + T[:, None, :3, 3]
        world = world_features(self.feature_mount, self.p_flange.shape[0])
        p[:, world] = self.p_flange[world]
        return p

    def cameras_base(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> each camera's optical frame in base_link (T, c, 4, 4) (a hand camera moves with the flange)."""
        T = self.fk(q)
        out = np.broadcast_to(self.T_base_cam, (T.shape[0],) + self.T_base_cam.shape).copy()
        assert self.T_flange_cam is not None
        hand = hand_cameras(self.camera_mount, self.c)
        out[:, hand] = T[:, None] @ self.T_flange_cam[hand][None]
        return out

    def corners_cam(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> marker corners in each camera's optical frame (T, c, m, 3), metres."""
        p = self.corners_base(q)
        T_cam_base = np_inv(self.cameras_base(q))
        return np.einsum("tcij,tmj->tcmi", T_cam_base[..., :3, :3], p) + T_cam_base[:, :, None, :3, 3]


def model_is_metric(model: DVSModel) -> bool:
    """True when the model's unit is the metre: a prismatic joint (``joint_types``) or ``meta["metric"]``."""
    return bool(model.joint_types and "P" in model.joint_types) or bool(model.meta.get("metric", False))


def metric_calibration(model: DVSModel, marker_size: float | None = None, base_height: float = 0.0,
                       flange_urdf: str | None = None) -> MetricCalibration:
    """The model in metres (see the module docstring for the frames).

    marker_size: the printed marker edge, metres (needed unless the model is metric); base_height: dvs_base's
    height above the user's base origin along joint 1's axis, metres; flange_urdf: a datasheet URDF whose tip
    link is the flange (and whose joint limits are used when its chain has n movable joints)."""
    if not isinstance(model, DVSModel):
        raise DVSError("export needs a structured durablevs model (not a neural baseline)")
    P = model.params()
    p_ee = P.p_ee.numpy().astype(np.float64)
    notes = []
    metric = model_is_metric(model)
    edge = float("nan")
    if marker_size is not None and not (np.isfinite(marker_size) and marker_size > 0):
        raise DVSError(f"--marker-size must be a positive length in metres, found {marker_size}")
    if not np.isfinite(base_height):
        raise DVSError(f"--base-height must be a finite length in metres, found {base_height}")
    if metric:
        scale = 1.0
        if marker_size is not None and p_ee.shape[0] % 4 == 0:
            edge = marker_edge(p_ee)[0]
            notes.append(f"metric model (prismatic joint): scale 1; the learned marker edge is {edge:.6g} m "
                         f"against --marker-size {marker_size:.6g} m")
    else:
        if marker_size is None:
            raise DVSError("--marker-size METRES is needed: the model is all revolute, so its unit is arbitrary")
        edge = marker_edge(p_ee)[0]
        scale = float(marker_size) / edge
    types = model.kinematics.types
    dh = P.dh.numpy().astype(np.float64).copy()
    dh[:, 1:3] *= scale
    T_dvs_world = np_inv(P.T_world_base.numpy())
    T_dvs_world[:3, 3] *= scale
    T_world_cam = np_inv(P.T_cam_world.numpy())
    T_world_cam[:, :3, 3] *= scale
    T_base_dvs = np.eye(4)
    T_base_dvs[2, 3] = float(base_height)
    if base_height == 0.0:
        notes.append("base_link = dvs_base: its origin is where joint 1's axis meets the common normal with "
                     "joint 2's axis; give --base-height to place it at the datasheet base")
    T_ee_flange = np.eye(4)
    limits = None
    if flange_urdf is not None:
        chain = read_urdf_chain(flange_urdf)
        T_ee_flange = flange_from_chain(chain, dh, types)
        if len(chain.joints) == dh.shape[0]:
            limits = chain.limits()
        notes.append(f"flange from {os.path.basename(flange_urdf)} (tip link {chain.tip!r})")
    else:
        notes.append("flange = dvs_ee: its offset along and roll about the last axis are not fixed by images; "
                     "give --flange-from URDF to use the datasheet flange")
    # a hand camera's row of T_cam_world is T_cam_ee, so its T_world_cam row above is T_ee_cam (scaled alike)
    cmount, fmount = camera_letters(model.camera_mount, model.c), feature_letters(model.feature_mount, model.m)
    hand, world = hand_cameras(cmount, model.c), world_features(fmount, model.m)
    T_base_cam = T_base_dvs @ T_dvs_world @ T_world_cam
    T_flange_cam = np_inv(T_ee_flange)[None] @ T_world_cam
    T_base_cam[hand] = np.nan
    T_flange_cam[~hand] = np.nan
    p_flange = (p_ee * scale - T_ee_flange[:3, 3]) @ T_ee_flange[:3, :3]
    T_base_world = T_base_dvs @ T_dvs_world
    p_flange[world] = p_ee[world] * scale @ T_base_world[:3, :3].T + T_base_world[:3, 3]
    if hand.any():
        notes.append("hand cameras (" + ", ".join(f"camera_{k}" for k in np.flatnonzero(hand)) + ") are exported "
                     "in the flange frame (eye-in-hand)")
    K = P.K.numpy().astype(np.float64)
    return MetricCalibration(scale, edge, types, dh, T_base_dvs, T_ee_flange, T_base_cam, p_flange, K,
                             None if model.image_size is None else np.asarray(model.image_size, np.float64),
                             [model_distortion(model, k) for k in range(model.c)], limits, notes, cmount, fmount,
                             T_flange_cam)


# ---------------------------------------------------------------------------------------------------
# a datasheet URDF: the serial chain to its deepest link (for --flange-from)


@dataclass
class UrdfJoint:
    name: str
    kind: str  # revolute, continuous, prismatic, fixed
    parent: str
    child: str
    T_parent_joint: np.ndarray  # (4, 4) the joint origin
    axis: np.ndarray  # (3,) in the joint frame
    lower: float = float("nan")
    upper: float = float("nan")


@dataclass
class UrdfChain:
    """The root-to-tip chain of a URDF: every joint (fixed ones too) in order; ``joints`` the movable ones."""

    root: str
    tip: str
    all_joints: list

    @property
    def joints(self) -> list:
        return [j for j in self.all_joints if j.kind != "fixed"]

    def limits(self) -> np.ndarray | None:
        lim = np.array([[j.lower, j.upper] for j in self.joints], np.float64)
        return lim if np.isfinite(lim).all() else None

    def frames(self, q: np.ndarray) -> tuple[list, np.ndarray]:
        """q (n_movable,) -> (T_root_jointframe (4, 4) of each movable joint, T_root_tip (4, 4))."""
        T = np.eye(4)
        out, i = [], 0
        for j in self.all_joints:
            T = T @ j.T_parent_joint
            if j.kind != "fixed":
                out.append(T.copy())
                a = j.axis / np.linalg.norm(j.axis)
                M = np.eye(4)
                if j.kind == "prismatic":
                    M[:3, 3] = a * q[i]
                else:
                    M[:3, :3] = Rotation.from_rotvec(a * q[i]).as_matrix()
                T = T @ M
                i += 1
        return out, T


def _floats(s: str | None, k: int, what: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (s or " ".join(["0"] * k)).split()], np.float64)
    except ValueError:
        raise DVSError(f"{what}: expected {k} numbers, found {s!r}") from None
    if v.shape != (k,):
        raise DVSError(f"{what}: expected {k} numbers, found {s!r}")
    return v


def read_urdf_chain(path: str) -> UrdfChain:
    """Parse a URDF's joints and return the chain from its root link to the link deepest in movable joints."""
    if not os.path.isfile(path):
        raise DVSError(f"--flange-from {path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise DVSError(f"--flange-from {path}: not a URDF (XML error: {e})") from None
    if root.tag != "robot":
        raise DVSError(f"--flange-from {path}: not a URDF (root element <{root.tag}>, expected <robot>)")
    joints = {}
    for el in root.findall("joint"):
        name, kind = el.get("name", "?"), el.get("type", "")
        par, chi = el.find("parent"), el.find("child")
        if par is None or chi is None:
            raise DVSError(f"--flange-from {path}: joint {name!r} lacks <parent> or <child>")
        org = el.find("origin")
        xyz = _floats(None if org is None else org.get("xyz"), 3, f"{path}: joint {name!r} origin xyz")
        rpy = _floats(None if org is None else org.get("rpy"), 3, f"{path}: joint {name!r} origin rpy")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # URDF rpy: R = Rz(y) Ry(p) Rx(r)
        T[:3, 3] = xyz
        ax = el.find("axis")
        axis = _floats("1 0 0" if ax is None else ax.get("xyz"), 3, f"{path}: joint {name!r} axis")
        lim = el.find("limit")
        lo = float(lim.get("lower", "nan")) if lim is not None and kind != "continuous" else float("nan")
        hi = float(lim.get("upper", "nan")) if lim is not None and kind != "continuous" else float("nan")
        if kind not in ("revolute", "continuous", "prismatic", "fixed"):
            raise DVSError(f"--flange-from {path}: joint {name!r} has type {kind!r}, expected a serial arm's "
                           "revolute / continuous / prismatic / fixed joints")
        joints[str(chi.get("link"))] = UrdfJoint(name, kind, str(par.get("link")), str(chi.get("link")), T, axis,
                                                 lo, hi)
    if not joints:
        raise DVSError(f"--flange-from {path}: the URDF has no joints")

    def chain_to(link: str) -> tuple[list, str]:
        out: list = []
        while link in joints:
            out.append(joints[link])
            link = joints[link].parent
            if len(out) > len(joints):
                raise DVSError(f"--flange-from {path}: the joints form a loop")
        return out[::-1], link

    best = max(joints, key=lambda lk: (sum(j.kind != "fixed" for j in chain_to(lk)[0]), len(chain_to(lk)[0])))
    chain, root_link = chain_to(best)
    return UrdfChain(root_link, best, chain)


def _normal_frame(o_prev, z_prev, o_last, z_last, sign: float) -> np.ndarray:
    """A frame with z = z_last, origin at the foot on the last axis of the common normal with the previous axis,
    x along that normal (sign * (z_prev x z_last), or sign * the offset between parallel axes): the learned
    frame n-1's construction. Points o and unit directions z (3,) of the two axis lines."""
    w = np.cross(z_prev, z_last)
    d = o_last - o_prev
    if np.linalg.norm(w) > 1e-9:
        w = w / np.linalg.norm(w)
        # closest point on the last axis to the previous one: o_last + t z_last with (p - line_prev) || w
        A = np.stack([z_prev, -z_last, w], 1)
        s, t, _ = np.linalg.solve(A, d)
        foot = o_last + t * z_last
        x = sign * w
    else:
        perp = d - (d @ z_last) * z_last
        if np.linalg.norm(perp) < 1e-12:
            raise DVSError("the last two joint axes coincide: the flange construction is undefined")
        foot = o_last - (d @ z_last) * z_last
        x = sign * perp / np.linalg.norm(perp)
    y = np.cross(z_last, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z_last], 1)
    T[:3, 3] = foot
    return T


def _learned_sign(dh: np.ndarray, types: str) -> float:
    """+1 / -1: the learned frame n-1's x against z_{n-2} x z_{n-1} (or the parallel axes' offset)."""
    n = dh.shape[0]
    if n < 2:
        raise DVSError("--flange-from needs a chain of at least 2 joints")
    a, alpha = dh[n - 2, 2], dh[n - 2, 3]
    if abs(np.sin(alpha)) > 1e-9:
        return float(np.sign(np.sin(alpha)))
    return float(np.sign(a)) if a != 0 else 1.0


def flange_from_chain(chain: UrdfChain, dh: np.ndarray, types: str) -> np.ndarray:
    """T_ee_flange (4, 4): the URDF tip link in the learned end-effector frame, both built on the last two axes
    at q = 0 (the learned last row is zero, so its q_n = 0 is the encoder's)."""
    js = chain.joints
    if len(js) < 2:
        raise DVSError(f"--flange-from: the URDF chain to {chain.tip!r} has fewer than 2 movable joints")
    frames, T_root_tip = chain.frames(np.zeros(len(js)))
    lines = []
    for j, T in zip(js[-2:], frames[-2:]):
        lines.append((T[:3, 3], T[:3, :3] @ (j.axis / np.linalg.norm(j.axis))))
    F = _normal_frame(lines[0][0], lines[0][1], lines[1][0], lines[1][1], _learned_sign(dh, types))
    return np_inv(F) @ T_root_tip


# ---------------------------------------------------------------------------------------------------
# file texts


def _r(x) -> str:
    return repr(float(x))


def _list(v) -> str:
    return "[" + ", ".join(_r(x) for x in np.ravel(v)) + "]"


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()  # scipy: [x, y, z, w]


def camera_info_yaml(cal: MetricCalibration, k: int) -> str:
    """ROS camera_info YAML (camera_calibration_parsers' keys) for camera k; width/height 0 when unknown."""
    fx, fy, cx, cy = cal.K[k]
    w, h = (0, 0) if cal.image_size is None else (int(round(cal.image_size[k, 0])), int(round(cal.image_size[k, 1])))
    dist_model, coef = cal.distortion[k]
    Km = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    Pm = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return "\n".join([
        f"image_width: {w}", f"image_height: {h}", f"camera_name: camera_{k}",
        "camera_matrix:", "  rows: 3", "  cols: 3", f"  data: {_list(Km)}",
        f"distortion_model: {dist_model}",
        "distortion_coefficients:", "  rows: 1", f"  cols: {len(coef)}", f"  data: {_list(coef)}",
        "rectification_matrix:", "  rows: 3", "  cols: 3", f"  data: {_list(np.eye(3))}",
        "projection_matrix:", "  rows: 3", "  cols: 4", f"  data: {_list(Pm)}", ""])


def extrinsics_yaml(cal: MetricCalibration, base_frame: str = "base_link") -> str:
    lines = ["# each camera's optical frame (REP-103: z forward, x right, y down) in the robot base frame (a camera",
             "# on the hand: in the flange frame); translation [x, y, z] metres, rotation quaternion [x, y, z, w];",
             "# written by dvs export",
             f"base_frame: {base_frame}", f"metres_per_model_unit: {_r(cal.scale)}", "cameras:"]
    assert cal.T_flange_cam is not None
    for k in range(cal.c):
        hand = cal.camera_mount[k] == "H"
        T = cal.T_flange_cam[k] if hand else cal.T_base_cam[k]
        lines += [f"  - name: camera_{k}", f"    parent_frame: {'flange' if hand else base_frame}",
                  f"    child_frame: camera_{k}_optical_frame",
                  f"    translation: {_list(T[:3, 3])}", f"    rotation: {_list(_quat_xyzw(T[:3, :3]))}"]
    return "\n".join(lines) + "\n"


def markers_yaml(cal: MetricCalibration) -> str:
    world = set(cal.feature_mount) == {"W"}
    lines = ["# marker corners in the flange frame (world-fixed markers: in base_link), metres; corners per marker",
             "# in ArUco order (top-left, top-right, bottom-right, bottom-left), markers in id order",
             f"frame: {'base_link' if world else 'flange'}", "markers:"]
    for k in range(cal.p_flange.shape[0] // 4):
        lines += [f"  - index: {k}", f"    frame: {'base_link' if cal.feature_mount[4 * k] == 'W' else 'flange'}",
                  "    corners:"]
        lines += [f"      - {_list(cal.p_flange[4 * k + j])}" for j in range(4)]
    if cal.p_flange.shape[0] % 4:
        lines += ["features:"] + [f"  - {_list(p)}" for p in cal.p_flange]
    return "\n".join(lines) + "\n"


def handeye_yaml(cal: MetricCalibration, k: int, base_frame: str = "base_link") -> str:
    """easy_handeye-style: eye on base, the pose of camera k's optical frame in the robot base frame; eye on hand
    (a hand camera), its pose in the flange frame."""
    assert cal.T_flange_cam is not None
    hand = cal.camera_mount[k] == "H"
    T = cal.T_flange_cam[k] if hand else cal.T_base_cam[k]
    x, y, z, w = _quat_xyzw(T[:3, :3])
    t = T[:3, 3]
    return "\n".join([
        f"eye_on_hand: {'true' if hand else 'false'}", f"robot_base_frame: {base_frame}",
        "robot_effector_frame: flange",
        f"tracking_base_frame: camera_{k}_optical_frame", "tracking_marker_frame: marker_0",
        "transformation:", f"  qw: {_r(w)}", f"  qx: {_r(x)}", f"  qy: {_r(y)}", f"  qz: {_r(z)}",
        f"  x: {_r(t[0])}", f"  y: {_r(t[1])}", f"  z: {_r(t[2])}", ""])


def _origin(T: np.ndarray) -> str:
    rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
    return f'<origin xyz="{" ".join(_r(v) for v in T[:3, 3])}" rpy="{" ".join(_r(v) for v in rpy)}"/>'


def _link(name: str) -> list[str]:
    # a tiny inertia: simulators need one to load a movable link; the chain is kinematic only
    return [f'  <link name="{name}"><inertial><mass value="0.001"/>'
            '<inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/></inertial></link>']


def _fixed(name: str, parent: str, child: str, origin: str) -> list[str]:
    return [f'  <joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>{origin}</joint>']


def urdf_text(cal: MetricCalibration, robot_name: str = "dvs_robot", prismatic_range: float = 1.0) -> str:
    """The learned chain as URDF. DH row i becomes a moving joint ``joint_<i+1>`` (origin: Tz(d) Rz(theta0),
    axis z, so that it is Rz(theta0 + q) Tz(d), or Rz(theta0) Tz(d0 + q) when prismatic) and a fixed joint to
    ``link_<i+1>`` (Tx(a) Rx(alpha)). Revolute joints without known limits are ``continuous``; prismatic ones
    without known limits get +-``prismatic_range`` m. Then dvs_ee -> flange -> one frame per marker corner."""
    L = ['<?xml version="1.0"?>', f'<robot name="{robot_name}">',
         "  <!-- written by dvs export: the learned kinematic chain in metres (see docs/export.md) -->"]
    for name in ["base_link", "dvs_base"]:
        L += _link(name)
    L += _fixed("base_link_to_dvs_base", "base_link", "dvs_base", _origin(cal.T_base_dvs))
    parent = "dvs_base"
    for i in range(cal.n):
        th, d, a, al = cal.dh[i]
        mid, child = f"joint_{i + 1}_frame", ("dvs_ee" if i == cal.n - 1 else f"link_{i + 1}")
        L += _link(mid) + _link(child)
        prism = cal.joint_types[i] == "P"
        lim = cal.limits[i] if cal.limits is not None else None
        kind = "prismatic" if prism else ("revolute" if lim is not None else "continuous")
        if prism and lim is None:
            lim = (-prismatic_range, prismatic_range)
        limit = "" if lim is None else (f'<limit lower="{_r(lim[0])}" upper="{_r(lim[1])}" effort="100.0" '
                                        'velocity="1.0"/>')
        L += [f'  <joint name="joint_{i + 1}" type="{kind}"><parent link="{parent}"/><child link="{mid}"/>'
              f'<origin xyz="0.0 0.0 {_r(d)}" rpy="0.0 0.0 {_r(th)}"/><axis xyz="0 0 1"/>{limit}</joint>']
        L += _fixed(f"joint_{i + 1}_dh", mid, child, f'<origin xyz="{_r(a)} 0.0 0.0" rpy="{_r(al)} 0.0 0.0"/>')
        parent = child
    L += _link("flange") + _fixed("dvs_ee_to_flange", "dvs_ee", "flange", _origin(cal.T_ee_flange))
    assert cal.T_flange_cam is not None
    for k in range(cal.c):
        if cal.camera_mount[k] == "H":  # a hand camera rides on the flange: its optical frame is part of the robot
            name = f"camera_{k}_optical_frame"
            L += _link(name) + _fixed(f"flange_to_{name}", "flange", name, _origin(cal.T_flange_cam[k]))
    for k in range(cal.p_flange.shape[0]):
        name = f"marker_{k // 4}_corner_{k % 4}" if cal.p_flange.shape[0] % 4 == 0 else f"feature_{k}"
        parent = "base_link" if cal.feature_mount[k] == "W" else "flange"
        L += _link(name)
        L += _fixed(f"{parent}_to_{name}", parent, name,
                    f'<origin xyz="{" ".join(_r(v) for v in cal.p_flange[k])}" rpy="0.0 0.0 0.0"/>')
    return "\n".join(L + ["</robot>", ""])


def export_files(cal: MetricCalibration) -> dict[str, str]:
    """File name -> text of every exported file."""
    files = {f"camera_{k}.yaml": camera_info_yaml(cal, k) for k in range(cal.c)}
    files["extrinsics.yaml"] = extrinsics_yaml(cal)
    files["robot.urdf"] = urdf_text(cal)
    files["markers.yaml"] = markers_yaml(cal)
    files.update({f"handeye_camera_{k}.yaml": handeye_yaml(cal, k) for k in range(cal.c)})
    return files


# ---------------------------------------------------------------------------------------------------
# writing a folder all or nothing


MARK = ".dvs-export"


def write_dir_atomic(path: str, files: dict[str, str]) -> None:
    """Write ``files`` (name -> text) as the folder ``path``, all or nothing: they are written to a temporary
    folder beside it, which is then renamed onto ``path``. An existing ``path`` must be empty or an earlier
    export (it holds the marker file ``.dvs-export``); it is replaced as a whole."""
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise DVSError(f"--out {path}: folder {parent} does not exist")
    if os.path.exists(path):
        if not os.path.isdir(path):
            raise DVSError(f"--out {path} exists and is not a folder")
        if os.listdir(path) and not os.path.exists(os.path.join(path, MARK)):
            raise DVSError(f"--out {path} exists and holds files that are not a dvs export; choose another folder")
    tmp = tempfile.mkdtemp(dir=parent, prefix=".tmp-export-")
    old = None
    try:
        for name, text in {**files, MARK: "written by dvs export\n"}.items():
            with open(os.path.join(tmp, name), "w") as f:
                f.write(text)
        if os.path.exists(path):
            old = tempfile.mkdtemp(dir=parent, prefix=".old-export-")
            os.rmdir(old)
            os.rename(path, old)
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not os.path.exists(path):
            os.rename(old, path)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def export_model(model: DVSModel, out_dir: str, marker_size: float | None = None, base_height: float = 0.0,
                 flange_urdf: str | None = None) -> MetricCalibration:
    """Compute the metric calibration and write every file to ``out_dir`` (all or nothing)."""
    cal = metric_calibration(model, marker_size, base_height, flange_urdf)
    write_dir_atomic(out_dir, export_files(cal))
    return cal
