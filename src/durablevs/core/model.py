"""The structured generative model: joints -> kinematics -> pose -> feature structure -> cameras -> pixels.

Index letters used in every shape below: T samples, n joints, m features, c cameras.

Each stage is a pure function on tensors (used directly by the solvers, which differentiate through
them with forward-mode autodiff) plus a thin ``nn.Module`` that holds the stage's parameters:

=================  ==============================================  ==============================
stage              function                                        parameters
=================  ==============================================  ==============================
Kinematics         ``fk(q, T_world_base, dh) -> T_world_ee``         base pose (6), DH table (n, 4)
FeatureStructure   ``structure(T_world_ee, p_ee) -> p_world``       p_ee (m, 3)
Cameras            ``cameras(p_world, K, T_cam_world, dist) -> uv`` K (c, 4), T_cam_world (c, 6),
                                                                   distortion (c, 8) (a buffer)
=================  ==============================================  ==============================

Lens distortion: each camera has OpenCV's 8 coefficients [k1, k2, p1, p2, k3, k4, k5, k6] and a model name
(``none``, ``radial``, ``plumb_bob``, ``rational``: ``core.geometry.DIST_MODELS``, which of the 8 it frees).
Every stage function takes ``dist`` (c, 8) or None; None (what ``DVSModel.params`` gives when every camera is
``none``) takes the plain pinhole path, exactly as fast as a model without distortion.

The DH table columns are ``[theta_offset, d, a, alpha]`` (standard DH, radians / model units). Each row is a
revolute joint (``R``: theta = theta_offset + q, q in radians) or a prismatic one (``P``: d = d_offset + q, q in
metres, theta constant); ``joint_types`` is a string of n letters (None = all ``R``). A model with a prismatic
joint is metric: one model unit is one metre (a slide of q moves the chain by q model units).
Rotations are stored as rotation vectors so that the model file holds exactly 6 + 4n + 3m + 10c numbers.

Gauge (see README "Gauge"): the learned model is defined only up to a similarity of the world and a
few trades between the base, the first and last DH rows and the feature structure. We fix:

* world frame = robot base frame: ``T_world_base`` is the identity (kept as a parameter so that models
  in other gauges, e.g. a user's metric calibration, load too);
* ``theta_offset_1 = d_1 = 0``: a rotation about / translation along the first joint axis is the same
  as moving the base;
* the whole last DH row is zero: everything rigid after the last joint rotation is absorbed by the
  feature structure, so the end-effector frame is "frame n-1 turned by q_n";
* scale: the distance from the world origin to the optical centre of camera 0 is 1 model unit (all-revolute
  arms; with a prismatic joint the slide's metres set the scale instead).

Prismatic rows add their own trades; see ``durablevs.core.gauge.dh_free_mask``.

Mounts (issue 20, ``durablevs.core.mounts``): ``camera_mount`` (c letters, ``W`` world / ``H`` hand) and
``feature_mount`` (m letters, ``E`` end effector / ``W`` world), None = the classic rig (every camera fixed, every
feature on the end effector; the functions below then take exactly the old path). The arrays keep their shapes:
row j of ``p_ee`` is in the world frame for a ``W`` feature, row k of ``T_cam_world`` is T_cam_ee for an ``H``
camera. With a hand camera 0 the scale gauge is the distance from the world origin to the centroid of the
world-fixed features (``GAUGE_HAND``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from durablevs.core.errors import DVSError
from durablevs.core.geometry import (
    DIST_MODELS,
    N_DIST,
    dh_transform,
    make_T,
    matrix_from_rotvec,
    project,
    project_distorted,
    rotvec_from_matrix,
    so3_exp,
    transform_points,
)
from durablevs.core.joint_types import parse_joint_types
from durablevs.core.mounts import hand_cameras, parse_camera_mount, parse_feature_mount, world_features

Tensor = torch.Tensor
DTYPE = torch.float64

GAUGE = "base-identity/theta1-d1-zero/last-row-zero/cam0-distance-1"
GAUGE_HAND = "base-identity/theta1-d1-zero/last-row-zero/world-features-distance-1"  # camera 0 on the hand


# ---------------------------------------------------------------------------------------------------
# pure stage functions


def check_joint_types(joint_types, n: int) -> str | None:
    """``joint_types`` (str of n letters R/P, or None) -> the upper-case string, None when all revolute (the
    default); DVSError naming ``joint_types`` otherwise (``core.joint_types.parse_joint_types``)."""
    if joint_types is None:
        return None
    s = parse_joint_types(joint_types, n)
    return s if "P" in s else None


def prismatic_mask(joint_types: str | None, n: int) -> np.ndarray:
    """(n,) bool, True for the prismatic joints of ``joint_types`` (None: all revolute)."""
    return np.array([t == "P" for t in joint_types]) if joint_types else np.zeros(n, bool)


def link_transforms(q: Tensor, dh: Tensor, joint_types: str | None = None) -> Tensor:
    """q (..., n), dh (n, 4), joint_types (n letters or None) -> the DH link transforms (..., n, 4, 4).

    Revolute row: theta = theta_offset + q; prismatic row: d = d_offset + q (theta_offset constant)."""
    if not joint_types or "P" not in joint_types:
        return dh_transform(q + dh[:, 0], dh[:, 1], dh[:, 2], dh[:, 3])
    pm = torch.as_tensor(prismatic_mask(joint_types, dh.shape[0]), dtype=dh.dtype)
    return dh_transform(dh[:, 0] + q * (1.0 - pm), dh[:, 1] + q * pm, dh[:, 2], dh[:, 3])


def fk(q: Tensor, T_world_base: Tensor, dh: Tensor, joint_types: str | None = None) -> Tensor:
    """Forward kinematics. q (..., n), T_world_base (4, 4), dh (n, 4), joint_types (n letters R/P or None: all
    R) -> T_world_ee (..., 4, 4)."""
    L = link_transforms(q, dh, joint_types)  # (..., n, 4, 4)
    T = T_world_base.expand(q.shape[:-1] + (4, 4))
    for i in range(dh.shape[0]):
        T = T @ L[..., i, :, :]
    return T


def fk_frames(q: Tensor, T_world_base: Tensor, dh: Tensor, joint_types: str | None = None) -> Tensor:
    """All link frames: (..., n+1, 4, 4), frame 0 is the base, frame n the end-effector."""
    L = link_transforms(q, dh, joint_types)
    T = T_world_base.expand(q.shape[:-1] + (4, 4))
    out = [T]
    for i in range(dh.shape[0]):
        T = T @ L[..., i, :, :]
        out.append(T)
    return torch.stack(out, -3)


def structure(T_world_ee: Tensor, p_ee: Tensor, feature_mount: str | None = None) -> Tensor:
    """Feature positions in the world. T_world_ee (..., 4, 4), p_ee (m, 3) -> p_world (..., m, 3).
    ``feature_mount`` (m letters E/W or None): the rows of a ``W`` feature are world points already."""
    p = transform_points(T_world_ee, p_ee)
    if feature_mount is None:
        return p
    wf = torch.as_tensor(world_features(feature_mount, p_ee.shape[0]))
    return torch.where(wf[:, None], p_ee.expand_as(p), p)


def rigid_inverse(T: Tensor) -> Tensor:
    """T (..., 4, 4) rigid -> its inverse (..., 4, 4): [R^T, -R^T t]."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    top = torch.cat([Rt, -(Rt @ T[..., :3, 3:])], -1)
    return torch.cat([top, T[..., 3:, :]], -2)


def camera_extrinsics(T_world_ee: Tensor, T_cam_mount: Tensor, camera_mount: str | None) -> Tensor:
    """Each camera's T_cam_world at each pose: T_world_ee (..., 4, 4), T_cam_mount (c, 4, 4) (T_cam_world of a
    ``W`` camera, T_cam_ee of an ``H`` one) -> (..., c, 4, 4)."""
    c = T_cam_mount.shape[0]
    T = T_cam_mount.expand(T_world_ee.shape[:-2] + (c, 4, 4))
    if camera_mount is None:
        return T
    hc = torch.as_tensor(hand_cameras(camera_mount, c))
    moving = T_cam_mount @ rigid_inverse(T_world_ee)[..., None, :, :]  # (..., c, 4, 4)
    return torch.where(hc[:, None, None], moving, T)


def cameras_mounted(T_world_ee: Tensor, p_ee: Tensor, K: Tensor, T_cam_mount: Tensor, dist: Tensor | None,
                    camera_mount: str | None, feature_mount: str | None) -> tuple[Tensor, Tensor, Tensor]:
    """The camera stage of a rig with mounts: T_world_ee (..., 4, 4), p_ee (m, 3), K (c, 4), T_cam_mount (c, 4, 4),
    dist (c, 8) or None -> uv (..., c, m, 2), in_front (..., c, m), depth (..., c, m) (as ``cameras``)."""
    p = structure(T_world_ee, p_ee, feature_mount)[..., None, :, :]  # (..., 1, m, 3)
    T = camera_extrinsics(T_world_ee, T_cam_mount, camera_mount)  # (..., c, 4, 4)
    p_cam = p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]  # (..., c, m, 3)
    if dist is None:
        uv, front = project(K[:, None, :], p_cam)
    else:
        uv, front = project_distorted(K[:, None, :], dist[:, None, :], p_cam)
    return uv, front, p_cam[..., 2]


def cameras(p_world: Tensor, K: Tensor, T_cam_world: Tensor, dist: Tensor | None = None
            ) -> tuple[Tensor, Tensor, Tensor]:
    """Project world points into every camera.

    p_world (..., m, 3), K (c, 4) [fx, fy, cx, cy], T_cam_world (c, 4, 4), dist (c, 8) OpenCV coefficients
    or None (pinhole) -> uv (..., c, m, 2), in_front (..., c, m) bool, depth (..., c, m).
    """
    p = p_world[..., None, :, :]  # (..., 1, m, 3)
    p_cam = p @ T_cam_world[:, :3, :3].transpose(-1, -2) + T_cam_world[:, None, :3, 3]  # (..., c, m, 3)
    if dist is None:
        uv, front = project(K[:, None, :], p_cam)
    else:
        uv, front = project_distorted(K[:, None, :], dist[:, None, :], p_cam)
    return uv, front, p_cam[..., 2]


def predict(q: Tensor, T_world_base: Tensor, dh: Tensor, p_ee: Tensor, K: Tensor, T_cam_world: Tensor,
            joint_types: str | None = None, dist: Tensor | None = None, camera_mount: str | None = None,
            feature_mount: str | None = None):
    """Full model: q (..., n) -> uv (..., c, m, 2), in_front (..., c, m), depth (..., c, m).
    dist (c, 8) or None (pinhole); ``camera_mount`` / ``feature_mount`` (``core.mounts``; None: the classic rig).
    With mounts, row k of T_cam_world is T_cam_ee for a hand camera and row j of p_ee a world point for a world
    feature."""
    T_world_ee = fk(q, T_world_base, dh, joint_types)
    if camera_mount is None and feature_mount is None:
        return cameras(structure(T_world_ee, p_ee), K, T_cam_world, dist)
    return cameras_mounted(T_world_ee, p_ee, K, T_cam_world, dist, camera_mount, feature_mount)


def check_dist_models(models, c: int) -> list[str]:
    """Per-camera distortion model names (None: all ``none``) -> a list of c names; DVSError otherwise."""
    if models is None:
        return ["none"] * c
    out = [str(x) for x in models]
    if len(out) != c or any(x not in DIST_MODELS for x in out):
        raise DVSError(f"distortion models must be {c} names out of {', '.join(DIST_MODELS)}, found {out}")
    return out


# ---------------------------------------------------------------------------------------------------
# modules


def _p(x) -> nn.Parameter:
    return nn.Parameter(torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=DTYPE).clone())


class Kinematics(nn.Module):
    """K_R: joints -> end-effector pose. Parameters: base pose (rotvec 3 + translation 3), DH (n, 4).
    ``joint_types``: n letters R/P (None or all R: revolute arm; stored as None)."""

    def __init__(self, dh, base_rotvec=(0.0, 0.0, 0.0), base_trans=(0.0, 0.0, 0.0), joint_types: str | None = None):
        super().__init__()
        self.dh = _p(dh)
        self.base_rotvec = _p(base_rotvec)
        self.base_trans = _p(base_trans)
        self.joint_types = check_joint_types(joint_types, self.dh.shape[0])

    @property
    def types(self) -> str:
        """The joint types, n letters (all ``R`` for a revolute arm)."""
        return self.joint_types or "R" * self.n

    @property
    def n(self) -> int:
        return self.dh.shape[0]

    def T_world_base(self) -> Tensor:
        return make_T(so3_exp(self.base_rotvec), self.base_trans)

    def forward(self, q: Tensor) -> Tensor:
        """q (..., n) -> T_world_ee (..., 4, 4)."""
        return fk(q, self.T_world_base(), self.dh, self.joint_types)


class FeatureStructure(nn.Module):
    """S_F: end-effector pose -> feature positions. Parameter p_ee (m, 3), features in the ee frame (a row whose
    ``mount`` letter is ``W``: that feature in the world frame). ``mount``: m letters E/W, None = all ``E``."""

    def __init__(self, p_ee, mount: str | None = None):
        super().__init__()
        self.p_ee = _p(p_ee)
        self.mount = parse_feature_mount(mount, self.p_ee.shape[0])

    @property
    def m(self) -> int:
        return self.p_ee.shape[0]

    def forward(self, T_world_ee: Tensor) -> Tensor:
        """T_world_ee (..., 4, 4) -> p_world (..., m, 3)."""
        return structure(T_world_ee, self.p_ee, self.mount)


class Cameras(nn.Module):
    """C_V: world points -> pixels in c cameras. Parameters K (c, 4), T_cam_world (rotvec + t); the buffer
    ``distortion`` (c, 8) (OpenCV order k1, k2, p1, p2, k3, k4, k5, k6; zeros: pinhole) and ``dist_models``
    (c names, ``core.geometry.DIST_MODELS``). A buffer, not a parameter: ``num_parameters`` stays the pinhole
    count, the model file records the coefficients of the cameras that have them."""

    def __init__(self, K, rotvec, trans, distortion=None, dist_models=None, mount: str | None = None):
        super().__init__()
        self.K = _p(K)
        self.rotvec = _p(rotvec)
        self.trans = _p(trans)
        c = self.K.shape[0]
        # c letters W/H (None: all fixed); for an H camera rotvec / trans hold T_cam_ee
        self.mount = parse_camera_mount(mount, c)
        d = np.zeros((c, N_DIST)) if distortion is None else np.asarray(distortion, dtype=np.float64)
        if d.shape != (c, N_DIST):
            raise DVSError(f"camera distortion must have shape ({c}, {N_DIST}), found {d.shape}")
        self.register_buffer("distortion", torch.as_tensor(d, dtype=DTYPE).clone())
        self.dist_models = check_dist_models(dist_models, c)
        if distortion is not None and dist_models is None:  # coefficients without names: the smallest model
            self.dist_models = [smallest_dist_model(row) for row in d]

    def dist_or_none(self) -> Tensor | None:
        """(c, 8) coefficients, or None when no camera has any (the pinhole fast path)."""
        d = self.get_buffer("distortion")
        return d if bool(d.any()) else None

    @property
    def c(self) -> int:
        return self.K.shape[0]

    def T_cam_world(self) -> Tensor:
        return make_T(so3_exp(self.rotvec), self.trans)

    def forward(self, p_world: Tensor):
        """p_world (..., m, 3) -> uv (..., c, m, 2), in_front (..., c, m), depth (..., c, m)."""
        return cameras(p_world, self.K, self.T_cam_world(), self.dist_or_none())


def smallest_dist_model(d) -> str:
    """(8,) coefficients -> the smallest model of ``DIST_MODEL_ORDER`` whose free set holds every nonzero one."""
    nz = set(np.flatnonzero(np.asarray(d)).tolist())
    for name in ("none", "radial", "plumb_bob", "rational"):
        if nz <= set(DIST_MODELS[name]):
            return name
    return "rational"


@dataclass
class Params:
    """Plain-tensor view of every parameter, as the solvers use them (rotations as matrices).
    ``joint_types``: n letters R/P, or None for a revolute arm (not a tensor; not in ``astuple``)."""

    T_world_base: Tensor  # (4, 4)
    dh: Tensor  # (n, 4)
    p_ee: Tensor  # (m, 3)
    K: Tensor  # (c, 4)
    T_cam_world: Tensor  # (c, 4, 4); row k is T_cam_ee for a hand camera (``camera_mount``)
    joint_types: str | None = None
    dist: Tensor | None = None  # (c, 8) OpenCV coefficients, None: every camera a pinhole (not in ``astuple``)
    dist_models: list | None = None  # c names (``core.geometry.DIST_MODELS``), None: all "none"
    camera_mount: str | None = None  # c letters W/H (``core.mounts``), None: every camera fixed in the world
    feature_mount: str | None = None  # m letters E/W, None: every feature on the end effector

    @property
    def mounted(self) -> bool:
        """True when some camera is on the hand or some feature in the world."""
        return self.camera_mount is not None or self.feature_mount is not None

    def clone(self) -> Params:
        Tb, dh, p_ee, K, Tc = (x.detach().clone() for x in self.astuple())
        return Params(Tb, dh, p_ee, K, Tc, self.joint_types,
                      None if self.dist is None else self.dist.detach().clone(),
                      None if self.dist_models is None else list(self.dist_models), self.camera_mount,
                      self.feature_mount)

    def astuple(self):
        return (self.T_world_base, self.dh, self.p_ee, self.K, self.T_cam_world)


class DVSModel(nn.Module):
    """The composition C_V(S_F(K_R(q))). ``forward(q (..., n)) -> uv (..., c, m, 2), visible (..., c, m)``."""

    def __init__(self, kinematics: Kinematics, features: FeatureStructure, cams: Cameras, gauge: str = GAUGE,
                 image_size=None, meta: dict | None = None):
        super().__init__()
        self.kinematics = kinematics
        self.features = features
        self.cameras = cams
        self.gauge = gauge
        self.image_size = None if image_size is None else np.asarray(image_size, dtype=np.float64)
        self.meta = dict(meta or {})

    # sizes
    n = property(lambda self: self.kinematics.n)
    m = property(lambda self: self.features.m)
    c = property(lambda self: self.cameras.c)
    joint_types = property(lambda self: self.kinematics.joint_types, doc="n letters R/P, or None (all revolute)")
    camera_mount = property(lambda self: self.cameras.mount, doc="c letters W/H, or None (every camera fixed)")
    feature_mount = property(lambda self: self.features.mount, doc="m letters E/W, or None (every feature on the ee)")
    mounted = property(lambda self: self.cameras.mount is not None or self.features.mount is not None,
                       doc="True when some camera is on the hand or some feature in the world")

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, q: Tensor):
        if not self.mounted:
            uv, front, _ = self.cameras(self.features(self.kinematics(q)))
            return uv, front
        c = self.cameras
        uv, front, _ = cameras_mounted(self.kinematics(q), self.features.p_ee, c.K, c.T_cam_world(), c.dist_or_none(),
                                       c.mount, self.features.mount)
        return uv, front

    @torch.no_grad()
    def predict_np(self, q: np.ndarray) -> np.ndarray:
        """q (T, n) -> uv (T, c, m, 2) with NaN where the point is behind the camera."""
        uv, front = self(torch.as_tensor(np.asarray(q, dtype=np.float64)))
        uv = uv.clone()
        uv[~front] = float("nan")
        return uv.numpy()

    # conversion to / from the solver's plain tensors
    def params(self) -> Params:
        with torch.no_grad():
            return Params(
                self.kinematics.T_world_base().clone(),
                self.kinematics.dh.detach().clone(),
                self.features.p_ee.detach().clone(),
                self.cameras.K.detach().clone(),
                self.cameras.T_cam_world().clone(),
                joint_types=self.kinematics.joint_types,
                dist=None if (d := self.cameras.dist_or_none()) is None else d.clone(),
                dist_models=None if set(self.cameras.dist_models) == {"none"} else list(self.cameras.dist_models),
                camera_mount=self.cameras.mount,
                feature_mount=self.features.mount,
            )

    @classmethod
    def from_params(cls, P: Params, gauge: str = GAUGE, image_size=None, meta=None) -> DVSModel:
        Tb = P.T_world_base.detach().numpy()
        Tc = P.T_cam_world.detach().numpy()
        kin = Kinematics(P.dh.detach().numpy(), rotvec_from_matrix(Tb[:3, :3]), Tb[:3, 3], P.joint_types)
        feat = FeatureStructure(P.p_ee.detach().numpy(), getattr(P, "feature_mount", None))
        dist = getattr(P, "dist", None)
        cams = Cameras(P.K.detach().numpy(), rotvec_from_matrix(Tc[:, :3, :3]), Tc[:, :3, 3],
                       None if dist is None else dist.detach().numpy(), getattr(P, "dist_models", None),
                       getattr(P, "camera_mount", None))
        return cls(kin, feat, cams, gauge=gauge, image_size=image_size, meta=meta)

    @classmethod
    def from_arrays(cls, T_world_base, dh, p_ee, K, T_cam_world, joint_types: str | None = None, dist=None,
                    dist_models=None, camera_mount: str | None = None, feature_mount: str | None = None,
                    **kw) -> DVSModel:
        """Plain arrays -> DVSModel; ``dist`` (c, 8) or (c, 5) OpenCV coefficients (None: pinhole);
        ``camera_mount`` / ``feature_mount`` as ``core.mounts`` (rows of T_cam_world / p_ee in the mount's frame)."""
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
        d = None if dist is None else t(pad_distortion(dist, np.shape(K)[0]))
        cm = parse_camera_mount(camera_mount, np.shape(K)[0])
        fm = parse_feature_mount(feature_mount, np.shape(p_ee)[0])
        if cm is not None and cm[0] == "H" and kw.get("gauge") is None:
            kw["gauge"] = GAUGE_HAND
        return cls.from_params(Params(t(T_world_base), t(dh), t(p_ee), t(K), t(T_cam_world), joint_types, d,
                                      dist_models, cm, fm), **kw)


def pad_distortion(dist, c: int) -> np.ndarray:
    """(c, 4|5|8) OpenCV coefficients (plumb_bob's 5, or rational's 8) -> (c, 8) with zeros appended."""
    d = np.asarray(dist, dtype=np.float64)
    if d.ndim != 2 or d.shape[0] != c or d.shape[1] not in (4, 5, 8):
        raise DVSError(f"distortion must have shape ({c}, 5) or ({c}, 8), found {d.shape}")
    return np.concatenate([d, np.zeros((c, N_DIST - d.shape[1]))], 1)


def T_from_rotvec_np(rotvec, trans) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotvec(np.asarray(rotvec, float))
    T[:3, 3] = trans
    return T
