"""The one numpy kernel of the model: joints -> DH kinematics -> end-effector pose -> features -> pixels.

Index letters: B independent problems (targets x starts) on the leading axis, n joints, m features, c cameras.
Everything is float64. Inference, control, online detection and the benchmark call these functions; the torch
model (``durablevs.core.model``) is tested against them.

Analytic Jacobians:

* kinematics: for revolute joint i (axis z_{i-1}, origin o_{i-1} of DH frame i-1), a point p fixed to the
  end effector moves with  dp/dq_i = z_{i-1} x (p - o_{i-1})  (the geometric Jacobian, Spong eq. 4.52); for a
  prismatic joint (d_i = d_offset + q_i) dp/dq_i = z_{i-1}, and the joint adds nothing to the angular velocity;
* pose: T <- T exp(delta), delta = [rho, phi] (``durablevs.core.geometry.se3_exp``):
  dp/drho = R, dp/dphi = -R [p_ee]_x;
* pinhole: with P = K [R | t] (3, 4) and h = P p_h = (Z u, Z v, Z): d(u, v)/d p = (P[:2, :3] - (u, v) P[2, :3]) / Z;
* distorted camera (OpenCV, ``core.geometry.distortion_terms``): with Y = [R | t] p_h, (x, y) = Y[:2] / Z and
  D = d(xd, yd)/d(x, y): d(u, v)/d p = diag(fx, fy) D [[1, 0, -x], [0, 1, -y]] R / Z. A model whose cameras all
  have zero distortion (``ModelArrays.dist`` None) takes the pinhole lines above, unchanged.

A motion of the end effector is written as the 3x4 top of a twist matrix xi (p_dot = xi p_h, p_h = [p, 1]):
for revolute joint i, xi_i = [[z]x, -[z]x o] with z, o the axis and origin of DH frame i-1; for a prismatic one
xi_i = [0, z]. A pixel coordinate whose
gradient with respect to the world point is a (3,) then has d(pixel)/d(motion) = vec(a p_h^T) . vec(xi), so a
whole Jacobian is one matrix product (R, 12) @ (12, k): no per-joint or per-point loop.

Kinematics without cameras (a datasheet arm): ``ModelArrays.kinematics_only(T_world_base, dh)``, then
``fk``, ``fk_frames`` and ``geometric_jacobian``.

Mounts (``core.mounts``; ``ModelArrays.mounted``): a hand camera's row of ``T_cam_world`` is T_cam_ee and a world
feature's row of ``p_ee`` a world point. Per pose the cameras' extrinsics are then ``camera_poses`` (B, c, 4, 4)
and every projection takes per-sample camera constants (``camera_constants``) in place of the fixed ones. The
Jacobian of a pair through a twist xi of the end effector is (feature moves) - (camera moves): for a hand camera
on a world point, p_cam = T_cam_ee inv(T_world_ee) p and d p_cam = T_cam_world(q) (-xi p_h), so the twist product
above takes the point with the sign ``core.mounts.motion_sign`` (+1, -1 or 0). A model without mounts takes the
fixed-camera lines, unchanged.

Why this module is long: it is the one numpy kernel of every query (inference, control, online detection,
benchmark); kinematics, projection (pinhole, distorted, mounted), their Jacobians and the closed-form pose's
constants share the precomputed arrays of ``ModelArrays`` and must stay in step.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import MIN_DEPTH, distortion_terms, np_inv
from durablevs.core.model import DVSModel, check_joint_types, prismatic_mask
from durablevs.core.mounts import hand_cameras, motion_sign, parse_camera_mount, parse_feature_mount, world_features


def _skew_map() -> np.ndarray:
    """E (3, 9) with ``(z @ E).reshape(3, 3) == skew(z)``."""
    E = np.zeros((3, 9))
    E[2, 1], E[1, 2], E[2, 3], E[0, 5], E[1, 6], E[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0
    return E


SKEW = _skew_map()  # (3, 9): (z @ SKEW).reshape(3, 3) = [z]x


@dataclass
class ModelArrays:
    """The parameters of a DVSModel as float64 numpy arrays, with the kernels' precomputed constants.

    T_world_base (4, 4), dh (n, 4) [theta_offset, d, a, alpha], p_ee (m, 3), K (c, 4) [fx, fy, cx, cy],
    T_cam_world (c, 4, 4), ``joint_types`` n letters R/P (None: all revolute). ``model`` keeps the DVSModel for
    the torch paths (None if built from arrays);
    ``image_size`` (c, 2) [width, height] if known; ``noise_sigma_px`` the learned pixel noise (per coordinate,
    ``model.meta["noise_sigma_px"]``) if the model records one.

    Public constants (read by inference and control): ``K_mat`` (c, 3, 3) intrinsic matrices, ``P`` (c, 3, 4)
    camera matrices K [R | t], ``P_stacked`` (3c, 4), ``T_world_cam`` (c, 4, 4), ``p_ee_h`` (m, 4) homogeneous
    features, ``G_pose`` (4, 7m) [p_h, E_k p_h] for the 6 body-twist generators E_k (pixels and their pose
    Jacobian from one product), ``dlt`` (``DLT`` or None) the constants of the closed-form multi-camera pose,
    ``uv_shape`` = (c, m, 2) one target's pixels, ``feature_radius`` the features' RMS distance from their
    centroid.
    """

    T_world_base: np.ndarray
    dh: np.ndarray
    p_ee: np.ndarray
    K: np.ndarray
    T_cam_world: np.ndarray
    model: object = None
    image_size: np.ndarray | None = None
    noise_sigma_px: float | None = None
    joint_types: str | None = None
    dist: np.ndarray | None = None  # (c, 8) OpenCV coefficients; None (or all zero): pinhole cameras
    camera_mount: str | None = None  # c letters W/H (``core.mounts``): an H row of T_cam_world is T_cam_ee
    feature_mount: str | None = None  # m letters E/W: a W row of p_ee is a world point

    def __post_init__(self):
        n = self.n
        self.camera_mount = parse_camera_mount(self.camera_mount, self.c)
        self.feature_mount = parse_feature_mount(self.feature_mount, self.m)
        self.mounted = self.camera_mount is not None or self.feature_mount is not None
        self.hand = hand_cameras(self.camera_mount, self.c)  # (c,) bool
        self.world_feature = world_features(self.feature_mount, self.m)  # (m,) bool
        self.motion = motion_sign(self.camera_mount, self.feature_mount, self.c, self.m)  # (c, m)
        if self.dist is not None:
            self.dist = np.asarray(self.dist, dtype=np.float64).reshape(self.c, 8)
            if not self.dist.any():
                self.dist = None
        # distorted cameras: the coefficients as 8 (c, 1) arrays (broadcast over (B, c, m)) and [R | t]^T
        self.dist_cols = None if self.dist is None else tuple(self.dist.T[:, :, None])
        self.RtT = np.ascontiguousarray(np.swapaxes(self.T_cam_world[:, :3, :], -1, -2))  # (c, 4, 3)
        self.Rc = self.T_cam_world[:, None, :3, :3].copy()  # (c, 1, 3, 3)
        self.joint_types = check_joint_types(self.joint_types, n)
        self.prismatic = prismatic_mask(self.joint_types, n)  # (n,) bool
        self.any_prismatic = bool(self.prismatic.any())
        self.revolute_f = (~self.prismatic).astype(np.float64)[:, None]  # (n, 1): multiplies q in theta
        ca, sa = np.cos(self.dh[:, 3]), np.sin(self.dh[:, 3])
        a, d = self.dh[:, 2], self.dh[:, 1]
        # DH link transform (Spong eq. 3.10) = M0 + cos(theta) Mc + sin(theta) Ms, theta = q + theta_offset
        Mc, Ms, M0 = np.zeros((n, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 4, 4))
        Mc[:, 0, 0], Mc[:, 0, 3], Mc[:, 1, 1], Mc[:, 1, 2] = 1.0, a, ca, -sa
        Ms[:, 0, 1], Ms[:, 0, 2], Ms[:, 1, 0], Ms[:, 1, 3] = -ca, sa, 1.0, a
        M0[:, 2, 1], M0[:, 2, 2], M0[:, 2, 3], M0[:, 3, 3] = sa, ca, d, 1.0
        self.link_cs = np.stack([Mc.reshape(n, 16), Ms.reshape(n, 16)], 1)[:, None]  # (n, 1, 2, 16)
        self.link_const = M0.reshape(n, 1, 1, 16)
        self.theta_off2 = np.stack([self.dh[:, 0], self.dh[:, 0] - np.pi / 2], -1)  # cos(x - pi/2) = sin(x)
        self.p_ee_h = np.concatenate([self.p_ee, np.ones((self.m, 1))], 1)  # (m, 4)
        Kmat = np.zeros((self.c, 3, 3))
        Kmat[:, 0, 0], Kmat[:, 1, 1], Kmat[:, 0, 2], Kmat[:, 1, 2], Kmat[:, 2, 2] = (
            self.K[:, 0], self.K[:, 1], self.K[:, 2], self.K[:, 3], 1.0)
        self.K_mat = Kmat
        P = Kmat @ self.T_cam_world[:, :3, :]  # (c, 3, 4) camera matrices K [R | t]
        self.P = P
        self.PT = np.ascontiguousarray(np.swapaxes(P, -1, -2))  # (c, 4, 3)
        self.P01 = P[:, None, :2, :3].copy()  # (c, 1, 2, 3)
        self.P2 = P[:, None, None, 2, :3].copy()  # (c, 1, 1, 3)
        self.fxy = self.K[:, None, :2].copy()  # (c, 1, 2)
        self.R2 = self.T_cam_world[:, None, None, 2, :3].copy()  # (c, 1, 1, 3)
        self.fixed_cams = CameraConstants(self.PT, self.P01, self.P2, self.RtT, self.Rc, self.R2)  # of every pose
        self.P_stacked = P.reshape(-1, 4)  # (3c, 4)
        self.T_world_cam = np_inv(self.T_cam_world) if self.c else np.zeros((0, 4, 4))  # (c, 4, 4)
        Ek = np.zeros((6, 4, 4))
        Ek[0, 0, 3] = Ek[1, 1, 3] = Ek[2, 2, 3] = 1.0
        Ek[3, 2, 1], Ek[3, 1, 2], Ek[4, 0, 2], Ek[4, 2, 0], Ek[5, 1, 0], Ek[5, 0, 1] = 1.0, -1.0, 1.0, -1.0, 1.0, -1.0
        G = np.concatenate([self.p_ee_h.T[None], Ek @ self.p_ee_h.T[None]], 0)  # (7, 4, m)
        self.G_pose = np.ascontiguousarray(G.transpose(1, 2, 0).reshape(4, self.m * 7))  # (4, 7m)
        self.uv_shape = (self.c, self.m, 2)
        # RMS distance of the features from their centroid (the scale of a 3-D feature residual; 0 if m = 0)
        self.feature_radius = float(np.sqrt(((self.p_ee - self.p_ee.mean(0)) ** 2).sum(-1).mean())) if self.m else 0.0

    n = property(lambda self: self.dh.shape[0])
    m = property(lambda self: self.p_ee.shape[0])
    c = property(lambda self: self.K.shape[0])

    @cached_property
    def dlt(self) -> DLT | None:
        """The constants of the closed-form multi-camera pose (``dlt_constants``), computed on first use; None for
        a model with mounts (its cameras are not all fixed on features that all ride on the end effector)."""
        return None if self.mounted else dlt_constants(self.p_ee, self.P)

    @classmethod
    def from_model(cls, model) -> ModelArrays:
        """A DVSModel (or ModelArrays, returned as it is) -> ModelArrays (a fraction of a ms)."""
        if isinstance(model, ModelArrays):
            return model
        if not hasattr(model, "params"):
            raise DVSError(f"inference needs a durablevs model (DVSModel), found {type(model).__name__}; neural "
                           "baselines have no structured inverse")
        sigma = (getattr(model, "meta", None) or {}).get("noise_sigma_px")
        return cls.from_params(model.params(), model=model, image_size=getattr(model, "image_size", None),
                               noise_sigma_px=None if sigma is None else float(sigma))  # types: from params

    @classmethod
    def from_params(cls, P, **kw) -> ModelArrays:
        """The solvers' plain tensors (``durablevs.core.model.Params``: T_world_base (4, 4), dh (n, 4),
        p_ee (m, 3), K (c, 4), T_cam_world (c, 4, 4), joint_types) -> ModelArrays (float64 copies; ``kw``:
        ``model``, ``image_size``, ``noise_sigma_px``). About 0.1 ms: prepare a model once for repeated queries."""
        Tb, dh, p_ee, K, T_cw = (x.detach().cpu().numpy().astype(np.float64) for x in P.astuple())
        kw.setdefault("joint_types", getattr(P, "joint_types", None))
        d = getattr(P, "dist", None)
        kw.setdefault("dist", None if d is None else d.detach().cpu().numpy().astype(np.float64))
        kw.setdefault("camera_mount", getattr(P, "camera_mount", None))
        kw.setdefault("feature_mount", getattr(P, "feature_mount", None))
        return cls(Tb, dh, p_ee, K, T_cw, **kw)

    @classmethod
    def kinematics_only(cls, T_world_base, dh, joint_types: str | None = None) -> ModelArrays:
        """An arm without cameras or features: T_world_base (4, 4) (None: identity), dh (n, 4) standard DH rows
        [theta_offset, d, a, alpha], joint_types n letters R/P (None: all revolute). Only the kinematics
        functions (``fk``, ``fk_frames``, ``geometric_jacobian``) apply (m = c = 0)."""
        Tb = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
        return cls(Tb, np.asarray(dh, dtype=np.float64), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 4, 4)),
                   joint_types=joint_types)

    def torch_model(self):
        """The DVSModel these arrays came from (built from the arrays when there is none)."""
        if self.model is None:
            self.model = DVSModel.from_arrays(self.T_world_base, self.dh, self.p_ee, self.K, self.T_cam_world,
                                              joint_types=self.joint_types, dist=self.dist,
                                              camera_mount=self.camera_mount, feature_mount=self.feature_mount)
        return self.model


def prepare(model) -> ModelArrays:
    """A DVSModel -> ModelArrays (a fraction of a ms). Pass the result instead of the model to repeated queries."""
    return ModelArrays.from_model(model)


# ---------------------------------------------------------------------------------------------------
# kinematics


def frames_joint_major(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) float64 -> frames (n+1, B, 4, 4) in the world, joint-major (the fast internal layout):
    frame 0 = base, frame i = after joint i, frame n = end effector."""
    B, n = q.shape
    qT = q.T * A.revolute_f if A.any_prismatic else q.T  # (n, B): the part of q that turns theta
    cs = np.cos(qT[:, :, None] + A.theta_off2[:, None, :])  # (n, B, 2) = cos, sin of theta
    L = (cs[:, :, None, :] @ A.link_cs + A.link_const).reshape(n, B, 4, 4)
    if A.any_prismatic:  # d = d_offset + q: the link's translation along its z (entry [2, 3] holds d)
        L[A.prismatic, :, 2, 3] += q.T[A.prismatic]
    F = np.empty((n + 1, B, 4, 4))
    F[0] = A.T_world_base
    for i in range(n):
        np.matmul(F[i], L[i], out=F[i + 1])
    return F


def fk_frames(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) -> frames (B, n+1, 4, 4): frame 0 = base, frame i = after joint i, frame n = end effector."""
    return np.ascontiguousarray(frames_joint_major(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n)).swapaxes(0, 1))


def fk(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) -> T_world_ee (B, 4, 4)."""
    return frames_joint_major(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n))[-1]


def joint_twists(F: np.ndarray, prismatic: np.ndarray | None = None) -> np.ndarray:
    """Frames (n+1, B, 4, 4) (joint-major) -> xi (n, B, 3, 4): p_dot = xi_i [p, 1] per unit speed of joint i
    (world frame): [[z]x, -[z]x o] for a revolute joint; ``prismatic`` (n,) bool marks joints whose twist is the
    translation [0, z]."""
    n, B = F.shape[0] - 1, F.shape[1]
    Zs = (F[:-1, :, :3, 2] @ SKEW).reshape(n, B, 3, 3)
    xi = np.concatenate([Zs, -(Zs @ F[:-1, :, :3, 3:])], -1)
    if prismatic is not None and prismatic.any():
        xi[prismatic] = 0.0
        xi[prismatic, :, :, 3] = F[:-1][prismatic][:, :, :3, 2]
    return xi


def joint_twist_columns(F: np.ndarray, prismatic: np.ndarray | None = None) -> np.ndarray:
    """Frames (n+1, B, 4, 4) (joint-major) -> xiT (B, 12, n): column i = vec of joint i's 3x4 twist (for
    ``PixelResidual.jacobian``; ``prismatic`` as ``joint_twists``)."""
    xi = joint_twists(F, prismatic)
    return xi.reshape(xi.shape[0], xi.shape[1], 12).transpose(1, 2, 0)


def geometric_jacobian(A: ModelArrays, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (B, n) -> T_world_ee (B, 4, 4), J (B, 6, n): [linear velocity of the ee origin; angular velocity] per
    unit joint speed, in the world frame (Spong eq. 4.52: revolute [z x (o_n - o); z], prismatic [z; 0])."""
    F = frames_joint_major(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n))
    z = F[:-1, :, :3, 2]  # (n, B, 3)
    lin = np.cross(z, F[-1:, :, :3, 3] - F[:-1, :, :3, 3])
    ang = z
    if A.any_prismatic:
        lin[A.prismatic] = z[A.prismatic]
        ang = z.copy()
        ang[A.prismatic] = 0.0
    return F[-1], np.concatenate([lin, ang], -1).transpose(1, 2, 0)


def feature_points(A: ModelArrays, T_world_ee: np.ndarray) -> np.ndarray:
    """T_world_ee (B, 4, 4) -> homogeneous feature points in the world p_h (B, m, 4) (a world feature's row is
    its fixed point)."""
    ph = A.p_ee_h @ np.swapaxes(T_world_ee, -1, -2)
    if A.feature_mount is not None:
        ph[:, A.world_feature] = A.p_ee_h[A.world_feature]
    return ph


def camera_poses(A: ModelArrays, T_world_ee: np.ndarray) -> np.ndarray:
    """Each camera's T_cam_world at each pose: T_world_ee (B, 4, 4) -> (B, c, 4, 4) (a hand camera's is
    T_cam_ee inv(T_world_ee); a fixed camera's its own)."""
    T = np.asarray(T_world_ee, dtype=np.float64).reshape(-1, 4, 4)
    out = np.broadcast_to(A.T_cam_world, (T.shape[0], A.c, 4, 4)).copy()
    if A.camera_mount is not None:
        out[:, A.hand] = A.T_cam_world[A.hand][None] @ np_inv(T)[:, None]
    return out


@dataclass
class CameraConstants:
    """The projection constants of ``ModelArrays`` (fixed cameras: shared by every pose) or of one pose per row
    (a model with hand cameras): PT (c, 4, 3) or (B, c, 4, 3) = (K [R | t])^T, P01 (.., c, 1, 2, 3), P2
    (.., c, 1, 1, 3), RtT ([R | t]^T), Rc (.., c, 1, 3, 3), R2 (.., c, 1, 1, 3) (the optical axis)."""

    PT: np.ndarray
    P01: np.ndarray
    P2: np.ndarray
    RtT: np.ndarray
    Rc: np.ndarray
    R2: np.ndarray


def camera_constants(A: ModelArrays, T_world_ee: np.ndarray) -> CameraConstants:
    """The projection constants at poses T_world_ee (B, 4, 4): the fixed ones of ``A`` unless a camera rides on
    the hand (then one set per pose, from ``camera_poses``)."""
    if A.camera_mount is None:
        return A.fixed_cams
    Tc = camera_poses(A, T_world_ee)  # (B, c, 4, 4)
    P = A.K_mat @ Tc[..., :3, :]  # (B, c, 3, 4)
    return CameraConstants(np.swapaxes(P, -1, -2), P[:, :, None, :2, :3], P[:, :, None, None, 2, :3],
                           np.swapaxes(Tc[..., :3, :], -1, -2), Tc[:, :, None, :3, :3], Tc[:, :, None, None, 2, :3])


def twist_points(A: ModelArrays, ph: np.ndarray) -> np.ndarray:
    """ph (B, m, 4) world features -> the points the twist product takes per camera: (B, 1, m, 4) without mounts,
    (B, c, m, 4) signed by ``motion_sign`` with them (module docstring)."""
    if not A.mounted:
        return ph[:, None]
    return ph[:, None] * A.motion[None, :, :, None]


def points_and_jacobian(A: ModelArrays, q: np.ndarray, jac: bool = True):
    """Features in the world and their joint Jacobian: q (B, n) -> p_world (B, m, 3), J (B, m, 3, n) (or None).

    J[b, j, :, i] = z_{i-1} x (p_j - o_{i-1}) for a revolute joint, z_{i-1} for a prismatic one (DH frame i-1
    holds joint i's axis as its z).
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    F = frames_joint_major(A, q)
    ph = feature_points(A, F[-1])  # (B, m, 4)
    if not jac:
        return ph[..., :3], None
    J = joint_twists(F, A.prismatic)[:, :, None] @ ph[None, :, :, :, None]  # (n, B, m, 3, 1)
    if A.feature_mount is not None:
        J[:, :, A.world_feature] = 0.0  # a world feature does not move with the joints
    return ph[..., :3], np.ascontiguousarray(J[..., 0].transpose(1, 2, 3, 0))


# ---------------------------------------------------------------------------------------------------
# pixels


class PixelResidual:
    """Pixel residuals of the features of end-effector poses, and their Jacobian through twists.

    tgt (B, c, m, 2) target pixels with NaN replaced by 0, w (B, c, m) weights (0 = not observed).
    ``residual(T_world_ee (B, 4, 4))`` -> r (B, R = c m 2) and a cache; ``jacobian(cache, xiT (B, 12, k))`` ->
    J (B, R, k) where column j of xiT is vec of the 3x4 twist of unknown j. An observed feature at or behind its
    camera gets the cheirality residual f (1 - depth)+ + 1 on both coordinates (as
    ``durablevs.core.residuals.pixel_residual``), which pushes it back to the front.
    """

    def __init__(self, A: ModelArrays, tgt: np.ndarray, w: np.ndarray):
        self.A, self.tgt = A, tgt
        self.set_weights(w)

    def set_weights(self, w: np.ndarray) -> None:
        """w (B, c, m): new per-feature weights (multiplying the residual)."""
        self.w = w
        self.w2 = w[..., None]
        self.wJ = np.repeat(w, 2, -1).reshape(w.shape[0], -1, 1)

    def residual(self, T_world_ee: np.ndarray):
        A = self.A
        ph = feature_points(A, T_world_ee)  # (B, m, 4)
        cams = camera_constants(A, T_world_ee)
        if A.dist is not None:
            return self.residual_distorted(ph, cams)
        h = ph[:, None] @ cams.PT  # (B, c, m, 3)
        Z = h[..., 2:]
        if Z.min() > MIN_DEPTH:
            uv = h[..., :2] / Z
            r = uv - self.tgt
            behind = None
        else:
            behind = Z <= MIN_DEPTH
            uv = h[..., :2] / np.where(behind, MIN_DEPTH, Z)
            r = np.where(behind, A.fxy * np.maximum(1.0 - Z, 0.0) + 1.0, uv - self.tgt)
        r *= self.w2
        return r.reshape(T_world_ee.shape[0], -1), (ph, uv, Z, behind, cams)

    def residual_distorted(self, ph: np.ndarray, cams: CameraConstants | None = None):
        """The residual of ``residual`` through distorted cameras; ph (B, m, 4) homogeneous world features,
        ``cams`` the projection constants (default the fixed cameras')."""
        A = self.A
        cams = cams or A.fixed_cams
        uv, Z, a = distorted_projection(A, ph, cams=cams)
        behind = None
        if Z.min() > MIN_DEPTH:
            r = uv - self.tgt
        else:
            behind = Z <= MIN_DEPTH
            r = np.where(behind, A.fxy * np.maximum(1.0 - Z, 0.0) + 1.0, uv - self.tgt)
            pen = np.where((Z < 1.0)[..., None], -A.fxy[..., None] * cams.R2, 0.0)
            a = np.where(behind[..., None], pen, a)
        r *= self.w2
        return r.reshape(ph.shape[0], -1), (ph, uv, Z, a, cams)

    def jacobian(self, cache, xiT: np.ndarray) -> np.ndarray:
        A = self.A
        ph, uv, Z, behind, cams = cache
        B = ph.shape[0]
        if A.dist is not None:  # distorted cameras: the cache holds d(u, v)/d p_world itself
            a = behind
        elif behind is None:
            a = (cams.P01 - uv[..., None] * cams.P2) / Z[..., None]  # (B, c, m, 2, 3): d(u, v)/d p_world
        else:
            a = (cams.P01 - uv[..., None] * cams.P2) / np.where(behind, MIN_DEPTH, Z)[..., None]
            pen = np.where((Z < 1.0)[..., None], -A.fxy[..., None] * cams.R2, 0.0)
            a = np.where(behind[..., None], pen, a)
        O = (a[..., None] * twist_points(A, ph)[:, :, :, None, None, :]).reshape(B, -1, 12)
        J = O @ xiT
        J *= self.wJ
        return J


def rms_per_target(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """r (B, ...) masked pixel residuals, w (B, c, m) weights -> RMS point distance over observed features (B,)."""
    nobs = np.maximum(w.reshape(w.shape[0], -1).sum(-1), 1e-300)
    return np.sqrt((r * r).reshape(r.shape[0], -1).sum(-1) / nobs)


def image_jacobian(A: ModelArrays, q: np.ndarray):
    """Predicted pixels and their joint Jacobian: q (B, n) -> uv (B, c, m, 2), J (B, c, m, 2, n), in_front (B, c, m).

    uv is the plain projection (a behind-camera point is projected from a clamped depth and has in_front False);
    J is the derivative of that projection.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    B, n = q.shape
    F = frames_joint_major(A, q)
    ev = PixelResidual(A, np.zeros((B, A.c, A.m, 2)), np.ones((B, A.c, A.m)))
    ph = feature_points(A, F[-1])
    uv, Z, front, cache = plain_projection(A, ph, camera_constants(A, F[-1]))
    J = ev.jacobian(cache, joint_twist_columns(F, A.prismatic))
    return uv, J.reshape(B, A.c, A.m, 2, n), front


def plain_projection(A: ModelArrays, ph: np.ndarray, cams: CameraConstants | None = None):
    """ph (B, m, 4) -> uv (B, c, m, 2) (depth clamped at MIN_DEPTH), Z (B, c, m, 1) clamped, in_front (B, c, m),
    and the cache ``PixelResidual.jacobian`` takes for the plain projection's derivative. ``cams``: the projection
    constants of the poses (``camera_constants``; needed when a camera rides on the hand), default the fixed
    cameras'."""
    if cams is None:
        if A.camera_mount is not None:
            raise DVSError("plain_projection of a model with hand cameras needs the poses' camera constants")
        cams = A.fixed_cams
    if A.dist is not None:
        uv, Z, a = distorted_projection(A, ph, cams=cams)
        return uv, np.maximum(Z, MIN_DEPTH), Z[..., 0] > MIN_DEPTH, (ph, uv, Z, a, cams)
    h = ph[:, None] @ cams.PT
    Z = np.maximum(h[..., 2:], MIN_DEPTH)
    uv = h[..., :2] / Z
    return uv, Z, h[..., 2] > MIN_DEPTH, (ph, uv, Z, None, cams)


def distorted_projection(A: ModelArrays, ph: np.ndarray, jac: bool = True, cams: CameraConstants | None = None):
    """Through OpenCV distortion: ph (B, m, 4) -> uv (B, c, m, 2) (depth clamped at MIN_DEPTH), Z (B, c, m, 1)
    (not clamped), and d(u, v)/d p_world (B, c, m, 2, 3) (None when ``jac`` is False). ``cams`` as
    ``plain_projection``."""
    RtT, Rc = (A.RtT, A.Rc) if cams is None else (cams.RtT, cams.Rc)
    Y = ph[:, None] @ RtT  # (B, c, m, 3) camera-frame points
    Z = Y[..., 2:]
    Zs = np.maximum(Z, MIN_DEPTH)
    x, y = Y[..., 0] / Zs[..., 0], Y[..., 1] / Zs[..., 0]
    xd, yd, a00, a01, a10, a11 = distortion_terms(x, y, A.dist_cols)[:6]
    f = A.fxy  # (c, 1, 2)
    uv = np.stack([xd, yd], -1) * f + A.K[:, None, 2:]
    if not jac:
        return uv, Z, None
    # D [[1, 0, -x], [0, 1, -y]] / Z, then R, times the focal lengths
    iz = 1.0 / Zs[..., 0]
    row0 = np.stack([a00 * iz, a01 * iz, -(a00 * x + a01 * y) * iz], -1)
    row1 = np.stack([a10 * iz, a11 * iz, -(a10 * x + a11 * y) * iz], -1)
    a = np.stack([row0, row1], -2) @ Rc  # (B, c, m, 2, 3)
    a *= f[..., None]
    return uv, Z, a


def undistort_pixels(A: ModelArrays, uv: np.ndarray, iterations: int = 20) -> np.ndarray:
    """uv (..., c, m, 2) pixels of distorted cameras -> the pixels the model's pinhole (same K, no distortion)
    would see, NaN kept: the fixed-point iteration of OpenCV's ``undistortPoints`` on normalised coordinates,
    vectorised. For the closed-form and PnP starts of inference (which are pinhole solvers); the residuals use
    the distorted model itself. A model without distortion returns uv unchanged."""
    if A.dist is None:
        return uv
    assert A.dist_cols is not None
    f, cc = A.K[:, None, :2], A.K[:, None, 2:]  # (c, 1, 2)
    xd = (uv - cc) / f
    x, y = xd[..., 0].copy(), xd[..., 1].copy()
    k1, k2, p1, p2, k3, k4, k5, k6 = A.dist_cols
    for _ in range(iterations):
        r2 = x * x + y * y
        r4 = r2 * r2
        s = (1 + k1 * r2 + k2 * r4 + k3 * r4 * r2) / (1 + k4 * r2 + k5 * r4 + k6 * r4 * r2)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x, y = (xd[..., 0] - dx) / s, (xd[..., 1] - dy) / s
    return np.stack([x, y], -1) * f + cc


def pixels(A: ModelArrays, T_world_ee: np.ndarray):
    """T_world_ee (B, 4, 4) -> uv (B, c, m, 2) plain projection (depth clamped at MIN_DEPTH), in_front (B, c, m)."""
    T = np.asarray(T_world_ee, dtype=np.float64).reshape(-1, 4, 4)
    ph = feature_points(A, T)
    cams = camera_constants(A, T)
    if A.dist is not None:
        uv, Z, _ = distorted_projection(A, ph, jac=False, cams=cams)
        return uv, Z[..., 0] > MIN_DEPTH
    h = ph[:, None] @ cams.PT
    return h[..., :2] / np.maximum(h[..., 2:], MIN_DEPTH), h[..., 2] > MIN_DEPTH


def predict(A: ModelArrays, q: np.ndarray):
    """Pixels and depths of the features at joints q: q (B, n) -> uv (B, c, m, 2), in_front (B, c, m) bool,
    depth (B, c, m) (the camera-frame z), as ``durablevs.core.model.predict``.

    in_front is depth > MIN_DEPTH. The uv of a feature at or behind its camera is a projection from the clamped
    depth MIN_DEPTH (finite, meaningless, not the torch model's number): callers mask it with in_front.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    T = frames_joint_major(A, q)[-1]
    ph = feature_points(A, T)
    cams = camera_constants(A, T)
    if A.dist is not None:
        uv, Zd, _ = distorted_projection(A, ph, jac=False, cams=cams)
        return uv, Zd[..., 0] > MIN_DEPTH, Zd[..., 0]
    h = ph[:, None] @ cams.PT  # (B, c, m, 3) = (Z u, Z v, Z)
    Z = h[..., 2]
    return h[..., :2] / np.maximum(h[..., 2:], MIN_DEPTH), Z > MIN_DEPTH, Z


def pose_pixel_jacobian(A: ModelArrays, T_world_ee: np.ndarray):
    """Pixels and their Jacobian with respect to the body perturbation T_world_ee exp([rho, phi]).

    T_world_ee (B, 4, 4) -> uv (B, c, m, 2), J (B, c, m, 2, 6), in_front (B, c, m) (as ``image_jacobian``,
    with the 6 pose twists of ``pose_twists`` as the unknowns).
    """
    T = np.asarray(T_world_ee, dtype=np.float64).reshape(-1, 4, 4)
    B = T.shape[0]
    ev = PixelResidual(A, np.zeros((B, A.c, A.m, 2)), np.ones((B, A.c, A.m)))
    ph = feature_points(A, T)
    uv, Z, front, cache = plain_projection(A, ph, camera_constants(A, T))
    J = ev.jacobian(cache, pose_twists(T).reshape(B, 6, 12).transpose(0, 2, 1))
    return uv, J.reshape(B, A.c, A.m, 2, 6), front


# ---------------------------------------------------------------------------------------------------
# poses


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues, batched: phi (..., 3) -> R (..., 3, 3), Taylor series of the coefficients near the identity."""
    t2 = (phi * phi).sum(-1)
    small = t2 < 1e-6
    t2s = np.where(small, 1.0, t2)
    ts = np.sqrt(t2s)
    A_ = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    B_ = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / t2s)
    K = (phi @ SKEW).reshape(phi.shape[:-1] + (3, 3))
    return np.eye(3) + A_[..., None, None] * K + B_[..., None, None] * (K @ K)


def pose_retract(T_world_ee: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """T_world_ee (B, 4, 4), delta (B, 6) [rho, phi] -> T exp(delta) (B, 4, 4) (decoupled retraction of
    ``durablevs.core.geometry.se3_exp``: rotation exp(phi), translation rho)."""
    E = np.zeros_like(T_world_ee)
    E[:, :3, :3] = so3_exp(delta[:, 3:])
    E[:, :3, 3] = delta[:, :3]
    E[:, 3, 3] = 1.0
    return T_world_ee @ E


def pose_twists(T: np.ndarray) -> np.ndarray:
    """T_world_ee (B, 4, 4) -> xi (B, 6, 3, 4) of the body perturbation T exp([rho, phi]) (decoupled retraction,
    ``durablevs.core.geometry.se3_exp``): rho_k translates along R e_k, phi_k turns about the axis R e_k through t."""
    B = T.shape[0]
    axes = np.swapaxes(T[:, :3, :3], -1, -2)  # (B, 3, 3): row k = R e_k
    Zs = (axes @ SKEW).reshape(B, 3, 3, 3)
    rot = np.concatenate([Zs, -(Zs @ T[:, None, :3, 3:])], -1)  # (B, 3, 3, 4)
    tr = np.zeros((B, 3, 3, 4))
    tr[..., 3] = axes
    return np.concatenate([tr, rot], 1)


# ---------------------------------------------------------------------------------------------------
# constants of the closed-form multi-camera pose


@dataclass
class DLT:
    """Constants of the closed-form multi-camera pose (``durablevs.inference.pose.pose_dlt``) and of its
    exactness check.

    The features are p_i = p_mean + B s_i (k = 3: B = I, p_mean = 0; k = 2, a planar layout: B (3, 2) spans
    the plane). With M = R B (3, k) and t' = R p_mean + t, the homogeneous pixel of feature i in camera c is
    linear in x = [vec(M) (row-major), t'] (K = 3k + 3 unknowns): rows G_a (K + 1) (a = u, v) and G_z (K + 1)
    of G[c, i] @ [x, 1]. The algebraic error sum_a w_a ((G_a - u_a G_z) [x, 1])^2 over the observed coordinates
    has the normal matrix S = [w_a, u_a, u_a^2] @ O: one product of the target's 6 c m coefficients (weight,
    pixel, squared pixel per coordinate; 0 where unobserved) with O (6 c m, K (K + 1) / 2 + K), S in LAPACK's
    packed upper storage followed by the right-hand side (signed so that the solve gives the minimiser).
    ``G16`` (16, 4 c m): T_world_ee.reshape(16) @ G16 = the homogeneous pixels [h_u, h_v] of every (camera,
    feature) in the target's (c, m, 2) order, then their depths h_z in the same order (each twice).
    """

    k: int
    K: int  # unknowns: 3 k + 3
    n: int  # packed normal-matrix entries: K (K + 1) / 2
    O: np.ndarray
    G16: np.ndarray
    p_mean: np.ndarray  # (3,)
    B3: np.ndarray  # (3, 3) orthonormal; k = 2: [b1, b2, b1 x b2]
    min_obs: int  # features needed (2 equations each): the K unknowns and some redundancy


def dlt_constants(p_ee: np.ndarray, P: np.ndarray) -> DLT | None:
    """p_ee (m, 3) features in the end-effector frame, P (c, 3, 4) camera matrices -> DLT, or None when the
    features do not span a plane (a collinear layout leaves the roll about the line free)."""
    m, c = p_ee.shape[0], P.shape[0]
    if m < 3 or c < 1:
        return None
    pm = p_ee.mean(0)
    _, sv, Vt = np.linalg.svd(p_ee - pm)
    k = int((sv > 1e-6 * sv[0]).sum()) if sv[0] > 1e-9 else 0
    if k < 2:
        return None
    if k == 3:
        pm, B3, s = np.zeros(3), np.eye(3), p_ee
    else:
        B3 = Vt.T.copy()
        B3[:, 2] = np.cross(B3[:, 0], B3[:, 1])
        s = (p_ee - pm) @ B3[:, :2]  # (m, 2)
    sh = np.concatenate([s, np.ones((m, 1))], 1)  # (m, k + 1)
    K = 3 * k + 3
    Q, qv = P[:, :, :3], P[:, :, 3]  # (c, 3, 3), (c, 3)
    G = np.zeros((c, m, 3, K + 1))
    G[..., :K] = (Q[:, None, :, :, None] * sh[None, :, None, None, :]).reshape(c, m, 3, K)
    G[..., K] = qv[:, None]
    # unknowns reordered to [vec(M) (3k, row-major), t' (3)]: the fitted M is then one contiguous block
    G = G[..., [r * (k + 1) + j for r in range(3) for j in range(k)] + [r * (k + 1) + k for r in range(3)] + [K]]
    Ga, Gz = G[:, :, :2], np.broadcast_to(G[:, :, 2:], (c, m, 2, K + 1))  # per coordinate (c, m, 2, K + 1)
    cross = np.einsum("cmai,cmaj->cmaij", Ga, Gz)
    O = np.concatenate([np.einsum("cmai,cmaj->cmaij", Ga, Ga).reshape(2 * c * m, -1),
                        -(cross + np.swapaxes(cross, -1, -2)).reshape(2 * c * m, -1),
                        np.einsum("cmai,cmaj->cmaij", Gz, Gz).reshape(2 * c * m, -1)], 0)  # (6 c m, (K + 1)^2)
    # LAPACK's packed upper storage (column by column, rows 0..j) of the K unknowns' normal matrix, then its
    # right-hand side (column K, negated: the minimiser solves S x = -S[:K, K]); the constant term is not needed
    packed = [i * (K + 1) + j for j in range(K) for i in range(j + 1)]
    rhs = [i * (K + 1) + K for i in range(K)]
    O = np.concatenate([O[:, packed], -O[:, rhs]], 1)
    ph = np.concatenate([p_ee, np.ones((m, 1))], 1)  # (m, 4)
    G16 = np.einsum("cai,mj->ijcma", P, ph).reshape(16, c, m, 3)  # d h[c, m, a] / d T[i, j]
    G16 = np.concatenate([G16[..., :2].reshape(16, -1), G16[..., [2, 2]].reshape(16, -1)], 1)
    return DLT(k, K, K * (K + 1) // 2, np.ascontiguousarray(O), np.ascontiguousarray(G16), pm, B3, K // 2 + 2)
