"""Inference: pose from image, joints from pose, joints from image, with the model's parameters held as data.

Index letters: T targets (queries), S starts per target, n joints, m features, c cameras, B = T * S problems.

Every query is the paper's inference-by-optimisation (sec. "Inference", eq. inf_optimization): minimise the
pixel (or 3-D point) residual over the free variable only, each target independently. The problems are small
(n <= 7 unknowns, at most 2 c m residuals) and independent, so the default solver is a dedicated numpy
Gauss-Newton / Levenberg-Marquardt that is batched over targets and starts, with analytic Jacobians:

* kinematics: for revolute joint i (axis z_{i-1}, origin o_{i-1} of DH frame i-1), a point p fixed to the
  end effector moves with  dp/dq_i = z_{i-1} x (p - o_{i-1})  (the geometric Jacobian, Spong eq. 4.52);
* pose: T <- T exp(delta), delta = [rho, phi] (``durablevs.core.geometry.se3_exp``):
  dp/drho = R, dp/dphi = -R [p_ee]_x;
* pinhole: d(u, v)/d(X, Y, Z) = [[fx/Z, 0, -fx X/Z^2], [0, fy/Z, -fy Y/Z^2]].

Why not the generic solver: a torch op costs ~10 us whatever its size, and one LM iteration through
``durablevs.solvers.levenberg_marquardt`` is a few hundred of them; the numpy path does one iteration in about
a hundred small array operations, so a warm-started joints-from-image query takes well under 2 ms. The
generic path is kept (``method="torch"``: LM with forward-mode autodiff; ``method="lbfgs"``: autograd + L-BFGS
as in the paper) and the tests check that all of them agree.

Residual conventions (the same in every path, see ``durablevs.learning.learn.pixel_residual``):

* NaN target pixels are "don't care" (weight 0), so any subset of cameras and features can be given;
* an observed feature predicted at or behind its camera gets the cheirality residual f (1 - depth) + 1 on both
  coordinates, which pushes it back to the front;
* joint limits (n, 2) are enforced by projection: every iterate is clipped to the box and joints at a bound
  whose gradient points outward are frozen for the step (projected LM with an active set);
* a tiny pull ``reg * |q - q_ref|^2`` (reg = 1e-3 px^2/rad^2, q_ref = the guess) makes the answer the solution
  nearest the guess along redundant directions (7-DoF arms) and costs ~1e-5 px elsewhere.

The ``residual`` returned per target is the RMS pixel distance over the observed features (image queries) or
the RMS 3-D feature distance in model units (joints from pose).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from durablevs.core.errors import DVSError

MIN_DEPTH = 1e-6  # as durablevs.core.geometry.MIN_DEPTH
REG = 1e-3  # px^2 per rad^2: pull towards the guess (nearest solution along redundant directions)
TIE_PX = 0.25  # residuals closer than this to the best count as equally good explanations (with ``prefer``)
METHODS = ("numpy", "torch", "lbfgs")


# ---------------------------------------------------------------------------------------------------
# the model as plain arrays


def _skew_map() -> np.ndarray:
    """E (3, 9) with ``(z @ E).reshape(3, 3) == skew(z)``."""
    E = np.zeros((3, 9))
    E[2, 1], E[1, 2], E[2, 3], E[0, 5], E[1, 6], E[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0
    return E


_E = _skew_map()

try:  # numpy's gufunc behind np.linalg.solve, without its Python-level checks (4x less overhead on 6x6)
    from numpy.linalg import _umath_linalg as _ul

    def _solve(A_, b):
        return _ul.solve1(A_, b, signature="dd->d")

    _solve(np.eye(2)[None], np.ones((1, 2)))
except Exception:  # pragma: no cover - other numpy builds
    def _solve(A_, b):
        return np.linalg.solve(A_, b[..., None])[..., 0]


@dataclass
class ModelArrays:
    """The parameters of a DVSModel as float64 numpy arrays (what the fast path reads).

    T_world_base (4, 4), dh (n, 4) [theta_offset, d, a, alpha], p_ee (m, 3), K (c, 4) [fx, fy, cx, cy],
    T_cam_world (c, 4, 4). ``model`` keeps the DVSModel for the torch paths (None if built from arrays).
    The rest are precomputed constants of the kernels.
    """

    T_world_base: np.ndarray
    dh: np.ndarray
    p_ee: np.ndarray
    K: np.ndarray
    T_cam_world: np.ndarray
    model: object = None
    image_size: np.ndarray | None = None

    def __post_init__(self):
        n = self.n
        ca, sa = np.cos(self.dh[:, 3]), np.sin(self.dh[:, 3])
        a, d = self.dh[:, 2], self.dh[:, 1]
        # DH link transform (Spong eq. 3.10) = M0 + cos(theta) Mc + sin(theta) Ms, theta = q + theta_offset
        Mc, Ms, M0 = np.zeros((n, 4, 4)), np.zeros((n, 4, 4)), np.zeros((n, 4, 4))
        Mc[:, 0, 0], Mc[:, 0, 3], Mc[:, 1, 1], Mc[:, 1, 2] = 1.0, a, ca, -sa
        Ms[:, 0, 1], Ms[:, 0, 2], Ms[:, 1, 0], Ms[:, 1, 3] = -ca, sa, 1.0, a
        M0[:, 2, 1], M0[:, 2, 2], M0[:, 2, 3], M0[:, 3, 3] = sa, ca, d, 1.0
        self._Mcs = np.stack([Mc.reshape(n, 16), Ms.reshape(n, 16)], 1)[:, None]  # (n, 1, 2, 16)
        self._M0 = M0.reshape(n, 1, 1, 16)
        self._off2 = np.stack([self.dh[:, 0], self.dh[:, 0] - np.pi / 2], -1)  # cos(x - pi/2) = sin(x)
        self._p_ee_h = np.concatenate([self.p_ee, np.ones((self.m, 1))], 1)  # (m, 4)
        Kmat = np.zeros((self.c, 3, 3))
        Kmat[:, 0, 0], Kmat[:, 1, 1], Kmat[:, 0, 2], Kmat[:, 1, 2], Kmat[:, 2, 2] = (
            self.K[:, 0], self.K[:, 1], self.K[:, 2], self.K[:, 3], 1.0)
        self._Kmat = Kmat
        P = Kmat @ self.T_cam_world[:, :3, :]  # (c, 3, 4) camera matrices K [R | t]
        self._PT = np.ascontiguousarray(np.swapaxes(P, -1, -2))  # (c, 4, 3)
        self._P01 = P[:, None, :2, :3].copy()  # (c, 1, 2, 3)
        self._P2 = P[:, None, None, 2, :3].copy()  # (c, 1, 1, 3)
        self._fxy = self.K[:, None, :2].copy()  # (c, 1, 2)
        self._R2 = self.T_cam_world[:, None, None, 2, :3].copy()  # (c, 1, 1, 3)
        # single-query pose solver (``_pose_gn1``): stacked camera matrices and [p_h, E_k p_h] for the 6
        # generators E_k of the body twist, so pixels and their pose Jacobian come from one matrix product
        self._Pst = P.reshape(-1, 4)  # (3c, 4)
        from durablevs.core.geometry import np_inv

        self._T_world_cam = np_inv(self.T_cam_world)  # (c, 4, 4): a PnP pose to the world frame
        Ek = np.zeros((6, 4, 4))
        Ek[0, 0, 3] = Ek[1, 1, 3] = Ek[2, 2, 3] = 1.0
        Ek[3, 2, 1], Ek[3, 1, 2], Ek[4, 0, 2], Ek[4, 2, 0], Ek[5, 1, 0], Ek[5, 0, 1] = 1.0, -1.0, 1.0, -1.0, 1.0, -1.0
        G = np.concatenate([self._p_ee_h.T[None], Ek @ self._p_ee_h.T[None]], 0)  # (7, 4, m)
        self._Gpose = np.ascontiguousarray(G.transpose(1, 2, 0).reshape(4, self.m * 7))  # (4, 7m)
        self._dlt = _dlt_constants(self.p_ee, P)
        self._uv_shape = (self.c, self.m, 2)  # one target's pixels

    n = property(lambda self: self.dh.shape[0])
    m = property(lambda self: self.p_ee.shape[0])
    c = property(lambda self: self.K.shape[0])

    @classmethod
    def from_model(cls, model) -> "ModelArrays":
        if isinstance(model, ModelArrays):
            return model
        if not hasattr(model, "params"):
            raise DVSError(f"inference needs a durablevs model (DVSModel), found {type(model).__name__}; neural "
                           "baselines have no structured inverse")
        P = model.params()
        a = [x.detach().cpu().numpy().astype(np.float64) for x in P.astuple()]
        return cls(*a, model=model, image_size=getattr(model, "image_size", None))

    def torch_model(self):
        if self.model is None:
            from durablevs.core.model import DVSModel

            self.model = DVSModel.from_arrays(self.T_world_base, self.dh, self.p_ee, self.K, self.T_cam_world)
        return self.model


def prepare(model) -> ModelArrays:
    """A DVSModel -> ModelArrays (a fraction of a ms). Pass the result instead of the model to repeated queries."""
    return ModelArrays.from_model(model)


# ---------------------------------------------------------------------------------------------------
# numpy kernels (B independent problems on the leading axis)
#
# A motion of the end effector is written as the 3x4 top of a twist matrix xi (p_dot = xi p_h, p_h = [p, 1]):
# for joint i, xi_i = [[z]x, -[z]x o] with z, o the axis and origin of DH frame i-1. A pixel coordinate
# whose gradient with respect to the world point is a (3,) then has d(pixel)/d(motion) = vec(a p_h^T) . vec(xi),
# so the whole Jacobian is one matrix product (R, 12) @ (12, k): no per-joint or per-point loop.


def _frames(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) -> frames (n+1, B, 4, 4) (joint-major: the loop below indexes the first axis)."""
    B, n = q.shape
    cs = np.cos(q.T[:, :, None] + A._off2[:, None, :])  # (n, B, 2) = cos, sin of theta
    L = (cs[:, :, None, :] @ A._Mcs + A._M0).reshape(n, B, 4, 4)
    F = np.empty((n + 1, B, 4, 4))
    F[0] = A.T_world_base
    for i in range(n):
        np.matmul(F[i], L[i], out=F[i + 1])
    return F


def fk_frames_np(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) -> frames (B, n+1, 4, 4): frame 0 = base, frame i = after joint i, frame n = end effector."""
    return np.ascontiguousarray(_frames(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n)).swapaxes(0, 1))


def fk_np(A: ModelArrays, q: np.ndarray) -> np.ndarray:
    """q (B, n) -> T_world_ee (B, 4, 4)."""
    return _frames(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n))[-1]


def _twists(F: np.ndarray) -> np.ndarray:
    """Frames (n+1, B, 4, 4) -> xi (n, B, 3, 4): p_dot = xi_i [p, 1] per unit speed of revolute joint i."""
    n, B = F.shape[0] - 1, F.shape[1]
    Zs = (F[:-1, :, :3, 2] @ _E).reshape(n, B, 3, 3)
    return np.concatenate([Zs, -(Zs @ F[:-1, :, :3, 3:])], -1)


def geometric_jacobian_np(A: ModelArrays, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (B, n) -> T_world_ee (B, 4, 4), J (B, 6, n): [linear velocity of the ee origin; angular velocity] per
    unit joint speed, in the world frame (Spong eq. 4.52 for revolute joints)."""
    F = _frames(A, np.asarray(q, dtype=np.float64).reshape(-1, A.n))
    z = F[:-1, :, :3, 2]  # (n, B, 3)
    lin = np.cross(z, F[-1:, :, :3, 3] - F[:-1, :, :3, 3])
    return F[-1], np.concatenate([lin, z], -1).transpose(1, 2, 0)


def points_and_jacobian_np(A: ModelArrays, q: np.ndarray, jac: bool = True):
    """Features in the world and their joint Jacobian: q (B, n) -> p (B, m, 3), J (B, m, 3, n) (or None).

    J[b, j, :, i] = z_{i-1} x (p_j - o_{i-1}) (revolute joints; DH frame i-1 holds joint i's axis as its z).
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    F = _frames(A, q)
    ph = A._p_ee_h @ np.swapaxes(F[-1], -1, -2)  # (B, m, 4)
    if not jac:
        return ph[..., :3], None
    J = _twists(F)[:, :, None] @ ph[None, :, :, :, None]  # (n, B, m, 3, 1)
    return ph[..., :3], np.ascontiguousarray(J[..., 0].transpose(1, 2, 3, 0))


class _Img:
    """Pixel residuals of the features of end-effector poses, and their Jacobian through twists.

    tgt (B, c, m, 2) target pixels with NaN replaced by 0, w (B, c, m) weights (0 = not observed).
    ``res(T_world_ee (B, 4, 4))`` -> r (B, R = c m 2) and a cache; ``jac(cache, xiT (B, 12, k))`` -> J (B, R, k)
    where column j of xiT is vec of the 3x4 twist of unknown j.

    With P = K [R | t] (3, 4) of a camera and h = P p_h = (Z u, Z v, Z): (u, v) = h[:2] / Z and
    d(u, v)/d p = (P[:2, :3] - (u, v) P[2, :3]) / Z.
    """

    def __init__(self, A: ModelArrays, tgt: np.ndarray, w: np.ndarray):
        self.A, self.tgt = A, tgt
        self.set_weights(w)

    def set_weights(self, w):
        self.w = w
        self.w2 = w[..., None]
        self.wJ = np.repeat(w, 2, -1).reshape(w.shape[0], -1, 1)

    def res(self, Tee: np.ndarray):
        A = self.A
        ph = A._p_ee_h @ np.swapaxes(Tee, -1, -2)  # (B, m, 4)
        h = ph[:, None] @ A._PT  # (B, c, m, 3)
        Z = h[..., 2:]
        if Z.min() > MIN_DEPTH:
            uv = h[..., :2] / Z
            r = uv - self.tgt
            behind = None
        else:  # cheirality residual f (1 - depth)+ + 1 (as durablevs.learning.learn.pixel_residual)
            behind = Z <= MIN_DEPTH
            uv = h[..., :2] / np.where(behind, MIN_DEPTH, Z)
            r = np.where(behind, A._fxy * np.maximum(1.0 - Z, 0.0) + 1.0, uv - self.tgt)
        r *= self.w2
        return r.reshape(Tee.shape[0], -1), (ph, uv, Z, behind)

    def jac(self, cache, xiT: np.ndarray) -> np.ndarray:
        A = self.A
        ph, uv, Z, behind = cache
        B = ph.shape[0]
        if behind is None:
            a = (A._P01 - uv[..., None] * A._P2) / Z[..., None]  # (B, c, m, 2, 3): d(u, v)/d p_world
        else:
            a = (A._P01 - uv[..., None] * A._P2) / np.where(behind, MIN_DEPTH, Z)[..., None]
            pen = np.where((Z < 1.0)[..., None], -A._fxy[..., None] * A._R2, 0.0)
            a = np.where(behind[..., None], pen, a)
        O = (a[..., None] * ph[:, None, :, None, None, :]).reshape(B, -1, 12)
        J = O @ xiT
        J *= self.wJ
        return J


def _joint_xiT(F: np.ndarray) -> np.ndarray:
    """Frames (n+1, B, 4, 4) -> (B, 12, n) twist columns for ``_Img.jac``."""
    xi = _twists(F)
    return xi.reshape(xi.shape[0], xi.shape[1], 12).transpose(1, 2, 0)


def image_jacobian_np(A: ModelArrays, q: np.ndarray):
    """Predicted pixels and their joint Jacobian: q (B, n) -> uv (B, c, m, 2), J (B, c, m, 2, n), in_front (B, c, m).

    uv is the plain projection (a behind-camera point is projected from a clamped depth and has in_front False);
    J is the derivative of that projection.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    B, n = q.shape
    F = _frames(A, q)
    ev = _Img(A, np.zeros((B, A.c, A.m, 2)), np.ones((B, A.c, A.m)))
    ph = A._p_ee_h @ np.swapaxes(F[-1], -1, -2)
    h = ph[:, None] @ A._PT
    Z = np.maximum(h[..., 2:], MIN_DEPTH)
    uv = h[..., :2] / Z
    J = ev.jac((ph, uv, Z, None), _joint_xiT(F))
    return uv, J.reshape(B, A.c, A.m, 2, n), h[..., 2] > MIN_DEPTH


def so3_exp_np(phi: np.ndarray) -> np.ndarray:
    """Rodrigues, batched: phi (..., 3) -> R (..., 3, 3), Taylor series of the coefficients near the identity."""
    t2 = (phi * phi).sum(-1)
    small = t2 < 1e-6
    t2s = np.where(small, 1.0, t2)
    ts = np.sqrt(t2s)
    A_ = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    B_ = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / t2s)
    K = (phi @ _E).reshape(phi.shape[:-1] + (3, 3))
    return np.eye(3) + A_[..., None, None] * K + B_[..., None, None] * (K @ K)


def pose_twists_np(T: np.ndarray) -> np.ndarray:
    """T_world_ee (B, 4, 4) -> xi (B, 6, 3, 4) of the body perturbation T exp([rho, phi]) (decoupled retraction,
    ``durablevs.core.geometry.se3_exp``): rho_k translates along R e_k, phi_k turns about the axis R e_k through t."""
    B = T.shape[0]
    axes = np.swapaxes(T[:, :3, :3], -1, -2)  # (B, 3, 3): row k = R e_k
    Zs = (axes @ _E).reshape(B, 3, 3, 3)
    rot = np.concatenate([Zs, -(Zs @ T[:, None, :3, 3:])], -1)  # (B, 3, 3, 4)
    tr = np.zeros((B, 3, 3, 4))
    tr[..., 3] = axes
    return np.concatenate([tr, rot], 1)


# ---------------------------------------------------------------------------------------------------
# batched projected Levenberg-Marquardt


def _lm(res, jac, x0: np.ndarray, retract, *, lo=None, hi=None, x_ref=None, reg: float = 0.0,
        max_iter: int = 50, ftol: float = 1e-10, xtol: float = 1e-6, lam0: float = 1e-4):
    """Minimise |r(x)|^2 (+ reg |x - x_ref|^2, euclidean x) for B independent problems at once.

    res(x) -> (r (B, R), cache); jac(x, cache) -> J (B, R, k); retract(x, dx (B, k)) -> x'. With lo / hi (k,)
    every iterate is projected on the box and coordinates at a bound whose gradient points outward are frozen
    for the step (active set). Marquardt damping lam diag(J^T J) per problem: x10 after a rejected step, /3
    after an accepted one. A problem stops when an accepted step moved no coordinate more than ``xtol`` (the
    Gauss-Newton error after it is ~xtol^2 for a zero-residual problem), or decreased the cost by less than
    ``ftol`` relative. Returns x, r, cost (B,), iterations (B,).
    """
    B = x0.shape[0]
    if B == 1:
        return _lm1(res, jac, x0, retract, lo, hi, x_ref, reg, max_iter, ftol, xtol, lam0)
    B = x0.shape[0]
    x = x0.copy()
    r, cache = res(x)
    J = jac(x, cache)
    k = J.shape[-1]
    eye = np.eye(k)

    def cost_of(r_, x_):
        c = (r_ * r_).sum(-1)
        if reg:
            d = x_ - x_ref
            c = c + reg * (d * d).sum(-1)
        return c

    cost = cost_of(r, x)
    lam = np.full(B, lam0)
    active = np.ones(B, dtype=bool)
    iters = np.zeros(B, dtype=np.int64)
    di = np.arange(k)
    for _ in range(max_iter):
        Jt = np.swapaxes(J, -1, -2)
        H = Jt @ J  # (B, k, k)
        g = (Jt @ r[..., None])[..., 0]
        if reg:
            H += reg * eye
            g += reg * (x - x_ref)
        if lo is not None:
            frozen = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
            if frozen.any():
                keep = 1.0 - frozen
                H = H * keep[:, :, None] * keep[:, None, :] + (frozen[:, :, None] * eye)
                g = g * keep
        H[:, di, di] = H[:, di, di] * (1.0 + lam[:, None]) + 1e-12  # Marquardt: lam diag(J^T J)
        dx = _solve(H, -g)
        x_new = retract(x, dx)
        if lo is not None:
            x_new = np.clip(x_new, lo, hi)
        r_new, cache_new = res(x_new)
        cost_new = cost_of(r_new, x_new)
        ok = active & (cost_new < cost)
        iters += active
        step = np.abs(dx).max(-1)
        done = ok & (((cost - cost_new) <= ftol * cost) | (step < xtol))
        if not ok.all():
            done |= active & ~ok & ((lam > 1e8) | (step < 1e-3 * xtol))
        if ok.all():
            x, r, cost = x_new, r_new, cost_new
            lam *= 1.0 / 3.0
            if done.all():
                break
            J = jac(x, cache_new)
        else:
            if ok.any():
                x[ok], r[ok], cost[ok] = x_new[ok], r_new[ok], cost_new[ok]
                need = ok & ~done
                if need.any():
                    J[need] = jac(x_new, cache_new)[need]
            lam = np.where(ok, lam * (1.0 / 3.0), lam * 10.0)
        np.maximum(lam, 1e-9, out=lam)
        active &= ~done
        if not active.any():
            break
    return x, r, cost, iters


def _lm1(res, jac, x0, retract, lo, hi, x_ref, reg, max_iter, ftol, xtol, lam0):
    """``_lm`` for a single problem (B = 1), with the control logic on Python floats (the common servo query)."""
    x = x0.copy()
    r, cache = res(x)
    J = jac(x, cache)[0]
    k = J.shape[-1]
    dstride = slice(None, None, k + 1)

    def cost_of(r_, x_):
        c = float(r_[0] @ r_[0])
        if reg:
            d = (x_ - x_ref)[0]
            c += reg * float(d @ d)
        return c

    cost = cost_of(r, x)
    lam = lam0
    it = 0
    for it in range(1, max_iter + 1):
        H = J.T @ J
        g = J.T @ r[0]
        if reg:
            g += reg * (x - x_ref)[0]
        dH = H.flat[dstride] + reg
        if lo is not None:
            xv = x[0]
            frozen = ((xv <= lo) & (g > 0)) | ((xv >= hi) & (g < 0))
            if frozen.any():
                keep = 1.0 - frozen
                H = H * keep[:, None] * keep[None, :]
                g = g * keep
                dH = np.where(frozen, 1.0, dH)
        H.flat[dstride] = dH * (1.0 + lam) + 1e-12
        dx = _solve(H, -g)
        x_new = retract(x, dx[None])
        if lo is not None:
            x_new = np.clip(x_new, lo, hi)
        r_new, cache_new = res(x_new)
        cost_new = cost_of(r_new, x_new)
        step = float(np.abs(dx).max())
        if cost_new < cost:
            done = (cost - cost_new) <= ftol * cost or step < xtol
            x, r, cost = x_new, r_new, cost_new
            lam = max(lam / 3.0, 1e-9)
            if done:
                break
            J = jac(x, cache_new)[0]
        else:
            if lam > 1e8 or step < 1e-3 * xtol:
                break
            lam *= 10.0
    return x, r, np.array([cost]), np.array([it])


# ---------------------------------------------------------------------------------------------------
# input checking


def _as_model(model) -> ModelArrays:
    return ModelArrays.from_model(model)


def _targets(A: ModelArrays, uv, cameras=None, features=None) -> np.ndarray:
    """uv (T, c', m', 2) for the given cameras / features (default all) -> (T, c, m, 2) with NaN elsewhere."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim == 3:
        uv = uv[None]
    if cameras is None and features is None and uv.shape[1:] == A._uv_shape:  # the control-loop call
        return uv
    cams = np.arange(A.c) if cameras is None else np.asarray(cameras, dtype=int).reshape(-1)
    feats = np.arange(A.m) if features is None else np.asarray(features, dtype=int).reshape(-1)
    if uv.ndim != 4 or uv.shape[1:] != (len(cams), len(feats), 2):
        raise DVSError(f"target pixels must have shape (T, {len(cams)}, {len(feats)}, 2) (T targets, cameras, "
                       f"features, [u, v]) for this model, found {tuple(uv.shape)}")
    if len(cams) and (cams.min() < 0 or cams.max() >= A.c):
        raise DVSError(f"camera indices must be in 0..{A.c - 1}, found {cams.tolist()}")
    if len(feats) and (feats.min() < 0 or feats.max() >= A.m):
        raise DVSError(f"feature indices must be in 0..{A.m - 1}, found {feats.tolist()}")
    if cameras is None and features is None:
        return uv
    full = np.full((uv.shape[0], A.c, A.m, 2), np.nan)
    full[:, cams[:, None], feats[None, :]] = uv
    return full


@dataclass
class _DLT:
    """Constants of the closed-form multi-camera pose (``_pose_dlt``) and of its exactness check.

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


def _dlt_constants(p_ee: np.ndarray, P: np.ndarray):
    """p_ee (m, 3) features in the end-effector frame, P (c, 3, 4) camera matrices -> _DLT, or None when the
    features do not span a plane (a collinear layout leaves the roll about the line free)."""
    m, c = p_ee.shape[0], P.shape[0]
    if m < 3:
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
    return _DLT(k, K, K * (K + 1) // 2, np.ascontiguousarray(O), np.ascontiguousarray(G16), pm, B3, K // 2 + 2)


def _limits(A: ModelArrays, limits):
    if limits is None:
        return None, None
    lim = np.asarray(limits, dtype=np.float64)
    if lim.shape != (A.n, 2):
        raise DVSError(f"joint limits must have shape ({A.n}, 2) [lower, upper], found {lim.shape}")
    if not (lim[:, 0] <= lim[:, 1]).all():
        raise DVSError("joint limits must have lower <= upper in every row")
    return lim[:, 0].copy(), lim[:, 1].copy()


def _guess(A: ModelArrays, q0, T: int):
    if q0 is None:
        return None
    q0 = np.asarray(q0, dtype=np.float64)
    if q0.ndim == 1:
        q0 = np.broadcast_to(q0, (T, A.n))
    if q0.shape != (T, A.n):
        raise DVSError(f"starting joints must have shape ({T}, {A.n}) (one guess per target), found {q0.shape}")
    if not np.isfinite(q0).all():
        raise DVSError("starting joints must be finite")
    return q0.copy()


def _rms(r: np.ndarray, w: np.ndarray) -> np.ndarray:
    """r (B, ...) masked residuals, w (B, c, m) -> RMS point distance over observed features (B,)."""
    nobs = np.maximum(w.reshape(w.shape[0], -1).sum(-1), 1e-300)
    return np.sqrt((r * r).reshape(r.shape[0], -1).sum(-1) / nobs)


def random_starts(A: ModelArrays, count: int, lo=None, hi=None, rng=None) -> np.ndarray:
    """(count, n) joints uniform in the limits (each clipped to [-pi, pi]) or in [-pi, pi]^n without limits."""
    rng = np.random.default_rng(0) if rng is None else rng
    a = np.full(A.n, -np.pi) if lo is None else np.maximum(lo, -np.pi)
    b = np.full(A.n, np.pi) if hi is None else np.minimum(hi, np.pi)
    if lo is not None:  # limits entirely outside [-pi, pi]
        a, b = np.where(a > b, lo, a), np.where(a > b, hi, b)
    return a + rng.uniform(size=(count, A.n)) * (b - a)


# ---------------------------------------------------------------------------------------------------
# pose from image


def _pose_solve(A: ModelArrays, target: np.ndarray, w: np.ndarray, T0: np.ndarray, max_iter: int = 50):
    """target (B, c, m, 2) (NaN allowed), w (B, c, m), T0 (B, 4, 4) -> T (B, 4, 4), RMS px (B,), iterations."""
    ev = _Img(A, np.nan_to_num(target), w)
    B = T0.shape[0]

    def retract(Tb, d):
        E = np.zeros_like(Tb)
        E[:, :3, :3] = so3_exp_np(d[:, 3:])
        E[:, :3, 3] = d[:, :3]
        E[:, 3, 3] = 1.0
        return Tb @ E

    def jac(x, cache):
        return ev.jac(cache, pose_twists_np(x).reshape(B, 6, 12).transpose(0, 2, 1))

    Tb, r, _, it = _lm(ev.res, jac, T0, retract, max_iter=max_iter)
    return Tb, _rms(r, w), it


_GN1: list = []  # lapack.dposv, cv2.Rodrigues, cv2.SVDecomp, cv2.determinant, lapack.dppsv once imported
_ONES2 = np.ones(2)
_MIN = np.minimum.reduce  # ndarray.min without its Python wrapper (a microsecond per call)
_T_LAST_ROW = np.eye(4)  # copied, then [R | t] written over the top 3 rows
POSE_TOL_PX = 1e-3  # the single-query pose solver stops when the next step would move pixels by less (RMS)


def _gn1_imports():
    if not _GN1:  # imported once (the single-query solvers are timed per call)
        import cv2
        from scipy.linalg import lapack

        _GN1.extend([lapack.dposv, cv2.Rodrigues, cv2.SVDecomp, cv2.determinant, lapack.dppsv])
    return _GN1


def _pose_dlt(A: ModelArrays, t: np.ndarray, tol_px: float = POSE_TOL_PX):
    """Closed-form pose from one target seen by any number of calibrated cameras (a multi-camera DLT).

    t (2 c m,) the target's pixels flattened from (c, m, 2), NaN where not observed. Minimizes the algebraic
    error sum |h_z u - h_u|^2 over the observed coordinates (the pixel error times the depth; linear in the
    unknowns of ``_DLT``): one (K, K) normal-equation solve, then the nearest rotation (SVD). Exact on
    noise-free pixels; on noisy ones a start a few Gauss-Newton steps from the optimum. With one camera (the
    scale of the fitted motion is free) or too few features the system is singular or the fit meaningless:
    ``_dlt_start_ok`` says whether the result may start an iteration.

    Returns (T_world_ee (4, 4), sv (3,) the singular values of the fitted rotation block, rms), or None (no
    usable layout, a singular system). rms is the RMS pixel distance of T to the target when T explains it
    exactly: below ``tol_px^2`` RMS, with at least ``_DLT.min_obs`` features seen, all in front of their
    cameras, a proper rotation (one (16,) @ (16, 4 c m) product of T with ``_DLT.G16``, no Jacobian); else None.
    """
    D = A._dlt
    if D is None:
        return None
    _, _, svd, det, ppsv = _GN1 or _gn1_imports()
    ok = np.isfinite(t)
    tz = np.where(ok, t, 0.0)
    n = D.n
    S = np.concatenate((ok, tz, tz * tz)) @ D.O  # the normal matrix (packed) and the right-hand side
    x, info = ppsv(D.K, S[:n], S[n:, None])  # (LAPACK overwrites S[:n] with the factor)
    if info != 0:
        return None
    T = _T_LAST_ROW.copy()
    R = T[:3, :3]
    if D.k == 3:
        sv, U, Vt = svd(x[:9].reshape(3, 3))
        np.matmul(U, Vt, out=R)
        T[:3, 3] = x[9:, 0]
    else:  # R b3 = (R b1) x (R b2)
        a0, b0, a1, b1, a2, b2 = x[:6, 0].tolist()
        sv, U, Vt = svd(np.array([[a0, b0, a1 * b2 - a2 * b1], [a1, b1, a2 * b0 - a0 * b2],
                                  [a2, b2, a0 * b1 - a1 * b0]]) @ D.B3.T)
        np.matmul(U, Vt, out=R)
        T[:3, 3] = x[6:, 0] - R @ D.p_mean
    # the exactness check: pixels of T, then the residual over the observed coordinates
    h = T.reshape(16) @ D.G16  # [h_u, h_v] per camera, feature; then h_z twice
    q = len(tz)
    hz = h[q:]
    if not _MIN(hz) > MIN_DEPTH:  # a feature at or behind a camera (also NaN)
        return T, sv, None
    r = (h[:q] / hz - tz)[ok]
    nf = 0.5 * len(r)
    cost = r @ r
    if nf < D.min_obs or not cost < tol_px ** 4 * nf or not det(R) > 0:
        return T, sv, None
    return T, sv, math.sqrt(cost / nf)


def _dlt_start_ok(A: ModelArrays, T: np.ndarray, sv: np.ndarray, counts: list) -> bool:
    """Whether a ``_pose_dlt`` fit may start Gauss-Newton: enough features (>= ``_DLT.min_obs``) over two cameras
    or more that see two or more (``counts`` per camera), a fit near a rigid motion (singular values of the
    fitted rotation block in [0.25, 4]) and no reflection."""
    if sum(counts) < A._dlt.min_obs or sum(n >= 2 for n in counts) < 2:
        return False
    (s0,), _, (s2,) = sv.tolist()
    return s0 < 4.0 and s2 > 0.25 and (_GN1 or _gn1_imports())[3](T[:3, :3]) > 0


def _pnp_in_camera(A: ModelArrays, uv: np.ndarray, obs: np.ndarray, i: int):
    """PnP from the features camera i sees in uv (c, m, 2) (obs (c, m) observed): OpenCV's IPPE when they are
    coplanar, SQPnP otherwise. Returns T_world_ee (4, 4), or None with fewer than 4 features or no solution."""
    idx = np.flatnonzero(obs[i])
    if len(idx) < 4:
        return None
    import cv2

    P3, p2 = A.p_ee[idx], np.ascontiguousarray(uv[i, idx])
    ok = False
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):  # IPPE: coplanar features (one marker), 4x faster
        try:
            ok, rvec, tvec = cv2.solvePnP(P3, p2, A._Kmat[i], None, flags=flag)
        except cv2.error:
            ok = False
        if ok:
            break
    if not ok:
        return None
    T_cam_ee = np.eye(4)
    T_cam_ee[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cam_ee[:3, 3] = tvec.reshape(3)
    return A._T_world_cam[i] @ T_cam_ee


def _pose_gn1(A: ModelArrays, target: np.ndarray, T0=None, max_iter: int = 20, tol_px: float = POSE_TOL_PX):
    """One pose solve, Gauss-Newton on the pixel residual with the least numpy work per step.

    target (c, m, 2) (NaN = don't care), T0 (4, 4) T_world_ee: the start; None: the closed-form pose
    (``_pose_dlt``), returned at once when it explains the target to ``tol_px^2`` RMS (exact pixels), else
    the start when it is a usable one (``_dlt_start_ok``), else PnP in the camera that sees the most
    (``_pnp_in_camera``). (On noisy pixels a warm start one servo step away takes fewer steps than the
    closed-form start, so a given T0 is used as it is.) Each iteration is one (3c, 4) @ (4, 7m) product for
    the homogeneous pixels and their derivatives along the 6 body-twist generators, a 6 x 6 Cholesky solve
    and the retraction T exp([rho, phi]) (as ``_pose_solve``). Stops when the residual is below ``tol_px^2``
    RMS per feature (an exact fit: exact pixels), or when the last step moved the pixels by less than ``tol_px`` (the
    error left after it is then ~tol_px^2: quadratic convergence). Returns (T (4, 4), RMS px at T, to second
    order in the last step), or None whenever the plain iteration is not safe, so the caller can run the damped
    solver instead: no start, a feature at or behind a camera, a cost increase, a singular system, no
    convergence in ``max_iter``.
    """
    T = T0
    if T is None:  # the closed-form pose: on exact pixels the answer, checked by its pixel residual
        fit = _pose_dlt(A, target.reshape(-1), tol_px)
        if fit is not None and fit[2] is not None:
            return fit[0], fit[2]
    dposv, rodrigues = (_GN1 or _gn1_imports())[:2]
    c, m = A.c, A.m
    w = np.isfinite(target @ _ONES2)  # (c, m): both coordinates finite
    counts = [sum(row) for row in w.tolist()]  # features per camera (Python: cheaper than a reduction here)
    n_feat = sum(counts)  # the RMS is per observed feature (point distance), as ``_rms``
    if n_feat < 3:
        return None
    tz = np.where(w[..., None], target, 0.0)  # (c, m, 2)
    if T is None:
        if fit is not None and _dlt_start_ok(A, fit[0], fit[1], counts):
            T = fit[0]
        else:  # one camera sees (nearly) all: PnP there
            T = _pnp_in_camera(A, target, w, max(range(c), key=counts.__getitem__))
        if T is None:
            return None
    t0 = tz.transpose(0, 2, 1)  # (c, 2, m)
    tol2 = tol_px * tol_px * n_feat
    fit2 = tol2 * tol_px * tol_px  # an exact fit: residual below tol_px^2 RMS, what a converged step leaves
    E = None
    cost_prev = np.inf
    for _ in range(max_iter):
        HH = ((A._Pst @ T) @ A._Gpose).reshape(c, 3, m, 7)  # [h, dh/dxi_1..6] per camera row, feature
        Z = HH[:, 2, :, 0]
        if min(Z.ravel().tolist()) <= MIN_DEPTH and Z[w].min() <= MIN_DEPTH:
            return None
        HH *= (w / Z)[:, None, :, None]  # unobserved features: zero residual and Jacobian
        r = HH[:, :2, :, 0] - t0  # (c, 2, m)
        r1 = r.reshape(-1)
        cost = r1 @ r1
        if cost < fit2:  # an exact fit (the closed-form start on exact pixels): done before any step
            return T, math.sqrt(cost / n_feat)
        if not cost <= cost_prev * (1.0 + 1e-9) + 1e-18:  # also NaN (an unobserved feature exactly at depth 0)
            return None
        # [r | J] per row: column 0 = uv - t0, columns 1..6 = d(uv)/d(xi) = (dh_uv - uv dh_z) / z; its Gram
        # matrix holds J^T r and J^T J at once
        RJ = HH[:, :2] - HH[:, :2, :, :1] * HH[:, 2:3]
        RJ[..., 0] = r
        RJ = RJ.reshape(-1, 7)
        G = RJ.T @ RJ
        g = G[1:, 0]
        _, dx, info = dposv(G[1:, 1:], g)
        if info != 0:
            return None
        if E is None:
            E = np.eye(4)
        E[:3, :3] = rodrigues(-dx[3:])[0]
        E[:3, 3] = -dx[:3]
        T = T @ E
        dec = dx @ g  # |J dx|^2 (J^T J dx = g): how far the step moves the pixels, squared
        if dec < tol2:
            return T, math.sqrt(max(cost - dec, 0.0) / n_feat)
        cost_prev = cost
    return None


def _pose_candidates(A: ModelArrays, uv: np.ndarray) -> list:
    """Starting poses for one target uv (c, m, 2): the closed-form multi-camera pose (when enough features are
    seen), PnP in each camera with >= 4 features, and the Kabsch fit of features triangulated from >= 2 cameras
    (when >= 3 are). Returns a list of T_world_ee (4, 4)."""
    from durablevs.core.geometry import kabsch, triangulate_dlt

    obs = np.isfinite(uv).all(-1)
    fit = _pose_dlt(A, np.where(obs[..., None], uv, np.nan).reshape(-1))
    out = [fit[0]] if fit is not None and _dlt_start_ok(A, fit[0], fit[1], obs.sum(1).tolist()) else []
    for i in range(A.c):
        T_ = _pnp_in_camera(A, uv, obs, i)
        if T_ is not None:
            out.append(T_)
    # triangulation (linear, DLT) of features seen in >= 2 cameras
    both = obs.sum(0) >= 2
    if both.sum() >= 3 and A.c >= 2:
        P = A._Pst.reshape(A.c, 3, 4)  # K [R | t] per camera
        pts = np.array([triangulate_dlt(P[obs[:, j]], uv[obs[:, j], j]) for j in np.flatnonzero(both)])
        good = np.isfinite(pts).all(-1)
        if good.sum() >= 3:
            out.append(kabsch(A.p_ee[np.nonzero(both)[0][good]], pts[good]))
    return out


def pose_from_image(model, uv, T0=None, *, cameras=None, features=None, max_iter: int = 50):
    """End-effector poses whose predicted feature pixels match ``uv``: a multi-view PnP under the learned model.

    model: DVSModel or ``prepare(model)``. uv (T, c, m, 2) target pixels, NaN = don't care (or a subset of
    ``cameras`` / ``features`` indices). T0 (T, 4, 4) starting poses (warm start). Without T0, a target with
    enough features (>= 8 on a 3-D layout, >= 6 on a planar one, over two cameras or more) starts from the
    closed-form multi-camera pose (``_pose_dlt``: exact on exact pixels, and for one target the fastest call);
    where that start fails or is not enough, each camera with >= 4 features gives a PnP start (OpenCV IPPE or
    SQPnP) and features seen twice a triangulated start, and the best refined one is kept. Returns T_world_ee
    (T, 4, 4) and the RMS pixel residual (T,) (NaN where the target has no usable features).
    """
    A = _as_model(model)
    tgt = _targets(A, uv, cameras, features)
    Tn = tgt.shape[0]
    if T0 is not None:
        T0 = np.asarray(T0, dtype=np.float64)
        if T0.ndim == 2:
            T0 = np.broadcast_to(T0, (Tn, 4, 4))
        if T0.shape != (Tn, 4, 4):
            raise DVSError(f"starting poses must have shape ({Tn}, 4, 4), found {T0.shape}")
    if Tn == 1:  # the control-loop query: closed-form start and a plain Gauss-Newton, when that is safe
        fast = _pose_gn1(A, tgt[0], None if T0 is None else T0[0], max_iter)
        if fast is not None:
            return fast[0][None], np.array([fast[1]])
    w = np.isfinite(tgt).all(-1).astype(float)
    if T0 is not None:
        Tb, res, _ = _pose_solve(A, tgt, w, T0.copy(), max_iter)
        return Tb, np.where(w.reshape(Tn, -1).sum(-1) > 0, res, np.nan)
    starts, owner = [], []
    for t in range(Tn):
        for T_ in _pose_candidates(A, tgt[t]):
            starts.append(T_)
            owner.append(t)
    out = np.tile(np.eye(4), (Tn, 1, 1))
    res = np.full(Tn, np.nan)
    if starts:
        owner = np.array(owner)
        Tb, r, _ = _pose_solve(A, tgt[owner], w[owner], np.stack(starts), max_iter)
        for t in range(Tn):
            k = np.nonzero(owner == t)[0]
            if len(k):
                b = k[np.nanargmin(np.where(np.isfinite(r[k]), r[k], np.inf))]
                out[t], res[t] = Tb[b], r[b]
    return out, res


# ---------------------------------------------------------------------------------------------------
# joints from pose


class _Pts:
    """3-D residuals of the features against target positions p_target (B, m, 3), as a function of the joints."""

    def __init__(self, A: ModelArrays, p_target: np.ndarray):
        self.A, self.pt = A, p_target

    def res(self, q):
        F = _frames(self.A, q)
        ph = self.A._p_ee_h @ np.swapaxes(F[-1], -1, -2)
        return (ph[..., :3] - self.pt).reshape(q.shape[0], -1), (F, ph)

    def jac(self, q, cache):
        F, ph = cache
        B, n = q.shape
        J = _twists(F)[:, :, None] @ ph[None, :, :, :, None]  # (n, B, m, 3, 1)
        return J.reshape(n, B, -1).transpose(1, 2, 0)


def _ik_solve(A: ModelArrays, p_target: np.ndarray, q0: np.ndarray, lo, hi, max_iter=50, reg=0.0):
    """p_target (B, m, 3) -> q (B, n), RMS point distance (B,), iterations (B,)."""
    ev = _Pts(A, p_target)
    q, r, _, it = _lm(ev.res, ev.jac, q0, lambda x, d: x + d, lo=lo, hi=hi, x_ref=q0.copy() if reg else None,
                      reg=reg, max_iter=max_iter, xtol=1e-9)
    return q, np.sqrt((r * r).sum(-1) / A.m), it


def joints_from_pose(model, T_world_ee, q0=None, limits=None, *, n_starts: int = 32, seed: int = 0,
                     max_iter: int = 100):
    """Inverse kinematics under the learned model: joints whose end-effector pose is ``T_world_ee`` (T, 4, 4).

    The residual is the 3-D distance of the m features (``p_ee``) from where the target pose puts them, so
    position and orientation are weighted by the geometry of the features themselves. With q0 (T, n) (or
    (n,)): one solve from there, which returns the solution nearest the guess; without: ``n_starts`` random
    starts per target and the best residual. limits (n, 2) optional. Returns q (T, n), RMS residual in
    model units (T,).
    """
    A = _as_model(model)
    Tt = np.asarray(T_world_ee, dtype=np.float64)
    if Tt.ndim == 2:
        Tt = Tt[None]
    if Tt.ndim != 3 or Tt.shape[1:] != (4, 4):
        raise DVSError(f"target poses must have shape (T, 4, 4), found {Tt.shape}")
    Tn = Tt.shape[0]
    lo, hi = _limits(A, limits)
    p_t = A.p_ee @ np.swapaxes(Tt[:, :3, :3], -1, -2) + Tt[:, None, :3, 3]
    g = _guess(A, q0, Tn)
    if g is not None:
        if lo is not None:
            g = np.clip(g, lo, hi)
        q, res, _ = _ik_solve(A, p_t, g, lo, hi, max_iter, reg=1e-9)
        return q, res
    S = int(n_starts)
    if S < 1:
        raise DVSError(f"n_starts must be >= 1, found {n_starts}")
    starts = random_starts(A, Tn * S, lo, hi, np.random.default_rng(seed))
    q, res, _ = _ik_solve(A, np.repeat(p_t, S, 0), starts, lo, hi, max_iter)
    best = np.argmin(res.reshape(Tn, S), 1)
    sel = np.arange(Tn) * S + best
    return q[sel], res[sel]


# ---------------------------------------------------------------------------------------------------
# joints from image


def _image_solve(A: ModelArrays, tgt: np.ndarray, w: np.ndarray, q0: np.ndarray, lo, hi, max_iter: int,
                 reg: float, robust=None, tgt0=None, x_ref=None):
    """tgt (B, c, m, 2) (NaN allowed; ``tgt0`` = it with NaN -> 0 if at hand), w (B, c, m), q0 (B, n)
    -> q (B, n), RMS px (B,), iterations (B,). ``reg`` (px^2 / rad^2) adds reg |q - x_ref|^2 (x_ref (B, n),
    default q0): a Gaussian prior on the joints."""
    B, n = q0.shape
    ev = _Img(A, np.nan_to_num(tgt) if tgt0 is None else tgt0, w)

    def res(q):
        F = _frames(A, q)
        r, cache = ev.res(F[-1])
        return r, (F, cache)

    def jac(q, cache):
        return ev.jac(cache[1], _joint_xiT(cache[0]))

    x_ref = (q0 if x_ref is None else np.asarray(x_ref, dtype=np.float64)).copy() if reg else None
    if robust is None:
        q, r, _, it = _lm(res, jac, q0, _add, lo=lo, hi=hi, x_ref=x_ref, reg=reg, max_iter=max_iter)
        return q, _rms(r, w), it
    # Huber M-estimate by iteratively reweighted least squares, weights min(1, k / |e|) per feature, from the
    # residuals at the start (a warm start sees an outlier at once; an l2 solve first could be dragged away)
    k = float(robust)
    q, it = q0.copy(), np.zeros(B, dtype=np.int64)
    wk = w
    for p in range(8):
        r, _ = res(q)
        e = np.sqrt((r.reshape(B, A.c, A.m, 2) ** 2).sum(-1))
        e = np.where(w > 0, e / np.maximum(np.sqrt(wk), 1e-300), 0.0)  # unweighted error
        w_new = w * np.where(e > k, k / np.maximum(e, 1e-300), 1.0)
        if p and np.abs(w_new - wk).max() < 1e-3:
            break
        wk = w_new
        ev.set_weights(np.sqrt(wk))
        q, _, _, it2 = _lm(res, jac, q, _add, lo=lo, hi=hi, x_ref=x_ref, reg=reg, max_iter=max_iter)
        it = it + it2
    ev.set_weights(w)
    r, _ = res(q)
    return q, _rms(r, w), it


def _add(x, d):
    return x + d


def joints_from_image(model, uv, q0=None, limits=None, *, n_starts: int = 16, cameras=None, features=None,
                      method: str = "numpy", max_iter: int = 50, seed: int = 0, fallback_px: float | None = None,
                      robust: float | None = None, prefer=None, return_info: bool = False):
    """Joints whose predicted feature pixels match ``uv`` (the paper's inference, eq. inf_optimization).

    model: DVSModel or ``prepare(model)``. uv (T, c, m, 2) target pixels, NaN = don't care (or a subset given
    by ``cameras`` / ``features`` indices). q0 (T, n) or (n,) guesses: warm start, one solve per target, which
    returns the solution nearest the guess. Without q0, multi-start: the target pose is found by
    ``pose_from_image``, ``n_starts`` random configurations are pulled onto it by ``joints_from_pose`` and
    refined on the pixels, and the best pixel residual wins (targets with no pose start from the random
    configurations directly); with ``prefer`` (T, n) or (n,), e.g. the robot's home, the candidate nearest it
    among those whose residual is within max(1.5 x best, best + 0.25 px) (several IK branches explain an image
    about equally well; a learned model is most accurate on the branch it was trained on). limits (n, 2):
    every iterate stays inside. ``fallback_px``: with q0, targets whose
    warm residual is above it are re-solved multi-start, keeping, among candidates with residual <= max(
    fallback_px, 1.5 x best), the one nearest the guess. ``robust``: Huber scale in px (iteratively
    reweighted, from the start).
    method: "numpy" (fast path), "torch" (generic LM, forward-mode autodiff) or "lbfgs" (autograd + L-BFGS,
    the paper's method; no limits other than a clip at the end).
    Returns q (T, n), RMS pixel residual (T,) (and a dict with iterations and seconds if ``return_info``).
    """
    t_start = time.perf_counter()
    A = _as_model(model)
    tgt = _targets(A, uv, cameras, features)
    Tn = tgt.shape[0]
    lo, hi = _limits(A, limits)
    fin = np.isfinite(tgt)
    w = fin.all(-1).astype(float)
    nobs = w.reshape(Tn, -1).sum(-1)
    g = _guess(A, q0, Tn)
    if method not in METHODS:
        raise DVSError(f"unknown inference method {method!r}; expected one of {', '.join(METHODS)}")
    if method != "numpy":
        if g is None:
            raise DVSError(f"method {method!r} needs starting joints q0; the multi-start search uses the numpy path")
        q, res, it = _torch_solve(A, tgt, g, lo, hi, method, max_iter)
    elif g is not None:
        if lo is not None:
            g = np.clip(g, lo, hi)
        q, res, it = _image_solve(A, tgt, w, g, lo, hi, max_iter, REG, robust, np.where(fin, tgt, 0.0))
        if fallback_px is not None:
            bad = np.nonzero(~(res <= fallback_px) & (nobs > 0))[0]
            if len(bad):
                qc, rc = _multistart(A, tgt[bad], w[bad], lo, hi, n_starts, max_iter, seed, robust, keep_all=True,
                                     prefer=g[bad])
                for k, t in enumerate(bad):
                    cand_q = np.concatenate([q[t][None], qc[k]])
                    cand_r = np.concatenate([res[t][None], rc[k]])
                    ok = cand_r <= max(fallback_px, 1.5 * np.nanmin(cand_r))
                    d = np.linalg.norm(cand_q - g[t], axis=-1)
                    b = np.argmin(np.where(ok, d, np.inf))
                    q[t], res[t] = cand_q[b], cand_r[b]
    else:
        pref = None if prefer is None else _guess(A, prefer, Tn)
        q, res = _multistart(A, tgt, w, lo, hi, n_starts, max_iter, seed, robust, prefer=pref)
        it = np.full(Tn, -1)
    res = np.where(nobs > 0, res, np.nan)
    if return_info:
        return q, res, {"iterations": np.asarray(it), "seconds": time.perf_counter() - t_start}
    return q, res


def _multistart(A: ModelArrays, tgt, w, lo, hi, n_starts, max_iter, seed, robust, keep_all=False, prefer=None):
    """Multi-start search for T targets: pose -> IK from S random starts -> image refinement; best residual."""
    Tn = tgt.shape[0]
    S = int(n_starts)
    if S < 1:
        raise DVSError(f"n_starts must be >= 1, found {n_starts}")
    rng = np.random.default_rng(seed)
    starts = random_starts(A, Tn * S, lo, hi, rng)
    T_pose, pres = pose_from_image(A, tgt)
    have = np.isfinite(pres)
    if have.any():
        idx = np.nonzero(np.repeat(have, S))[0]
        p_t = A.p_ee @ np.swapaxes(T_pose[:, :3, :3], -1, -2) + T_pose[:, None, :3, 3]
        qi, _, _ = _ik_solve(A, np.repeat(p_t, S, 0)[idx], starts[idx], lo, hi, 60)
        starts[idx] = qi
    if prefer is not None:  # the preferred joints are a start too (a warm solve from there)
        p0 = prefer if lo is None else np.clip(prefer, lo, hi)
        starts = np.concatenate([starts.reshape(Tn, S, A.n), p0[:, None]], 1).reshape(-1, A.n)
        S += 1
    tb = np.repeat(tgt, S, 0)
    wb = np.repeat(w, S, 0)
    q, res, _ = _image_solve(A, tb, wb, starts, lo, hi, max(max_iter, 50), 0.0, robust)
    res = np.where(np.isfinite(res), res, np.inf).reshape(Tn, S)
    q = q.reshape(Tn, S, A.n)
    ref = np.zeros(A.n) if prefer is None else prefer[:, None, :]
    q = wrap_near(q, ref, lo, hi)
    if keep_all:
        return q, res
    best = np.argmin(res, 1)
    if prefer is not None:  # among equally good explanations, the one nearest the preferred joints
        tie = res <= np.maximum(1.5 * res[np.arange(Tn), best], res[np.arange(Tn), best] + TIE_PX)[:, None]
        d = np.linalg.norm(q - prefer[:, None, :], axis=-1)
        best = np.argmin(np.where(tie, d, np.inf), 1)
    return q[np.arange(Tn), best], res[np.arange(Tn), best]


def wrap_near(q: np.ndarray, ref: np.ndarray, lo=None, hi=None) -> np.ndarray:
    """Shift each revolute joint of q (..., n) by multiples of 2 pi to be nearest ref (n,) or (..., n), where the
    shifted value stays within the limits: the same pose, the same pixels (the DH transform sees cos, sin only)."""
    qn = ref + np.remainder(q - ref + np.pi, 2 * np.pi) - np.pi
    if lo is not None:
        qn = np.where((qn >= lo) & (qn <= hi), qn, q)
    return qn


# ---------------------------------------------------------------------------------------------------
# the generic torch paths (switch back to autograd; tests compare them with the numpy path)


def _torch_solve(A: ModelArrays, tgt: np.ndarray, q0: np.ndarray, lo, hi, method: str, max_iter: int):
    import torch

    from durablevs.learning.learn import pixel_residual
    from durablevs.core.model import predict
    from durablevs.solvers import Var, lbfgs_minimize, levenberg_marquardt

    P = A.torch_model().params()
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    obs = torch.as_tensor(np.isfinite(tgt).all(-1).astype(np.float64))
    obs_uv = t(np.nan_to_num(tgt))
    q_ref = t(q0)
    lo_t = None if lo is None else t(lo)
    hi_t = None if hi is None else t(hi)
    sreg = math.sqrt(REG)

    def residual(v):
        q = v["q"]
        uv, front, depth = predict(q, P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world)
        parts = [pixel_residual(uv, front, depth, obs_uv, obs, P.K), sreg * (q - q_ref)]
        if lo_t is not None:  # exterior penalty: the generic solvers have no bounds (the numpy path projects)
            parts.append(1e4 * (torch.relu(q - hi_t) + torch.relu(lo_t - q)))
        if sum(p.shape[1] for p in parts) % 2:
            parts.append(torch.zeros(q.shape[0], 1, dtype=q.dtype))
        return torch.cat(parts, 1), None

    var = Var(t(q0).clone())
    if method == "torch":
        out = levenberg_marquardt(residual, {}, {"q": var}, max_iter=max_iter, ftol=1e-14)
    else:
        out = lbfgs_minimize(residual, {}, {"q": var}, max_iter=max(max_iter, 500), ftol=1e-14)
    q = out.values["q"].detach().numpy().copy()
    if lo is not None:
        q = np.clip(q, lo, hi)
    return q, image_residual(A, q, tgt), np.full(q.shape[0], out.iterations)


def image_residual(model, q: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """RMS pixel distance (T,) between the model's pixels at joints q (T, n) and uv (T, c, m, 2) (NaN ignored)."""
    A = _as_model(model)
    q = np.asarray(q, dtype=np.float64).reshape(-1, A.n)
    w = np.isfinite(uv).all(-1).astype(float)
    r, _ = _Img(A, np.nan_to_num(uv), w).res(fk_np(A, q))
    return np.where(w.reshape(w.shape[0], -1).sum(-1) > 0, _rms(r, w), np.nan)


# ---------------------------------------------------------------------------------------------------
# benchmark


def _time_calls(fn, items, warmup: int = 3):
    for it in items[:warmup]:
        fn(it)
    ts, outs = [], []
    for it in items:
        t0 = time.perf_counter()
        outs.append(fn(it))
        ts.append(time.perf_counter() - t0)
    ts = np.array(ts) * 1e3
    return {"median_ms": float(np.median(ts)), "p95_ms": float(np.percentile(ts, 95)), "mean_ms": float(ts.mean()),
            "repeats": len(ts)}, outs


def benchmark_queries(model, repeats: int = 50, *, joints=None, pixels=None, warm_sigma: float = 0.05, seed: int = 0,
                      lbfgs_repeats: int | None = None, include_cold: bool = True) -> dict:
    """Time each inference query for one target at a time, ours and the paper's L-BFGS reference, in one run.

    model: DVSModel. joints (R, n): configurations to query; pixels (R, c, m, 2): the targets observed there
    (e.g. a held-out dataset: real detections, with their noise); without pixels the model's own predictions
    at the joints are the targets. Default joints: ``repeats`` random configurations with every feature in
    front of every camera (and inside the image when the model knows its image size). Warm starts are the true
    joints + N(0, warm_sigma^2) rad per joint (one servo step away). Every query is timed on its own (T = 1),
    after 3 warm-up calls, on the prepared model arrays (``prepare``, timed separately as ``prepare``).

    Returns a dict: for each of ``prepare``, ``pose_from_image`` (warm: T0 = true pose perturbed by the same
    joint noise), ``pose_from_image_cold``, ``joints_from_pose`` (warm), ``joints_from_image`` (warm, numpy
    LM: ours), ``joints_from_image_torch`` (warm, generic LM with autodiff), ``joints_from_image_lbfgs``
    (warm, autograd + L-BFGS: the paper's method) and ``joints_from_image_cold`` (multi-start, no guess):
    ``{"median_ms", "p95_ms", "mean_ms", "repeats", "residual_px_median"}`` (``residual_units_median`` for
    joints from pose; the L-BFGS entry adds ``ours_residual_px_median_same_targets`` and
    ``max_joint_difference_to_ours_rad`` over the targets it was timed on); plus ``speedup_vs_lbfgs`` (median
    L-BFGS time / median ours), ``setup`` (n, m, c, warm_sigma, threads, numpy/torch versions) and
    ``paper_ms`` (the paper's Table II, for reference).
    """
    import torch

    A = prepare(model)
    rng = np.random.default_rng(seed)
    R = int(repeats)
    if R < 1:
        raise DVSError(f"repeats must be >= 1, found {repeats}")
    if joints is None:
        joints = _visible_joints(A, R, rng)
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 2 or joints.shape[1] != A.n:
        raise DVSError(f"benchmark joints must have shape (R, {A.n}), found {joints.shape}")
    R = joints.shape[0]
    if pixels is None:
        uv, _, front = image_jacobian_np(A, joints)
        uv = np.where(front[..., None], uv, np.nan)
    else:
        uv = np.asarray(pixels, dtype=np.float64)
        if uv.shape != (R, A.c, A.m, 2):
            raise DVSError(f"benchmark pixels must have shape ({R}, {A.c}, {A.m}, 2), found {uv.shape}")
    q_warm = joints + rng.normal(0.0, warm_sigma, joints.shape)
    T_true = fk_np(A, joints)
    T_warm = fk_np(A, q_warm)
    out = {}
    out["prepare"], _ = _time_calls(lambda i: prepare(A.torch_model()), list(range(min(R, 20))))
    items = list(range(R))
    st, res = _time_calls(lambda i: pose_from_image(A, uv[i:i + 1], T_warm[i:i + 1])[1][0], items)
    out["pose_from_image"] = {**st, "residual_px_median": float(np.median(res))}
    if include_cold:
        st, res = _time_calls(lambda i: pose_from_image(A, uv[i:i + 1])[1][0], items)
        out["pose_from_image_cold"] = {**st, "residual_px_median": float(np.median(res))}
    st, res = _time_calls(lambda i: joints_from_pose(A, T_true[i:i + 1], q_warm[i:i + 1])[1][0], items)
    out["joints_from_pose"] = {**st, "residual_units_median": float(np.median(res))}
    st, res = _time_calls(lambda i: joints_from_image(A, uv[i:i + 1], q_warm[i:i + 1])[1][0], items)
    out["joints_from_image"] = {**st, "residual_px_median": float(np.median(res))}
    Rl = R if lbfgs_repeats is None else max(1, min(R, int(lbfgs_repeats)))
    items_l = list(range(Rl))
    st, res = _time_calls(lambda i: joints_from_image(A, uv[i:i + 1], q_warm[i:i + 1], method="torch")[1][0],
                          items_l, 1)
    out["joints_from_image_torch"] = {**st, "residual_px_median": float(np.median(res))}
    st, outs = _time_calls(lambda i: joints_from_image(A, uv[i:i + 1], q_warm[i:i + 1], method="lbfgs"), items_l, 1)
    res = [o[1][0] for o in outs]
    ours = [joints_from_image(A, uv[i:i + 1], q_warm[i:i + 1]) for i in items_l]
    out["joints_from_image_lbfgs"] = {
        **st, "residual_px_median": float(np.median(res)),
        "ours_residual_px_median_same_targets": float(np.median([o[1][0] for o in ours])),
        "max_joint_difference_to_ours_rad": float(max(np.abs(o[0] - p[0]).max() for o, p in zip(outs, ours)))}
    if include_cold:
        st, res = _time_calls(lambda i: joints_from_image(A, uv[i:i + 1])[1][0], items[: max(1, min(R, 20))], 1)
        out["joints_from_image_cold"] = {**st, "residual_px_median": float(np.median(res))}
    out["speedup_vs_lbfgs"] = out["joints_from_image_lbfgs"]["median_ms"] / out["joints_from_image"]["median_ms"]
    out["setup"] = {"n": A.n, "m": A.m, "c": A.c, "warm_sigma_rad": warm_sigma,
                    "torch_threads": torch.get_num_threads(), "numpy": np.__version__, "torch": torch.__version__}
    out["paper_ms"] = {"pose_from_image": 0.5, "joints_from_pose": 101.2, "joints_from_image": 102.5}
    return out


def _visible_joints(A: ModelArrays, R: int, rng) -> np.ndarray:
    """R random joint configurations, N(0, 0.6^2) rad per joint, whose features are all in front of the cameras
    and at least half inside the images (when the model knows its image size). Pass real joints when you can."""
    out = []
    centre = np.zeros(A.n)
    for _ in range(200):
        q = centre + rng.normal(0.0, 0.6, (max(4 * R, 64), A.n))
        uv, _, front = image_jacobian_np(A, q)
        ok = front.all((1, 2))
        if A.image_size is not None:
            W = np.asarray(A.image_size)[:, 0][None, :, None]
            H = np.asarray(A.image_size)[:, 1][None, :, None]
            inside = (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
            ok &= inside.mean((1, 2)) >= 0.5
        out.extend(q[ok])
        if len(out) >= R:
            return np.array(out[:R])
    if not out:
        raise DVSError("benchmark: found no joint configuration with the features in front of the cameras; "
                       "pass joints=")
    return np.array((out * R)[:R])


def _main(argv=None) -> int:
    """``python -m durablevs.inference.infer [--model M.json --data D.npz] [--repeats R] [--json]``: the speed table.

    Default: a synthetic UR5 cell (2 cameras, 3 markers: n = 6, m = 12, c = 2), a model learned from 50 samples
    with 0.4 px noise, and the queries at 100 held-out noisy samples (their joints and detected pixels).
    """
    import argparse
    import json
    import os

    import torch

    torch.set_num_threads(int(os.environ.get("DVS_THREADS", "1")))
    ap = argparse.ArgumentParser(prog="python -m durablevs.inference.infer", description=_main.__doc__.split("\n")[0])
    ap.add_argument("--model", help="model file; default: learn one on a synthetic UR5 cell")
    ap.add_argument("--data", help="dataset whose joints (and pixels) are the queries")
    ap.add_argument("--robot", default="ur5")
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--lbfgs-repeats", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.model:
        from durablevs.io.model_file import load_model

        model = load_model(a.model)
    else:
        from durablevs.learning.learn import learn
        from durablevs.sim.synthetic import make_cell

        cell = make_cell(a.robot, 2, a.seed)
        model = learn(cell.dataset(50, a.seed + 1, 0.4)).model
    joints = pixels = None
    if a.data:
        from durablevs.io.dataset import load_dataset

        ds = load_dataset(a.data, require_pixels=False)
        joints, pixels = ds.joints[: a.repeats], None if ds.pixels is None else ds.pixels[: a.repeats]
    elif not a.model:
        te = cell.dataset(a.repeats, a.seed + 2, 0.4)
        joints, pixels = te.joints, te.pixels
    out = benchmark_queries(model, a.repeats, joints=joints, pixels=pixels, seed=a.seed, lbfgs_repeats=a.lbfgs_repeats)
    if a.json:
        print(json.dumps(out))
    else:
        print(f"{'query (one target)':<28}{'median ms':>10}{'p95 ms':>9}{'residual':>11}")
        for k, v in out.items():
            if isinstance(v, dict) and "median_ms" in v:
                res = v.get("residual_px_median", v.get("residual_units_median", float("nan")))
                print(f"{k:<28}{v['median_ms']:>10.3f}{v['p95_ms']:>9.3f}{res:>11.2e}")
        print(f"speed-up of joints_from_image over L-BFGS (medians): {out['speedup_vs_lbfgs']:.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
