"""Analytic Jacobians of the pixel residuals (the fast path of the learning stages).

Index letters: T samples, n joints, m features, c cameras. Tangent conventions are those of
``solvers.lm.Var``: euclidean parameters by entry; ``se3_left`` camera poses T_cam_world <- exp(d) T
(d = [rho, phi], so a camera-frame point Y moves by rho + phi x Y); ``se3_right`` poses
T_world_ee <- T exp(d) (a world point moves by R (rho + phi x p)).

Kinematics (standard DH, row i = joint i): with world frames F_k = T_world_base L_1 ... L_k from ``fk_frames``,
a world point X on the end-effector moves, per unit of
* theta_i: about axis z_{i-1} through o_{i-1}:  z_{i-1} x (X - o_{i-1})
* d_i:     along z_{i-1}:                        z_{i-1}
* a_i:     along x_i:                            x_i
* alpha_i: about axis x_i through o_i:           x_i x (X - o_i)
(Spong, Hutchinson & Vidyasagar, ch. 3-4; the same reasoning as the geometric Jacobian of joint i). These hold
for prismatic rows too (d_i = d_offset + q_i only changes where the frames are): ``joint_types`` only changes
the frames.

Distorted cameras (``dist`` (c, 8), OpenCV order k1, k2, p1, p2, k3, k4, k5, k6; ``core.geometry``): with
(x, y) = Y[:2] / Z, (xd, yd) the distorted point and D = d(xd, yd)/d(x, y), d(u, v)/dY = diag(f) D
[[1, 0, -x], [0, 1, -y]] / Z, d(u, v)/d(fx, fy, cx, cy) = [xd, 0, 1, 0; 0, yd, 0, 1] and d(u, v)/d dist =
diag(f) d(xd, yd)/d dist. ``dist`` None is the pinhole.

Each function returns Jacobians with the residual layout of ``core.residuals.pixel_residual``:
(T, c*m*2, *tangent_shape), observed entries only (others zero). ``tests/core/test_jacobians.py`` checks every
block against forward-mode autodiff of the residual functions.
"""

from __future__ import annotations

import torch

from durablevs.core.geometry import (
    MIN_DEPTH,
    distortion_coeff_partials,
    distortion_terms,
    make_T,
    skew,
    so3_exp,
)
from durablevs.core.model import fk_frames
from durablevs.core.mounts import hand_cameras, world_features

Tensor = torch.Tensor


def _cross_mat(v: Tensor) -> Tensor:
    """(..., 3) -> [v]x (..., 3, 3), so that d(phi x v)/d phi = -[v]x."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2)


def projection_jacobians(Y: Tensor, K: Tensor, obs: Tensor, dist: Tensor | None = None):
    """Y (T, c, m, 3) camera-frame points, K (c, 4), obs (T, c, m) 0/1, dist (c, 8) or None (pinhole).

    Returns (A (T, c, m, 2, 3) d r / d Y, B (T, c, m, 2, 4) d r / d K), including the cheirality residual
    f (1 - z)_+ + 1 used for observed points at or behind the camera (see core.residuals.pixel_residual);
    with ``dist`` also C (T, c, m, 2, 8) d r / d dist (zero behind the camera).
    """
    x, y, z = Y[..., 0], Y[..., 1], Y[..., 2]
    front = z > MIN_DEPTH
    zs = torch.where(front, z, torch.full_like(z, MIN_DEPTH))
    fx, fy = K[:, 0][None, :, None], K[:, 1][None, :, None]
    zero = torch.zeros_like(x)
    one = torch.ones_like(x)
    C = None
    if dist is None:
        A = torch.stack([
            torch.stack([fx / zs, zero, -fx * x / zs**2], -1),
            torch.stack([zero, fy / zs, -fy * y / zs**2], -1),
        ], -2)
        B = torch.stack([
            torch.stack([x / zs, zero, one, zero], -1),
            torch.stack([zero, y / zs, zero, one], -1),
        ], -2)
    else:
        xn, yn = x / zs, y / zs
        xd, yd, a00, a01, a10, a11, _, inv_den, num = distortion_terms(xn, yn, dist[None, :, None, :].unbind(-1))
        A = torch.stack([
            torch.stack([fx * a00 / zs, fx * a01 / zs, -fx * (a00 * xn + a01 * yn) / zs], -1),
            torch.stack([fy * a10 / zs, fy * a11 / zs, -fy * (a10 * xn + a11 * yn) / zs], -1),
        ], -2)
        B = torch.stack([
            torch.stack([xd, zero, one, zero], -1),
            torch.stack([zero, yd, zero, one], -1),
        ], -2)
        gx, gy = distortion_coeff_partials(xn, yn, inv_den, num)
        C = torch.stack([fx[..., None] * torch.stack(gx, -1), fy[..., None] * torch.stack(gy, -1)], -2)
        C = torch.where(front[..., None, None], C, torch.zeros_like(C)) * obs[..., None, None]
    # behind the camera: r = f (1 - z)_+ + 1 on both coordinates
    lt1 = (z < 1.0).to(Y.dtype)
    Ab = torch.stack([torch.stack([zero, zero, -fx * lt1], -1), torch.stack([zero, zero, -fy * lt1], -1)], -2)
    om = (1.0 - z).clamp_min(0.0)
    Bb = torch.stack([torch.stack([om, zero, zero, zero], -1), torch.stack([zero, om, zero, zero], -1)], -2)
    fr = front[..., None, None]
    A = torch.where(fr, A, Ab) * obs[..., None, None]
    B = torch.where(fr, B, Bb) * obs[..., None, None]
    if C is not None:
        return A, B, C
    return A, B


def _camera_blocks(Y, A, B, c):
    """d r / d K (T, R, c, 4) and d r / d T_cam_world (T, R, c, 6), each camera's residuals only."""
    Tn, _, m = Y.shape[:3]
    eye = torch.eye(c, dtype=Y.dtype)
    JK = torch.einsum("tcmuk,cd->tcmudk", B, eye)
    dY = torch.cat([torch.eye(3, dtype=Y.dtype).expand(Y.shape + (3,)), -_cross_mat(Y)], -1)  # (T,c,m,3,6)
    Jc = torch.einsum("tcmui,tcmij,cd->tcmudj", A, dY, eye)
    return JK.reshape(Tn, c * m * 2, c, 4), Jc.reshape(Tn, c * m * 2, c, 6)


def _dist_block(C: Tensor, c: int) -> Tensor:
    """C (T, c, m, 2, 8) -> d r / d dist (T, R, c, 8), each camera's residuals only."""
    Tn, _, m = C.shape[:3]
    return torch.einsum("tcmuk,cd->tcmudk", C, torch.eye(c, dtype=C.dtype)).reshape(Tn, c * m * 2, c, 8)


def _projection(Y, K, obs, dist):
    """(A, B, C or None) of ``projection_jacobians``."""
    out = projection_jacobians(Y, K, obs, dist)
    return (out[0], out[1], out[2]) if dist is not None else (out[0], out[1], None)


def stage_a_jacobians(T_world_ee: Tensor, p_ee: Tensor, K: Tensor, T_cam_world: Tensor, obs: Tensor,
                      dist: Tensor | None = None):
    """Jacobians of the stage-a residual (poses + cameras + structure -> pixels).

    Returns dict with "K" (T, R, c, 4), "T_cam_world" (T, R, c, 6), "p_ee" (T, R, m, 3) (and "dist"
    (T, R, c, 8) when ``dist`` (c, 8) is given) and the block "T_world_ee" (T, R, 6).
    """
    Tn, m, c = T_world_ee.shape[0], p_ee.shape[0], K.shape[0]
    R_ee = T_world_ee[:, :3, :3]
    X = p_ee @ R_ee.transpose(-1, -2) + T_world_ee[:, None, :3, 3]  # (T, m, 3)
    Rc = T_cam_world[:, :3, :3]
    Y = torch.einsum("cij,tmj->tcmi", Rc, X) + T_cam_world[None, :, None, :3, 3]
    A, B, C = _projection(Y, K, obs, dist)
    JK, Jc = _camera_blocks(Y, A, B, c)
    AR = torch.einsum("tcmui,cij->tcmuj", A, Rc)  # d r / d X
    ARR = torch.einsum("tcmuj,tjk->tcmuk", AR, R_ee)  # d r / d p (own feature)
    Jp = torch.einsum("tcmuk,mn->tcmunk", ARR, torch.eye(m, dtype=K.dtype)).reshape(Tn, c * m * 2, m, 3)
    dpose = torch.cat([torch.eye(3, dtype=K.dtype).expand(m, 3, 3), -_cross_mat(p_ee)], -1)  # (m, 3, 6)
    Jpose = torch.einsum("tcmuk,mkj->tcmuj", ARR, dpose).reshape(Tn, c * m * 2, 6)
    out = {"K": JK, "T_cam_world": Jc, "p_ee": Jp}
    if C is not None:
        out["dist"] = _dist_block(C, c)
    return out, {"T_world_ee": Jpose}


def full_model_jacobians(q: Tensor, T_world_base: Tensor, dh: Tensor, p_ee: Tensor, K: Tensor, T_cam_world: Tensor,
                         obs: Tensor, joint_types: str | None = None, dist: Tensor | None = None,
                         camera_mount: str | None = None, feature_mount: str | None = None):
    """Jacobians of the stage-c residual (joints -> pixels) w.r.t. T_world_base (se3_right), dh, p_ee, K,
    T_cam_world (and "dist" (T, R, c, 8) when ``dist`` (c, 8) is given). joint_types: n letters R/P (None: all
    revolute). ``camera_mount`` / ``feature_mount`` (``core.mounts``): a rig with mounts takes
    :func:`mounted_model_jacobians`."""
    Tn, n = q.shape
    m, c = p_ee.shape[0], K.shape[0]
    if camera_mount is not None or feature_mount is not None:
        return mounted_model_jacobians(q, T_world_base, dh, p_ee, K, T_cam_world, obs,
                                       torch.as_tensor(hand_cameras(camera_mount, c)),
                                       torch.as_tensor(world_features(feature_mount, m)), joint_types, dist)
    F = fk_frames(q, T_world_base, dh, joint_types)  # (T, n+1, 4, 4)
    T_ee = F[:, -1]
    R_ee = T_ee[:, :3, :3]
    X = p_ee @ R_ee.transpose(-1, -2) + T_ee[:, None, :3, 3]  # (T, m, 3)
    Rc = T_cam_world[:, :3, :3]
    Y = torch.einsum("cij,tmj->tcmi", Rc, X) + T_cam_world[None, :, None, :3, 3]
    A, B, C = _projection(Y, K, obs, dist)
    JK, Jc = _camera_blocks(Y, A, B, c)
    AR = torch.einsum("tcmui,cij->tcmuj", A, Rc)  # (T, c, m, 2, 3) d r / d X
    ARR = torch.einsum("tcmuj,tjk->tcmuk", AR, R_ee)
    Jp = torch.einsum("tcmuk,mn->tcmunk", ARR, torch.eye(m, dtype=K.dtype)).reshape(Tn, c * m * 2, m, 3)
    dX = _dh_point_motion(F, X)  # (T, m, n, 3, 4)
    Jdh = torch.einsum("tcmuj,tmnjk->tcmunk", AR, dX).reshape(Tn, c * m * 2, n, 4)
    # base (right perturbation): X = R_b (rho + phi x X_b) with X_b the point in the base frame
    Rb = T_world_base[:3, :3]
    Xb = (X - T_world_base[:3, 3]) @ Rb  # (T, m, 3)
    dXb = torch.cat([torch.eye(3, dtype=K.dtype).expand(Tn, m, 3, 3), -_cross_mat(Xb)], -1)  # (T, m, 3, 6)
    Jb = torch.einsum("tcmuj,jk,tmkl->tcmul", AR, Rb, dXb).reshape(Tn, c * m * 2, 6)
    out = {"T_world_base": Jb, "dh": Jdh, "p_ee": Jp, "K": JK, "T_cam_world": Jc}
    if C is not None:
        out["dist"] = _dist_block(C, c)
    return out


def _dh_point_motion(F: Tensor, X: Tensor) -> Tensor:
    """Motion of world points X (T, k, 3) per DH parameter, from frames F (T, n+1, 4, 4): (T, k, n, 3, 4)."""
    Tn, k = X.shape[:2]
    n = F.shape[1] - 1
    z_prev, o_prev = F[:, :-1, :3, 2], F[:, :-1, :3, 3]
    x_i, o_i = F[:, 1:, :3, 0], F[:, 1:, :3, 3]
    Xe = X[:, :, None, :]
    zp = z_prev[:, None].expand(Tn, k, n, 3)
    xi = x_i[:, None].expand(Tn, k, n, 3)
    return torch.stack([torch.cross(zp, Xe - o_prev[:, None], dim=-1), zp, xi,
                        torch.cross(xi, Xe - o_i[:, None], dim=-1)], -1)


def kinematics_points_jacobians(q: Tensor, T_world_base: Tensor, dh: Tensor, G: Tensor, pts: Tensor,
                                joint_types: str | None = None):
    """Stage b: residual X = T_world_base L_1..L_n G pts (minus data), (T, k*3). Jacobians w.r.t.
    T_world_base (se3_right) (T, R, 6), dh (T, R, n, 4), G (se3_right) (T, R, 6)."""
    Tn, n = q.shape
    k = pts.shape[0]
    F = fk_frames(q, T_world_base, dh, joint_types)
    T_ee = F[:, -1] @ G
    X = pts @ T_ee[:, :3, :3].transpose(-1, -2) + T_ee[:, None, :3, 3]  # (T, k, 3)
    Jdh = _dh_point_motion(F, X).permute(0, 1, 3, 2, 4).reshape(Tn, k * 3, n, 4)
    eye = torch.eye(3, dtype=q.dtype)
    dG = torch.cat([eye.expand(k, 3, 3), -_cross_mat(pts)], -1)  # (k, 3, 6)
    JG = torch.einsum("tij,kjl->tkil", T_ee[:, :3, :3], dG).reshape(Tn, k * 3, 6)
    Rb = T_world_base[:3, :3]
    Xb = (X - T_world_base[:3, 3]) @ Rb
    dB = torch.cat([eye.expand(Tn, k, 3, 3), -_cross_mat(Xb)], -1)
    JB = torch.einsum("ij,tkjl->tkil", Rb, dB).reshape(Tn, k * 3, 6)
    return {"T_world_base": JB, "dh": Jdh, "G": JG}


def _so3_left_jacobian(phi: Tensor) -> Tensor:
    """J_l(phi) (..., 3, 3): exp(phi + d) = exp(J_l(phi) d) exp(phi) to first order (Barfoot, eq. 7.77)."""

    t2 = (phi * phi).sum(-1)
    small = t2 < 1e-6
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 0.5 - t2 / 24.0, (1 - torch.cos(t)) / t2s)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def poe_points_jacobians(dq: Tensor, w: Tensor, p: Tensor, M: Tensor, pts: Tensor, prismatic=None):
    """Jacobians of the POE points residual X = E_1(dq_1) ... E_n(dq_n) M pts (see learning.poe.poe_fk).

    dq (T, n); w (n, 3) axis directions (normalised inside; for a prismatic joint the translation per unit q,
    not normalised); p (n, 3) points on the axes (unused for a prismatic joint); M (4, 4) se3_right; pts (k, 3);
    prismatic (n,) bool or None. Returns {"w": (T, R, n, 3), "p": (T, R, n, 3), "M": (T, R, 6)} with R = 3k.
    """

    Tn, n = dq.shape
    k = pts.shape[0]
    pm = torch.zeros(n, dtype=torch.bool) if prismatic is None else torch.as_tensor(prismatic, dtype=torch.bool)
    wn_norm = w.norm(dim=-1, keepdim=True)
    wn = w / wn_norm
    phi = wn * dq[..., None] * (~pm)[:, None]  # (T, n, 3): a slide does not turn
    R = so3_exp(phi)
    eye = torch.eye(3, dtype=dq.dtype)
    t = torch.where(pm[:, None], w * dq[..., None], ((eye - R) @ p[:, :, None])[..., 0])
    E = make_T(R, t)  # (T, n, 4, 4)
    # prefixes A_{i-1} = E_1 .. E_{i-1} (rotation parts) and suffix points S_i = E_{i+1} .. E_n M pts
    A = [torch.eye(4, dtype=dq.dtype).expand(Tn, 4, 4)]
    for i in range(n - 1):
        A.append(A[-1] @ E[:, i])
    S = [None] * n
    cur = (pts @ M[:3, :3].T + M[:3, 3]).expand(Tn, k, 3)  # M pts, (T, k, 3)
    for i in range(n - 1, -1, -1):
        S[i] = cur  # the points before E_i acts
        cur = cur @ E[:, i, :3, :3].transpose(-1, -2) + E[:, i, None, :3, 3]
    Jl = _so3_left_jacobian(phi)  # (T, n, 3, 3)
    Pw = (eye - wn[:, :, None] * wn[:, None, :]) / wn_norm[..., None]  # (n, 3, 3) d w_hat / d w
    Jw, Jp = [], []
    for i in range(n):
        AR = A[i][:, :3, :3]  # (T, 3, 3)
        if pm[i]:  # X = A (S + w dq): dX/dw = A_R dq
            Jw.append((AR * dq[:, i, None, None])[:, None].expand(Tn, k, 3, 3))
            Jp.append(torch.zeros(Tn, k, 3, 3, dtype=dq.dtype))
            continue
        V = (S[i] - p[i]) @ R[:, i].transpose(-1, -2)  # (T, k, 3) = R_i (Y - p_i)
        dZ_dw = -_cross_mat(V) @ (Jl[:, i] * dq[:, i, None, None] @ Pw[i])[:, None]  # (T, k, 3, 3)
        Jw.append(torch.einsum("tij,tkjl->tkil", AR, dZ_dw))
        Jp.append((AR @ (eye - R[:, i]))[:, None].expand(Tn, k, 3, 3))
    Jw = torch.stack(Jw, 3).reshape(Tn, 3 * k, n, 3)
    Jp = torch.stack(Jp, 3).reshape(Tn, 3 * k, n, 3)
    Rtot = (A[-1] @ E[:, -1])[:, :3, :3] @ M[:3, :3]  # (T, 3, 3)
    dM = torch.cat([eye.expand(k, 3, 3), -_cross_mat(pts)], -1)  # (k, 3, 6)
    JM = torch.einsum("tij,kjl->tkil", Rtot, dM).reshape(Tn, 3 * k, 6)
    return {"w": Jw, "p": Jp, "M": JM}


def mounted_model_jacobians(q: Tensor, T_world_base: Tensor, dh: Tensor, p_ee: Tensor, K: Tensor, T_cam: Tensor,
                            obs: Tensor, hand: Tensor, world: Tensor, joint_types: str | None = None,
                            dist: Tensor | None = None):
    """Jacobians of the stage-c residual of a rig with mounts (``core.mounts``) w.r.t. T_world_base (se3_right),
    dh, p_ee, K, T_cam (se3_left) and "dist" (when ``dist`` (c, 8) is given), the layout of
    ``full_model_jacobians``. hand (c,) bool: row k of T_cam is
    T_cam_ee (else T_cam_world); world (m,) bool: row j of p_ee is a world point (else an ee point).

    A hand camera's extrinsics are T_cam_ee inv(T_world_ee): a change of the chain that moves the end effector by
    a world twist moves a world point in that camera as an ee-attached point at the same place moves the other
    way, so the DH block is the classic one times (feature moves) - (camera moves) (+1, -1 or 0 per pair)."""
    Tn, n = q.shape
    m, c = p_ee.shape[0], K.shape[0]
    F = fk_frames(q, T_world_base, dh, joint_types)  # (T, n+1, 4, 4)
    T_ee = F[:, -1]
    R_ee = T_ee[:, :3, :3]
    wf = world.to(torch.bool)
    hc = hand.to(torch.bool)
    X_ee = p_ee @ R_ee.transpose(-1, -2) + T_ee[:, None, :3, 3]
    X = torch.where(wf[None, :, None], p_ee[None].expand(Tn, m, 3), X_ee)  # (T, m, 3) world points
    R_ew = R_ee.transpose(-1, -2)  # (T, 3, 3)
    t_ew = -(R_ew @ T_ee[:, :3, 3:])[..., 0]  # (T, 3)
    Rc_h = T_cam[None, :, :3, :3] @ R_ew[:, None]  # (T, c, 3, 3)
    tc_h = (T_cam[None, :, :3, :3] @ t_ew[:, None, :, None])[..., 0] + T_cam[None, :, :3, 3]
    Rc = torch.where(hc[None, :, None, None], Rc_h, T_cam[None, :, :3, :3].expand(Tn, c, 3, 3))
    tc = torch.where(hc[None, :, None], tc_h, T_cam[None, :, :3, 3].expand(Tn, c, 3))
    Y = torch.einsum("tcij,tmj->tcmi", Rc, X) + tc[:, :, None, :]
    A, B, C = _projection(Y, K, obs, dist)
    JK, Jc = _camera_blocks(Y, A, B, c)
    AR = torch.einsum("tcmui,tcij->tcmuj", A, Rc)  # d r / d X (T, c, m, 2, 3)
    Rp = torch.where(wf[None, :, None, None], torch.eye(3, dtype=K.dtype).expand(Tn, m, 3, 3),
                     R_ee[:, None].expand(Tn, m, 3, 3))
    ARR = torch.einsum("tcmuj,tmjk->tcmuk", AR, Rp)
    Jp = torch.einsum("tcmuk,mn->tcmunk", ARR, torch.eye(m, dtype=K.dtype)).reshape(Tn, c * m * 2, m, 3)
    sign = (~wf)[None, :].to(K.dtype) - hc[:, None].to(K.dtype)  # (c, m)
    dX = _dh_point_motion(F, X)  # (T, m, n, 3, 4)
    Jdh = torch.einsum("tcmuj,tmnjk,cm->tcmunk", AR, dX, sign).reshape(Tn, c * m * 2, n, 4)
    # base (right perturbation): the whole chain moves as a world twist, the same sign rule
    Rb = T_world_base[:3, :3]
    Xb = (X - T_world_base[:3, 3]) @ Rb  # (T, m, 3)
    dXb = torch.cat([torch.eye(3, dtype=K.dtype).expand(Tn, m, 3, 3), -_cross_mat(Xb)], -1)  # (T, m, 3, 6)
    Jb = torch.einsum("tcmuj,jk,tmkl,cm->tcmul", AR, Rb, dXb, sign).reshape(Tn, c * m * 2, 6)
    out = {"T_world_base": Jb, "dh": Jdh, "p_ee": Jp, "K": JK, "T_cam_world": Jc}
    if C is not None:
        out["dist"] = _dist_block(C, c)
    return out
