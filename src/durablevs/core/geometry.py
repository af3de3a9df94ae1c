"""Rotations, rigid transforms, the DH link transform, the pinhole projection and OpenCV lens distortion.

Pure functions on float64 tensors with arbitrary leading batch axes ``...``.
Conventions: ``T_a_b`` (..., 4, 4) maps points in frame b into frame a; rotation vectors
(axis * angle, radians) are the tangent coordinates of SO(3); se(3) tangents are ordered
``[rho (translation), phi (rotation)]``.

Every function is singularity safe: ``so3_exp`` at the identity uses the Taylor series of its
coefficients (the ``torch.where`` on a *safe* angle avoids the NaN gradients of the unused
branch, kornia #4404), and ``so3_log`` near a half turn is left to callers that need it
(we convert with SciPy, which handles pi, outside of any differentiated path).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

Tensor = torch.Tensor

_SMALL = 1e-6  # below this squared angle the series expansions are exact to float64


def skew(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix, ``skew(w) @ v == w x v``."""
    z = torch.zeros_like(w[..., 0])
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack(
        [torch.stack([z, -wz, wy], -1), torch.stack([wz, z, -wx], -1), torch.stack([-wy, wx, z], -1)],
        -2,
    )


def so3_exp(phi: Tensor) -> Tensor:
    """Rodrigues' formula. phi (..., 3) rotation vector -> R (..., 3, 3).

    A = sin(t)/t and B = (1-cos t)/t^2 switch to their Taylor series below t^2 = 1e-6.
    """
    t2 = (phi * phi).sum(-1)
    small = t2 < _SMALL
    t2s = torch.where(small, torch.ones_like(t2), t2)
    ts = torch.sqrt(t2s)
    A = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(ts) / ts)
    B = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(ts)) / t2s)
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(K.shape)
    return eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


def se3_exp(xi: Tensor) -> Tensor:
    """xi (..., 6) = [rho, phi] -> T (..., 4, 4). Translation is taken as ``rho`` directly.

    This is the "decoupled" retraction R = exp(phi), t = rho used for poses in the solvers: it has
    the same tangent space at the identity as the true SE(3) exponential and is cheaper.
    """
    return make_T(so3_exp(xi[..., 3:]), xi[..., :3])


def make_T(R: Tensor, t: Tensor) -> Tensor:
    """R (..., 3, 3), t (..., 3) -> T (..., 4, 4)."""
    top = torch.cat([R, t[..., None]], -1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def invert_T(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (..., 4, 4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = R.transpose(-1, -2)
    return make_T(Rt, -(Rt @ t[..., None])[..., 0])


def transform_points(T: Tensor, p: Tensor) -> Tensor:
    """Apply T (..., 4, 4) to points p (..., m, 3) -> (..., m, 3)."""
    return p @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def dh_transform(theta: Tensor, d: Tensor, a: Tensor, alpha: Tensor) -> Tensor:
    """Standard (distal) Denavit-Hartenberg link transform, broadcast over all inputs.

    T_{i-1,i} = Rz(theta) Tz(d) Tx(a) Rx(alpha)  (Hartenberg & Denavit 1955; Spong, Robot Modeling
    and Control, eq. 3.10). Returns (..., 4, 4).
    """
    theta, d, a, alpha = torch.broadcast_tensors(theta, d, a, alpha)
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = torch.cos(alpha), torch.sin(alpha)
    z = torch.zeros_like(ct)
    o = torch.ones_like(ct)
    rows = [
        torch.stack([ct, -st * ca, st * sa, a * ct], -1),
        torch.stack([st, ct * ca, -ct * sa, a * st], -1),
        torch.stack([z, sa, ca, d], -1),
        torch.stack([z, z, z, o], -1),
    ]
    return torch.stack(rows, -2)


def project(K4: Tensor, p_cam: Tensor) -> tuple[Tensor, Tensor]:
    """Pinhole projection with explicit handling of points at or behind the camera.

    K4 (..., 4) = [fx, fy, cx, cy]; p_cam (..., 3) points in the camera frame (z forward).
    Returns (uv (..., 2), in_front (...) bool). Points with z <= MIN_DEPTH are *not* projected
    through a tiny epsilon: their uv is computed from a clamped depth so that it stays finite
    and differentiable, and ``in_front`` is False so callers mask them out of residuals
    (and the model reports them as not visible).
    """
    z = p_cam[..., 2]
    in_front = z > MIN_DEPTH
    zs = torch.where(in_front, z, torch.full_like(z, MIN_DEPTH))
    u = K4[..., 0] * p_cam[..., 0] / zs + K4[..., 2]
    v = K4[..., 1] * p_cam[..., 1] / zs + K4[..., 3]
    return torch.stack([u, v], -1), in_front


MIN_DEPTH = 1e-6
"""Smallest depth (in model units, z along the optical axis) at which a point counts as in front."""


# --------------------------------------------------------------------------------------------
# lens distortion (OpenCV plumb_bob / rational_polynomial)

N_DIST = 8
"""Distortion coefficients per camera, OpenCV's order: k1, k2, p1, p2, k3, k4, k5, k6 (plumb_bob is the first 5)."""
DIST_MODELS = {  # model -> which of the 8 coefficients it frees
    "none": (),
    "radial": (0, 1),
    "plumb_bob": (0, 1, 2, 3, 4),
    "rational": (0, 1, 2, 3, 4, 5, 6, 7),
}
DIST_MODEL_ORDER = ("none", "radial", "plumb_bob", "rational")


def dist_mask(model: str) -> np.ndarray:
    """A distortion model name (``DIST_MODELS``) -> (8,) bool, the coefficients it frees."""
    m = np.zeros(N_DIST, bool)
    m[list(DIST_MODELS[model])] = True
    return m


def distortion_terms(x, y, d):
    """OpenCV's distortion of normalised image points (Brown-Conrady with the rational radial factor; OpenCV
    ``projectPoints`` docs, "Detailed Description" of calib3d) and its partial derivatives.

    Pure arithmetic, so it works on numpy arrays and torch tensors alike (and autodiff goes through it).
    x, y (...) normalised coordinates X/Z, Y/Z; d: 8 coefficients k1, k2, p1, p2, k3, k4, k5, k6, each a scalar
    or an array broadcasting against x. With r2 = x^2 + y^2 and s = (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 +
    k5 r4 + k6 r6):  xd = x s + 2 p1 x y + p2 (r2 + 2 x^2),  yd = y s + p1 (r2 + 2 y^2) + 2 p2 x y.
    Returns (xd, yd, dxd_dx, dxd_dy, dyd_dx, dyd_dy, s, inv_den, num): the last three give the coefficient
    partials (``distortion_coeff_partials``)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    r4 = r2 * r2
    r6 = r4 * r2
    num = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
    inv_den = 1.0 / (1.0 + k4 * r2 + k5 * r4 + k6 * r6)
    s = num * inv_den
    # ds/dr2 = (num' den - num den') / den^2
    ds = ((k1 + 2.0 * k2 * r2 + 3.0 * k3 * r4) - s * (k4 + 2.0 * k5 * r2 + 3.0 * k6 * r4)) * inv_den
    xd = x * s + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
    yd = y * s + p1 * (r2 + 2.0 * y2) + 2.0 * p2 * xy
    dxd_dx = s + 2.0 * x2 * ds + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = 2.0 * xy * ds + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dx = 2.0 * xy * ds + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = s + 2.0 * y2 * ds + 6.0 * p1 * y + 2.0 * p2 * x
    return xd, yd, dxd_dx, dxd_dy, dyd_dx, dyd_dy, s, inv_den, num


def distortion_coeff_partials(x, y, inv_den, num):
    """The partials of (xd, yd) w.r.t. the 8 coefficients: two lists of 8 arrays (k1, k2, p1, p2, k3, k4, k5, k6),
    from ``distortion_terms``'s inv_den and num at the same x, y."""
    x2, y2, xy = x * x, y * y, x * y
    r2 = x2 + y2
    r4 = r2 * r2
    r6 = r4 * r2
    a = inv_den
    b = -num * inv_den * inv_den
    zero = 0.0 * x
    ds = [r2 * a, r4 * a, zero, zero, r6 * a, r2 * b, r4 * b, r6 * b]
    gx = [x * v for v in ds]
    gy = [y * v for v in ds]
    gx[2], gx[3] = 2.0 * xy, r2 + 2.0 * x2
    gy[2], gy[3] = r2 + 2.0 * y2, 2.0 * xy
    return gx, gy


def project_distorted(K4: Tensor, dist: Tensor, p_cam: Tensor) -> tuple[Tensor, Tensor]:
    """``project`` through OpenCV distortion: K4 (..., 4), dist (..., 8) [k1, k2, p1, p2, k3, k4, k5, k6],
    p_cam (..., 3) -> (uv (..., 2), in_front (...)). Equals ``cv2.projectPoints`` for points in front."""
    z = p_cam[..., 2]
    in_front = z > MIN_DEPTH
    zs = torch.where(in_front, z, torch.full_like(z, MIN_DEPTH))
    x, y = p_cam[..., 0] / zs, p_cam[..., 1] / zs
    xd, yd = distortion_terms(x, y, dist.unbind(-1))[:2]
    return torch.stack([K4[..., 0] * xd + K4[..., 2], K4[..., 1] * yd + K4[..., 3]], -1), in_front


# --------------------------------------------------------------------------------------------
# numpy helpers (outside differentiated paths)


def rotvec_from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3), robust at a half turn (SciPy)."""
    R = np.asarray(R, dtype=np.float64)
    shp = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shp + (3,))


def matrix_from_rotvec(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    shp = r.shape[:-1]
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_matrix().reshape(shp + (3, 3))


def np_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def np_inv(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return np_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def np_dh(theta, d, a, alpha) -> np.ndarray:
    return dh_transform(*(torch.as_tensor(np.asarray(x, dtype=np.float64)) for x in (theta, d, a, alpha))).numpy()


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_cam_world (4, 4) of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_world_cam = np.stack([x, y, z], 1)
    return np_inv(np_T(R_world_cam, eye))


def kabsch(P: np.ndarray, Q: np.ndarray, scale: bool = False):
    """Rigid T (4, 4) minimising sum |T P_k - Q_k|^2 for P, Q (k, 3), k >= 3 (Arun et al. 1987).

    ``scale=True``: the similarity instead (Umeyama 1991), minimising sum |s R P_k + t - Q_k|^2; returns
    (s, T) with T = [R | t] (4, 4) the rotation and translation of the similarity."""
    cp, cq = P.mean(0), Q.mean(0)
    Pc, Qc = P - cp, Q - cq
    H = Pc.T @ Qc
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    if not scale:
        return np_T(R, cq - R @ cp)
    s = float(np.trace(np.diag(S) @ D) / max(float((Pc ** 2).sum()), 1e-300))
    return s, np_T(R, cq - s * R @ cp)


def triangulate_dlt(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from V >= 2 views: P (V, 3+, 4) projection matrices (rows 0-2
    used: [R | t] for normalised points, K [R | t] for pixels), x (V, 2) the point in each view. Returns (3,),
    NaN when the solution is at infinity. (OpenCV's triangulatePoints takes two views only.)"""
    A = np.concatenate([x[:, :1] * P[:, 2, :] - P[:, 0, :], x[:, 1:] * P[:, 2, :] - P[:, 1, :]])
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[-1]
    return Xh[:3] / Xh[3] if abs(Xh[3]) > 1e-12 else np.full(3, np.nan)
