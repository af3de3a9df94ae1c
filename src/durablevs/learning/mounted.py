"""Learning rigs with mounts (issue 20): hand cameras (``camera_mount`` ``H``) and world-fixed features
(``feature_mount`` ``W``), alone or mixed with fixed cameras on end-effector features.

Index letters: T samples, n joints, m features, c cameras.

The key observation: a hand camera looking at world features is stage a's problem with the roles swapped. Per
sample the camera sees rigid points (the world features, e.g. a board) through one unknown rigid transform
X_t = T_cam_ee inv(T_world_ee(q_t)) (board frame -> camera), exactly as a fixed camera sees the flange markers
through T_cam_world T_world_ee(q_t). So

* stage a (``learning.stages.stage_a`` with the usual starts, on the hand cameras' world-feature sub-dataset)
  gives the board structure and the poses X_t;
* their inverses are the camera's poses in the board frame, inv(X_t) = T_board_base FK(q_t) T_ee_cam: stage b's
  form (a base pose, the DH table, an end-effector offset G), so ``stage_b`` gives the kinematics, G = T_ee_cam
  and the board's pose;
* mixed rigs (hand cameras on world features and fixed cameras on end-effector features): the fixed-camera part
  is learned by ``learning.from_joints`` (it gives the kinematics); the hand cameras' T_ee_cam, the board's pose
  and the stage-a scale then follow in closed form from the kinematics (:func:`hand_eye`: a Procrustes
  rotation of the relative motions, AX = XB in the manner of Park & Martin 1994, then a linear least squares of
  the translation and the scale);
* stage c (:func:`stage_c_mounted`) refines every free parameter on all pixels with the mounted model.

Gauge (``core.mounts``): world = base; a rig whose camera 0 rides on the hand has its scale fixed by the distance
from the world origin to the centroid of the world-fixed features (1 model unit); otherwise camera 0's distance
(the usual gauge). The kinematic gauge (``core.gauge.dh_free_mask``) is the same: a turn of the world about the
first axis is absorbed by the world features and the fixed cameras, the last row by T_cam_ee and the ee features.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.core.gauge import dh_free_mask
from durablevs.core.geometry import DIST_MODELS, np_inv
from durablevs.core.jacobians import mounted_model_jacobians
from durablevs.core.metrics import DETECTION_NOISE_PX, FitVerdict, error_stats, fit_verdict, pixel_sigma
from durablevs.core.model import (
    GAUGE,
    GAUGE_HAND,
    DVSModel,
    Params,
    cameras,
    fk,
    predict,
    smallest_dist_model,
    structure,
)
from durablevs.core.residuals import (
    intrinsics_prior_weights,
    observation_tensors,
    pixel_residual,
    square_marker_residual,
)
from durablevs.io.dataset import Dataset
from durablevs.learning import stages
from durablevs.learning.board_start import initialise_planar
from durablevs.learning.distortion import META_KEY as DIST_KEY
from durablevs.learning.distortion import MODES as DIST_MODES
from durablevs.learning.distortion import choose_distortion, undistorted_pixels
from durablevs.learning.from_joints import LearnResult, learn_from_joints
from durablevs.learning.stages import D_PRIOR, SCALE_WEIGHT, DistSpec, stage_a, stage_b
from durablevs.learning.starts import stage_a_candidates, starting_intrinsics
from durablevs.learning.triangulation_start import StageAInit
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt

log = logging.getLogger(__name__)
Tensor = torch.Tensor


@dataclass
class Mounts:
    """The rig's mounts as masks: ``hand`` (c,) bool cameras on the end effector, ``world`` (m,) bool features
    fixed in the world."""

    hand: np.ndarray
    world: np.ndarray

    @classmethod
    def of(cls, ds: Dataset) -> Mounts:
        cm = getattr(ds, "camera_mount", None) or str(ds.extra.get("camera_mount", "")) or "W" * ds.c
        fm = getattr(ds, "feature_mount", None) or str(ds.extra.get("feature_mount", "")) or "E" * ds.m
        return cls(np.array([x == "H" for x in cm]), np.array([x == "W" for x in fm]))

    @property
    def mounted(self) -> bool:
        return bool(self.hand.any() or self.world.any())

    @property
    def camera_mount(self) -> str | None:
        return None if not self.hand.any() else "".join("H" if h else "W" for h in self.hand)

    @property
    def feature_mount(self) -> str | None:
        return None if not self.world.any() else "".join("W" if w else "E" for w in self.world)


def is_mounted(ds: Dataset) -> bool:
    """True when a camera of ``ds`` rides on the hand or a feature is fixed in the world."""
    return Mounts.of(ds).mounted


def mounted_predict(q: Tensor, T_world_base: Tensor, dh: Tensor, p_ee: Tensor, K: Tensor, T_cam_world: Tensor,
                    mounts: Mounts, joint_types: str | None = None, dist: Tensor | None = None):
    """The mounted model (``core.model.predict`` with the mounts): q (T, n) -> uv (T, c, m, 2), in_front
    (T, c, m), depth (T, c, m)."""
    return predict(q, T_world_base, dh, p_ee, K, T_cam_world, joint_types, dist, mounts.camera_mount,
                   mounts.feature_mount)


def predict_np(P: Params, q: np.ndarray, mounts: Mounts) -> np.ndarray:
    """Params -> pixels (T, c, m, 2) at q (T, n), NaN behind a camera."""
    with torch.no_grad():
        uv, front, _ = mounted_predict(torch.as_tensor(q), P.T_world_base, P.dh, P.p_ee, P.K, P.T_cam_world,
                                       mounts, P.joint_types, P.dist)
    uv = uv.clone()
    uv[~front] = float("nan")
    return uv.numpy()


# ---------------------------------------------------------------------------------------------------
# stage a on the hand cameras' view of the world features


@dataclass
class HandPoses:
    """Stage a on the hand cameras' world-feature sub-dataset. ``T_cam0_board`` (T, 4, 4) per sample (board ->
    camera 0 of the sub-rig, stage-a units), ``ok`` (T,) recovered, ``p_board`` (mw, 3) the world features in
    the board frame, ``T_camk_cam0`` (ch, 4, 4) the rig of hand cameras, ``K`` (ch, 4), ``verdict`` stage a's
    fit, ``name`` the start used."""

    T_cam0_board: np.ndarray
    ok: np.ndarray
    p_board: np.ndarray
    T_camk_cam0: np.ndarray
    K: np.ndarray
    dist: np.ndarray | None
    verdict: FitVerdict
    name: str
    feature_ok: np.ndarray


def hand_stage_a(ds: Dataset, hand: np.ndarray, world: np.ndarray, solver, rk, max_iter: int = 100,
                 marker_prior: float | None = None, noise_px: float = DETECTION_NOISE_PX) -> HandPoses:
    """Stage a (cameras + structure + poses) on the pixels of the hand cameras ``hand`` (c,) bool of the world
    features ``world`` (m,) bool: the usual starts in order, the first whose stage a explains the pixels (else
    the best)."""
    assert ds.pixels is not None
    px = ds.pixels[:, hand][:, :, world]
    K0 = starting_intrinsics(ds)[hand]
    dist_nom = ds.distortion8
    if dist_nom is not None and dist_nom[hand].any():  # the start sees the pixels an ideal pinhole would
        px = undistorted_pixels(px, K0, dist_nom[hand])
    sub = Dataset(ds.joints, px, None if ds.image_size is None else ds.image_size[hand], K0)
    if marker_prior and int(world.sum()) % 4:
        marker_prior = None
    best = None
    # the planar start registers camera 0 only: first with one hand camera, last with more
    planar: list[tuple[str, Callable[[], StageAInit]]] = [("planar board", partial(initialise_planar, px, K0))]
    starts = planar + stage_a_candidates(px, K0) if px.shape[1] == 1 else stage_a_candidates(px, K0) + planar
    for name, make in starts:
        try:
            init = make()
        except DVSError as e:
            log.info(f"  hand start {name}: {e}")
            continue
        out, init, obs = stage_a(sub, solver, rk, max_iter, marker_prior=marker_prior, init=init)
        v = out.values
        with torch.no_grad():
            uv, _, _ = cameras(structure(v["T_world_ee"], v["p_ee"]), v["K"], v["T_cam_world"])
        verdict = fit_verdict(uv.numpy(), np.where((obs.numpy() > 0)[..., None], px, np.nan), noise_px)
        log.info(f"  hand start {name}: stage-a residual scale {verdict.sigma_px:.3g} px")
        cand = (verdict, name, v, init)
        if best is None or (not verdict.explains, verdict.sigma_px) < (not best[0].explains, best[0].sigma_px):
            best = cand
        if verdict.explains:
            break
    if best is None:
        raise DVSError("no stage-a start could be built from the hand cameras' pixels of the world features")
    verdict, name, v, init = best
    Tc = v["T_cam_world"].numpy()
    T_cam0_board = np.einsum("ij,tjk->tik", Tc[0], v["T_world_ee"].numpy())
    T_camk_cam0 = np.einsum("kij,jl->kil", Tc, np_inv(Tc[0]))
    return HandPoses(T_cam0_board, np.asarray(init.sample_ok, bool), v["p_ee"].numpy(), T_camk_cam0,
                     v["K"].numpy(), None, verdict, name, np.asarray(init.feature_ok, bool))


def camera_frame_points(hp: HandPoses) -> np.ndarray:
    """(mw, 3) the board's points in camera 0 at the most central recovered sample: the points whose motion
    measures a camera-pose error in stage b (their depth weighs rotations as the pixels do)."""
    T = hp.T_cam0_board[hp.ok]
    ctr = np.median(T[:, :3, 3], 0)
    t = int(np.argmin(np.linalg.norm(T[:, :3, 3] - ctr, axis=1)))
    return hp.p_board[hp.feature_ok] @ T[t, :3, :3].T + T[t, :3, 3]


def kinematics_from_hand(q: np.ndarray, hp: HandPoses, solver, max_iter: int = 40, joint_types: str | None = ""):
    """Stage b on the camera poses in the board frame, inv(T_cam0_board(t)) = T_board_base FK(q_t) T_ee_cam0:
    (T_board_base (4, 4), dh (n, 4), T_ee_cam0 (4, 4), info, out) in stage-a units (metric with a slide)."""
    T_board_cam = np_inv(hp.T_cam0_board)
    info: dict = {}
    out = stage_b(q, T_board_cam, camera_frame_points(hp), hp.ok, solver, max_iter, joint_types=joint_types,
                  info=info)
    v = out.values
    return v["T_world_base"].numpy(), v["dh"].numpy(), v["G"].numpy(), info, out


# ---------------------------------------------------------------------------------------------------
# hand-eye with known kinematics


def _rot_log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) rotation vectors."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def hand_eye(T_world_ee: np.ndarray, T_cam_board: np.ndarray, ok: np.ndarray):
    """Closed-form hand-eye with an unknown scale: find T_ee_cam, T_world_board and lambda with
    T_world_ee(t) T_ee_cam = T_world_board S(lambda) inv(T_cam_board(t)) S(1/lambda) (the board poses known up to
    the scale lambda of their translations). T_world_ee (T, 4, 4) from the kinematics, T_cam_board (T, 4, 4)
    from stage a, ok (T,) bool -> (T_ee_cam (4, 4), T_world_board (4, 4) in the kinematics' units, lambda).

    Rotation: relative motions A = inv(E_i) E_j, B = C_i inv(C_j) (C = T_cam_board) satisfy A X = X B; their
    rotation vectors a = R_X b, so R_X is the Procrustes rotation of the b onto the a (Park & Martin 1994).
    Translation: (R_A - I) t_X - lambda R_X t_B = -t_A, linear in (t_X, lambda)."""
    E = T_world_ee[ok]
    C = T_cam_board[ok]
    Tn = len(E)
    if Tn < 3:
        raise DVSError("hand-eye needs at least 3 samples in which the hand camera sees the world features")
    idx = np.arange(Tn)
    pairs = [(i, j) for i in idx for j in idx[i + 1:]]
    if len(pairs) > 600:
        rng = np.random.default_rng(0)
        pairs = [pairs[k] for k in rng.choice(len(pairs), 600, replace=False)]
    i, j = np.array(pairs).T
    A = np_inv(E[i]) @ E[j]
    B = C[i] @ np_inv(C[j])
    a, b = _rot_log(A[:, :3, :3]), _rot_log(B[:, :3, :3])
    H = b.T @ a
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    M = np.concatenate([A[:, :3, :3] - np.eye(3), -(B[:, :3, 3] @ R.T)[..., None]], -1).reshape(-1, 4)
    rhs = -A[:, :3, 3].reshape(-1)
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = sol[:3]
    lam = float(sol[3])
    Cs = C.copy()
    Cs[:, :3, 3] *= lam
    Y = E @ X @ Cs  # T_world_board per sample
    Rm = Y[:, :3, :3].sum(0)
    U, _, Vt = np.linalg.svd(Rm)
    Yb = np.eye(4)
    Yb[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    Yb[:3, 3] = Y[:, :3, 3].mean(0)
    return X, Yb, lam


# ---------------------------------------------------------------------------------------------------
# gauge and stage c


def scale_of(p_ee: Tensor, T_cam_world: Tensor, mounts: Mounts) -> Tensor:
    """The gauge's length: |centroid of the world features| when camera 0 rides on the hand, else |camera 0's
    translation| (= its centre's distance from the world origin)."""
    if mounts.hand[0]:
        return p_ee[torch.as_tensor(mounts.world)].mean(0).norm()
    return T_cam_world[0, :3, 3].norm()


def to_mounted_gauge(P: Params, mounts: Mounts) -> Params:
    """P with world = base (T_world_base = I already) rescaled so that ``scale_of`` is 1 (a metric model with a
    slide keeps its scale)."""
    if P.joint_types and "P" in P.joint_types:
        return P
    s = 1.0 / max(float(scale_of(P.p_ee, P.T_cam_world, mounts)), 1e-12)
    dh, Tc = P.dh.clone(), P.T_cam_world.clone()
    dh[:, 1:3] *= s
    Tc[:, :3, 3] *= s
    return Params(P.T_world_base.clone(), dh, P.p_ee * s, P.K.clone(), Tc, P.joint_types,
                  None if P.dist is None else P.dist.clone(), P.dist_models, mounts.camera_mount, mounts.feature_mount)


def stage_c_mounted(q: np.ndarray, ds: Dataset, P: Params, mounts: Mounts, solver, robust, max_iter: int = 100,
                    k_prior=None, marker_prior: float | None = None, dist: DistSpec | None = None):
    """Stage c of a mounted rig: the DH table (gauge mask), every feature (ee or world frame), K, every camera
    pose (T_cam_world or T_cam_ee) and the lens ``dist`` from joints to pixels, with the mounted gauge's scale
    held (``scale_of``) unless the arm has a slide. Returns (out, Params)."""
    assert ds.pixels is not None
    uv, obs = observation_tensors(ds.pixels)
    q_t = torch.as_tensor(q)
    n = q.shape[1]
    jt = P.joint_types
    gl = {
        "dh": Var(P.dh.clone(), free=dh_free_mask(n, jt, P.dh)),
        "p_ee": Var(P.p_ee.clone()),
        "K": Var(P.K.clone()),
        "T_cam_world": Var(P.T_cam_world.clone(), "se3_left"),
    }
    if dist is not None and dist.any_free:
        gl["dist"] = Var(dist.value.clone(), free=dist.free)
    d_fixed = dist.fixed_value() if dist is not None else P.dist
    metric = bool(jt) and "P" in str(jt)
    s0 = float(scale_of(P.p_ee, P.T_cam_world, mounts))
    kp = None if k_prior is None else torch.as_tensor(k_prior)
    K_nom = None if k_prior is None else torch.as_tensor(ds.intrinsics)
    use_marker = bool(marker_prior) and P.p_ee.shape[0] % 4 == 0
    mp = float(marker_prior or 0.0)

    def prior(v):
        rg = D_PRIOR["c"] * v["dh"][1:-1, 1]
        if use_marker:
            rg = torch.cat([rg, square_marker_residual(v["p_ee"], mp)])
        if kp is not None:
            rg = torch.cat([rg, ((v["K"] - K_nom) * kp).reshape(-1)])
        if "dist" in v:
            rg = torch.cat([rg, dist.prior(v["dist"])])  # type: ignore[union-attr]  # set with "dist"
        if not metric:
            rg = torch.cat([rg, (SCALE_WEIGHT * (scale_of(v["p_ee"], v["T_cam_world"], mounts) - s0)).reshape(1)])
        return rg

    def res(v):
        uvp, front, depth = mounted_predict(q_t, P.T_world_base, v["dh"], v["p_ee"], v["K"], v["T_cam_world"],
                                            mounts, jt, v.get("dist", d_fixed))
        return pixel_residual(uvp, front, depth, uv, obs, v["K"]), prior(v)

    hand_t, world_t = torch.as_tensor(mounts.hand), torch.as_tensor(mounts.world)

    def jac(v, rows=slice(None)):  # rows: the solver's chunk of samples
        J = mounted_model_jacobians(q_t[rows], P.T_world_base, v["dh"], v["p_ee"], v["K"], v["T_cam_world"],
                                    obs[rows], hand_t, world_t, jt, v.get("dist", d_fixed))
        return {k: J[k] for k in v}, {}

    fast = {"jac_fn": jac, "prior_fn": prior} if stages.JACOBIANS == "analytic" else {}
    out = solver(res, gl, None, robust=robust, max_iter=max_iter, ftol=1e-9, **fast)
    vals = out.values
    models = dist.models if dist is not None else P.dist_models
    return out, Params(P.T_world_base.clone(), vals["dh"], vals["p_ee"], vals["K"], vals["T_cam_world"], jt,
                       vals.get("dist", d_fixed), models, mounts.camera_mount, mounts.feature_mount)


# ---------------------------------------------------------------------------------------------------
# the learner


def _sub(ds: Dataset, cams: np.ndarray, feats: np.ndarray) -> Dataset:
    """The fixed-camera / ee-feature part of ``ds`` as a plain dataset."""
    assert ds.pixels is not None
    return Dataset(ds.joints, ds.pixels[:, cams][:, :, feats], None if ds.image_size is None else ds.image_size[cams],
                   None if ds.intrinsics is None else ds.intrinsics[cams], None, {}, ds.joint_types,
                   None if ds.distortion is None else ds.distortion[cams])


def place_features(q: np.ndarray, dh: np.ndarray, jt: str | None, p: np.ndarray, placed: np.ndarray, K: np.ndarray,
                   T_cam: np.ndarray, mounts: Mounts, pixels: np.ndarray) -> np.ndarray:
    """p (m, 3) with the features the start did not place (``placed`` (m,) False) put where their rays meet, in
    the feature's own frame (world for ``W``, ee for ``E``), over every camera and sample that observe them:
    the least-squares point of the rays; rays too close to parallel (one fixed camera on a world feature sees it
    at one pixel: its depth is not observable) give the point on the first ray at the median depth of that
    camera's placed features. q (T, n), dh (n, 4), K (c, 4), T_cam (c, 4, 4) (T_cam_world / T_cam_ee),
    pixels (T, c, m, 2) with NaN."""
    with torch.no_grad():
        T_we = fk(torch.as_tensor(q), torch.eye(4, dtype=torch.float64), torch.as_tensor(dh), jt).numpy()
    hand = mounts.hand
    T_cw = np.where(hand[None, :, None, None], T_cam[None] @ np_inv(T_we)[:, None], T_cam[None])  # (T, c, 4, 4)
    out = p.copy()
    obs = np.isfinite(pixels).all(-1)
    for j in np.flatnonzero(~placed):
        T_cf = T_cw if mounts.world[j] else T_cw @ T_we[:, None]  # camera <- the feature's frame
        ts, ks = np.nonzero(obs[:, :, j])
        if len(ts) == 0:
            continue
        R, tr = T_cf[ts, ks, :3, :3], T_cf[ts, ks, :3, 3]
        ctr = -np.einsum("nji,nj->ni", R, tr)
        x = (pixels[ts, ks, j] - K[ks, 2:]) / K[ks, :2]
        d = np.einsum("nji,nj->ni", R, np.concatenate([x, np.ones((len(ts), 1))], 1))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Pm = np.eye(3) - d[:, :, None] * d[:, None, :]
        A, b = Pm.sum(0), np.einsum("nij,nj->i", Pm, ctr)
        ev = np.linalg.eigvalsh(A)
        if ev[0] > 1e-3 * len(ts):
            out[j] = np.linalg.solve(A, b)
            continue
        t0, k0 = ts[0], ks[0]
        ref = placed & obs[t0, k0]
        Pf = np.where(mounts.world[:, None], out, out @ T_we[t0, :3, :3].T + T_we[t0, :3, 3])[ref]  # world points
        depth = (Pf @ T_cw[t0, k0, :3, :3].T + T_cw[t0, k0, :3, 3])[:, 2] if ref.any() else np.array([1.0])
        out[j] = ctr[0] + float(np.median(depth)) * d[0] / max(float(d[0] @ R[0, 2]), 1e-6)
    return out


def mounted_start(ds: Dataset, mounts: Mounts, solver, rk, learn_plain, max_iter: int = 100,
                  marker_prior: float | None = None, noise_px: float = DETECTION_NOISE_PX):
    """The start of stage c for a mounted rig (see the module docstring): Params in the mounted gauge and a
    dict describing it. ``learn_plain(sub_dataset) -> LearnResult`` learns the fixed-camera / ee-feature part
    (``learning.from_joints.learn_from_joints`` with the caller's options)."""
    q = ds.joints
    assert q is not None
    hand, world = mounts.hand, mounts.world
    obs = ds.observed
    has_hw = bool(obs[:, hand][:, :, world].any())
    has_fe = bool(obs[:, ~hand][:, :, ~world].any())
    c, m = ds.c, ds.m
    K = starting_intrinsics(ds).copy()
    p = np.zeros((m, 3))
    Tc = np.tile(np.eye(4), (c, 1, 1))
    dist = np.zeros((c, 8))
    info: dict = {}
    if not has_hw and not has_fe:
        raise DVSError("a mounted rig needs a hand camera that sees world features or a fixed camera that sees "
                       "end-effector features: no pixel here depends on the joints")
    hp = hand_stage_a(ds, hand, world, solver, rk, max_iter, marker_prior, noise_px) if has_hw else None
    if has_fe:
        r = learn_plain(_sub(ds, ~hand, ~world))
        PA = r.model.params()
        dh, jt = PA.dh.numpy(), PA.joint_types
        p[~world] = PA.p_ee.numpy()
        Tc[~hand] = PA.T_cam_world.numpy()
        K[~hand] = PA.K.numpy()
        if PA.dist is not None:
            dist[~hand] = PA.dist.numpy()
        info["fixed_part"] = {"fit": r.fit.to_dict() if r.fit is not None else None, "seconds": r.seconds,
                              "start": r.model.meta.get("start", {}).get("used")}
        if hp is not None:
            with torch.no_grad():
                E = fk(torch.as_tensor(q), PA.T_world_base, PA.dh, jt).numpy()
            X, Y, lam = hand_eye(E, hp.T_cam0_board, hp.ok)
            info["hand_eye"] = {"scale": lam}
            p[world] = (lam * hp.p_board) @ Y[:3, :3].T + Y[:3, 3]
            Tk = hp.T_camk_cam0.copy()
            Tk[:, :3, 3] *= lam
            Tc[hand] = Tk @ np_inv(X)
    else:
        assert hp is not None
        T_board_base, dh, G, kin, out_b = kinematics_from_hand(q, hp, solver, joint_types=ds.joint_types)
        jt = kin["joint_types"] if "P" in kin["joint_types"] else None
        s = kin["scale"]
        T_base_board = np_inv(T_board_base)
        p[world] = (hp.p_board / s) @ T_base_board[:3, :3].T + T_base_board[:3, 3]
        Tk = hp.T_camk_cam0.copy()
        Tk[:, :3, 3] /= s
        Tc[hand] = Tk @ np_inv(G)
        info["stage_b"] = {"cost": out_b.cost, "iterations": out_b.iterations, "poe_rms": kin.get("poe_rms")}
    placed = np.zeros(m, bool)
    placed[~world] = has_fe & obs[:, ~hand][:, :, ~world].any((0, 1))
    if hp is not None:
        placed[np.flatnonzero(world)[hp.feature_ok]] = True
    if m % 4 == 0:  # a marker whose corners came back as one point (a start that did not recover it): its rays
        size = np.ptp(p.reshape(-1, 4, 3), axis=1).max(-1)  # (m/4,) corner spread
        placed &= np.repeat(size > 1e-9 * max(float(np.abs(p).max()), 1e-12), 4)
    if not placed.all():
        p = place_features(q, dh, jt, p, placed, K, Tc, mounts, np.asarray(ds.pixels))
        info["placed_by_rays"] = int((~placed).sum())
    if hp is not None:
        K[hand] = hp.K
        if ds.distortion8 is not None:
            dist[hand] = ds.distortion8[hand]  # the nominal lens (the prior's centre) as the start
        info["hand_start"] = {"name": hp.name, "stage_a_sigma_px": hp.verdict.sigma_px,
                              "stage_a_explains": hp.verdict.explains}
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    P = Params(t(np.eye(4)), t(dh), t(p), t(K), t(Tc), jt, t(dist) if dist.any() else None, None,
               mounts.camera_mount, mounts.feature_mount)
    return to_mounted_gauge(P, mounts), info


def learn_mounted_params(ds: Dataset, solver, rk, learn_plain, max_iter: int = 100, k_prior=None,
                         marker_prior: float | None = 400.0, noise_px: float = DETECTION_NOISE_PX):
    """Start and stage c of a mounted rig: (Params, stages, start info)."""
    mounts = Mounts.of(ds)
    q = ds.joints
    assert q is not None
    done: list = []
    t0 = time.perf_counter()
    P, info = mounted_start(ds, mounts, solver, rk, learn_plain, max_iter, marker_prior, noise_px)
    done.append({"stage": "mounted start (stage a, b / hand-eye)", "seconds": time.perf_counter() - t0})
    t = time.perf_counter()
    out, P = stage_c_mounted(q, ds, P, mounts, solver, rk, max_iter, k_prior=k_prior, marker_prior=marker_prior)
    done.append({"stage": "c (full mounted model)", "cost": out.cost, "initial_cost": out.initial_cost,
                   "iterations": out.iterations, "seconds": time.perf_counter() - t, "stop": out.reason})
    log.info(f"stage c (mounted): cost {out.initial_cost:.4g} -> {out.cost:.4g} in {out.iterations} iterations")
    return P, done, info


def k_prior_of(ds: Dataset, intrinsics_prior) -> np.ndarray | None:
    """(c, 4) weights of the intrinsics prior (None without nominal intrinsics or a prior)."""
    if not intrinsics_prior or ds.intrinsics is None:
        return None
    return intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior)


def learn_mounted(ds: Dataset, method: str = "dvs", seed: int = 0, robust: str = "huber", robust_scale: float = 3.0,
                  max_iter: int = 100, intrinsics_prior: tuple[float, float] | None = (0.03, 0.02),
                  marker_prior: float | None = 400.0, noise_px: float = DETECTION_NOISE_PX,
                  distortion: str = "auto", alternatives: bool = True, **plain) -> LearnResult:
    """Learn a DVSModel of a rig with mounts (see the module docstring) from ``joints`` (T, n) and ``pixels``
    (T, c, m, 2): the mounted start, stage c, the per-camera lens choice (``learning.distortion``), the fit
    verdict; ``model.meta`` as ``learn_from_joints`` writes it, plus "mounts" (how the start was made).
    ``plain``: options for the fixed-camera part only (``lbfgs_max_iter``, ``snap_structure``). Method ``dvs``
    only (the others are the paper's ablations of the classic rig)."""
    if method != "dvs":
        raise DVSError(f"method {method!r} is not available for rigs with hand cameras or world features; use dvs")
    if distortion not in DIST_MODES:
        raise DVSError(f"unknown distortion mode {distortion!r}; expected one of {', '.join(DIST_MODES)}")
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    rk = RobustKernel(robust, robust_scale)
    solver = levenberg_marquardt
    q = ds.joints
    assert q is not None and ds.pixels is not None
    pixels: np.ndarray = ds.pixels
    if int(ds.observed.any(1).any(1).sum()) < 3:  # type: ignore[call-overload]  # numpy stubs: any(1) may be a scalar
        raise DVSError("fewer than 3 samples observe any feature; nothing to learn from")
    mounts = Mounts.of(ds)
    kp = k_prior_of(ds, intrinsics_prior)

    def learn_plain(sub: Dataset) -> LearnResult:
        return learn_from_joints(sub, method=method, seed=seed, robust=robust, robust_scale=robust_scale,
                                 max_iter=max_iter, intrinsics_prior=intrinsics_prior, marker_prior=marker_prior,
                                 noise_px=noise_px, alternatives=alternatives, distortion=distortion,
                                 **{k: v for k, v in plain.items() if k in ("lbfgs_max_iter", "snap_structure")})

    P, stages_, info = learn_mounted_params(ds, solver, rk, learn_plain, max_iter, kp, marker_prior, noise_px)
    dist_nom = ds.distortion8
    c = ds.c
    models0 = [smallest_dist_model(row) for row in dist_nom] if dist_nom is not None and dist_nom.any() \
        else ["none"] * c
    if P.dist is not None:  # the fixed part chose a lens: keep its models as the start
        models0 = [smallest_dist_model(row) for row in P.dist.numpy()]
    dist_report = None
    if distortion != "none" or P.dist is not None:
        def fit_c(P_s, spec, it):
            t = time.perf_counter()
            out, P2 = stage_c_mounted(q, ds, P_s, mounts, solver, rk, it, k_prior=kp, marker_prior=marker_prior,
                                      dist=spec)
            stages_.append({"stage": f"c (distortion {'/'.join(sorted(set(spec.models)))})", "cost": out.cost,
                            "iterations": out.iterations, "seconds": time.perf_counter() - t, "stop": out.reason})
            return P2

        P, dist_report = choose_distortion(P, models0, q, pixels, fit_c, dist_nom, distortion,
                                           max_iter=min(max_iter, 40))
    model = DVSModel.from_params(P, gauge=GAUGE_HAND if mounts.hand[0] else GAUGE, image_size=ds.image_size)
    pred = model.predict_np(q)
    fit = fit_verdict(pred, pixels, noise_px)
    err = error_stats(pred, pixels)
    n_dist = 0 if dist_report is None else sum(len(DIST_MODELS[mo]) for mo in dist_report["models"])
    sigma = pixel_sigma(model, q, pixels, extra_dof=n_dist)
    secs = time.perf_counter() - t0
    model.meta = {"method": method, "seed": seed, "train_samples": int(ds.T), "train_error": err,
                  "noise_sigma_px": sigma, "seconds": secs, "stages": stages_,
                  "start": {"used": "mounted", "candidates_tried": 1, "tried": []}, "fit": fit.to_dict(),
                  "joint_types": model.kinematics.types,
                  "joint_types_source": "dataset" if ds.joint_types is not None else "detected",
                  "mounts": {"camera_mount": mounts.camera_mount, "feature_mount": mounts.feature_mount, **info}}
    if dist_report is not None:
        model.meta[DIST_KEY] = dist_report
    log.info(f"learned (mounted rig) in {secs:.2f} s: train error mean {err['mean']:.3f} px; {fit.reason}")
    return LearnResult(model, stages_, secs, err, fit=fit)
