"""Stage-a initialisation from one camera: incremental structure from motion, the robot as the moving object.

Index letters: T samples, c cameras, m features. A fixed camera watching a moving rigid object is the same
geometry as a moving camera watching a fixed object: sample t is a *view* with the "virtual camera"
``T_cam_obj(t) = T_cam_world T_world_ee(t)``. We reconstruct the object (the m features, in an object frame
that becomes the end-effector frame of stage a) and the virtual cameras by incremental SfM (Schoenberger &
Frahm, "Structure-from-Motion Revisited", CVPR 2016; the paper's appendix "Initialization by Structure from
Motion"), then read them back with world = camera frame: ``T_cam_world = I`` and
``T_world_ee(t) = T_cam_obj(t)``.

1. **Initial pair.** Every pair of samples sharing >= ``MIN_PAIR`` features is a candidate. For the
   candidates with the most shared features we estimate the essential matrix (five-point + RANSAC,
   OpenCV ``findEssentialMat``) from coordinates normalised with the nominal intrinsics, the relative pose
   (``recoverPose``: the one of four decompositions with the points in front of both views) and triangulate.
   A pair scores ``inliers x min(median triangulation angle, 20 deg)``: enough points *and* parallax. The
   choice is delicate (the paper notes it), so the best ``tries`` pairs are each taken through the whole
   pipeline and the reconstruction that registers the most samples at the lowest reprojection error wins.
2. **Registration** (next-best view first: most known features). A view whose known features are not
   coplanar is placed by PnP (``vision.pnp.pnp``: SQPnP / EPnP + RANSAC, then iterative refinement). A view that
   sees only coplanar known features (one marker) has the planar-pose ambiguity: IPPE gives both
   solutions; unless the second one reprojects clearly worse (``AMBIGUOUS_RATIO``) the view is *ambiguous*:
   kept out of triangulation and bundle adjustment and reported as not ok (stage a and the kinematic fit
   skip it; the full-model stage, which has the joints, uses its pixels).
3. **Triangulation** of features not yet known, from every unambiguous registered view that sees them
   (linear multi-view DLT), kept if the widest ray angle is >= ``MIN_ANGLE_DEG``, the point is in front of
   every view and it reprojects within ``MAX_REPROJ_PX``.
4. **Bundle adjustment** of the structure (globals) and the per-view poses (Schur blocks) with
   ``solvers.levenberg_marquardt`` (Huber kernel); the intrinsics stay at their nominal values (stage a
   frees them). Gauge: the RMS size of the structure is held (the rigid gauge is left to the damping, as in
   stage a). Views whose RMS reprojection error stays above ``MAX_VIEW_RMS_PX`` are dropped.
   Steps 2-4 repeat until no view or feature is added.
4b. **Depth reversal.** A small object far away is nearly an affine view, where every reconstruction has a
   mirror twin (X -> D X, R_t -> D R_t D, D = diag(1, 1, -1)) with the same image; perspective separates them
   only weakly and bundle adjustment does not cross from one basin to the other, so both are adjusted on
   the same views and the better fit is kept (on the synthetic cells the wrong one is about 20 % worse in
   RMS, and is what the incremental process lands on in about half of the cells).
5. **Gauge of the result**: the object frame is centred on the known features and scaled so that the median
   depth of their centroid over the views is 1 model unit.

**Cameras that overlap no other camera** (a rig where triangulation leaves a camera out, or no pair of
cameras shares enough features at the same samples): run the single-camera reconstruction in every camera
(:func:`sfm_one_camera`), take the camera that registers the most samples as the reference (world = its
frame), and bring every other camera k into it with :func:`align_to_reference`:

* the two reconstructions of the *same* rigid object are related by a similarity S (scale, rotation,
  translation) of the object frame, fitted in closed form (Umeyama 1991; ``core.geometry.kabsch`` with
  ``scale=True``) on the features both know
  (>= 3, not collinear) -- the features need not be seen at the same samples;
* at every sample registered by both, ``T_camk_world = T_camk_obj(t) S^-1 T_world_obj(t)^-1``; these
  estimates vote (a planar-ambiguous view may carry a flipped pose), and the agreeing ones are averaged
  (chordal mean of the rotations, median of the translations), so one common sample is enough;
* samples registered only by camera k get ``T_world_ee(t) = T_camk_world^-1 T_camk_obj(t) S^-1``.

:func:`initialise_by_sfm` does exactly this for c > 1 (a camera that cannot be aligned is reported with
``camera_ok = False``, and learning leaves it out of stage a). If two cameras know *disjoint* feature sets
(no shared marker at all), S is not observable from the structures; it is the hand-eye problem
``A_t X = Y B_t`` over the common samples (``X = S``, ``Y = T_camk_camref``), which is not wired here -- the
full-model stage can still take such a camera in from the joints once the others are learned.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from durablevs.core.errors import DVSError
from durablevs.core.geometry import kabsch, np_inv, np_T, triangulate_dlt
from durablevs.core.model import cameras, structure
from durablevs.core.residuals import pixel_residual
from durablevs.learning.triangulation_start import StageAInit, fill_unplaced
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt
from durablevs.vision.pnp import MIN_PNP, camera_matrix, pnp
from durablevs.vision.triangulation import normalise

MIN_PAIR = 8  # shared features for a robust essential matrix (the five-point solver needs 5, RANSAC more)
MIN_ANGLE_DEG = 2.0  # widest ray angle for a feature to be triangulated
MAX_REPROJ_PX = 4.0
MAX_VIEW_RMS_PX = 4.0
PLANAR_RATIO = 0.05  # smallest / largest singular value of centred points below which they are "coplanar"
AMBIGUOUS_RATIO = 2.0  # the planar-pose alternative must reproject this much worse (RMS) to be ruled out
AMBIGUOUS_PX = 1.0  # ... and by at least this many pixels
PAIR_CANDIDATES = 40  # pairs (most shared features first) whose essential matrix is estimated
SCALE_WEIGHT = 1e4
CONSENSUS_DEG = 5.0  # camera-to-camera rotations from different samples that agree within this vote together


@dataclass
class SfMResult:
    """One camera's reconstruction. Object frame: centred on the known features, median depth 1."""

    p_obj: np.ndarray  # (m, 3), NaN where not known
    T_cam_obj: np.ndarray  # (T, 4, 4), NaN where not registered
    registered: np.ndarray  # (T,) bool: a pose was found
    ambiguous: np.ndarray  # (T,) bool: registered, but the planar-pose ambiguity is unresolved
    rms_px: float  # RMS reprojection error (per coordinate) of the unambiguous views after BA
    pair: tuple  # the initial pair
    log: list = field(default_factory=list)

    @property
    def feature_ok(self) -> np.ndarray:
        return np.isfinite(self.p_obj).all(-1)

    @property
    def pose_ok(self) -> np.ndarray:
        return self.registered & ~self.ambiguous


# ---------------------------------------------------------------------------------------------------
# small geometric helpers


def _ray_angles(T_cam_obj: np.ndarray, X: np.ndarray) -> float:
    """Widest angle (rad) between the rays from the view centres (views (V, 4, 4)) to the point X (3,)."""
    C = np.einsum("vji,vj->vi", T_cam_obj[:, :3, :3], -T_cam_obj[:, :3, 3])  # centres in the object frame
    d = X[None] - C
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cosm = np.clip(d @ d.T, -1.0, 1.0)
    return float(np.arccos(cosm.min()))


def _project_np(T_cam_obj: np.ndarray, X: np.ndarray, k4: np.ndarray):
    """Views (..., 4, 4), points (..., N, 3) -> pixels (..., N, 2), depth (..., N)."""
    p = np.einsum("...ij,...nj->...ni", T_cam_obj[..., :3, :3], X) + T_cam_obj[..., None, :3, 3]
    z = p[..., 2]
    uv = p[..., :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[..., None] * k4[:2] + k4[2:]
    return uv, z


def _is_planar(X: np.ndarray) -> bool:
    if len(X) < 4:
        return True
    s = np.linalg.svd(X - X.mean(0), compute_uv=False)
    return s[2] < PLANAR_RATIO * s[0]


def _rms(T_cam_obj, X, uv, k4) -> float:
    pr, z = _project_np(T_cam_obj, X, k4)
    if (z <= 0).any():
        return float("inf")
    return float(np.sqrt(((pr - uv) ** 2).mean()))


def _refine(T, X, uv, k4):
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    rvec, tvec = cv2.solvePnPRefineLM(X.astype(np.float64), uv.astype(np.float64), camera_matrix(k4), None, rvec,
                                      T[:3, 3].reshape(3, 1).copy())
    R, _ = cv2.Rodrigues(rvec)
    return np_T(R, tvec.reshape(3))


def register_view(X: np.ndarray, uv: np.ndarray, k4: np.ndarray):
    """Pose of one view from known object points X (N, 3) and their pixels uv (N, 2).

    Returns (T_cam_obj (4, 4) or None, ambiguous: bool, rms_px). Coplanar points give the two IPPE
    solutions (Collins & Bartoli 2014), each refined on the actual points; the view is ambiguous unless the
    second one reprojects clearly worse.
    """
    if len(X) < MIN_PNP:
        return None, False, float("inf")
    if not _is_planar(X):
        T = pnp(X, uv, k4)
        if T is None:
            return None, False, float("inf")
        return T, False, _rms(T, X, uv, k4)
    c = X.mean(0)
    _, _, Vt = np.linalg.svd(X - c)
    if np.linalg.det(Vt) < 0:
        Vt[2] *= -1
    T_plane_obj = np_T(Vt, -Vt @ c)
    Xp = (X - c) @ Vt.T
    Xp[:, 2] = 0.0
    try:
        n_sol, rvecs, tvecs, _ = cv2.solvePnPGeneric(np.ascontiguousarray(Xp), np.ascontiguousarray(uv),
                                                     camera_matrix(k4), None,
                                                     flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        n_sol = 0
    cands = []
    for i in range(n_sol):
        R, _ = cv2.Rodrigues(rvecs[i])
        T = np_T(R, tvecs[i].reshape(3)) @ T_plane_obj
        T = _refine(T, X, uv, k4)
        e = _rms(T, X, uv, k4)
        if np.isfinite(e):
            cands.append((e, T))
    if not cands:
        T = pnp(X, uv, k4)
        return (None, False, float("inf")) if T is None else (T, True, _rms(T, X, uv, k4))
    cands.sort(key=lambda ct: ct[0])
    e0, T0 = cands[0]
    ambiguous = len(cands) > 1 and cands[1][0] < max(AMBIGUOUS_RATIO * e0, e0 + AMBIGUOUS_PX)
    return T0, bool(ambiguous), e0


# ---------------------------------------------------------------------------------------------------
# the pipeline for one camera


def _pair_candidates(uv, obs, k4):
    """Scored initial pairs, best first: (score, t1, t2, T_cam_obj(t2) with view t1 = identity,
    X (m, 3) triangulated (NaN elsewhere), median ray angle in degrees)."""
    Tn, m = obs.shape
    shared = obs.astype(int) @ obs.T.astype(int)
    np.fill_diagonal(shared, 0)
    iu = np.triu_indices(Tn, 1)
    cnt = shared[iu]
    order = np.argsort(-cnt, kind="stable")
    order = order[cnt[order] >= MIN_PAIR][:PAIR_CANDIDATES]
    thr = 1.5 / float(np.mean(k4[:2]))
    out = []
    for o in order:
        a, b = int(iu[0][o]), int(iu[1][o])
        both = obs[a] & obs[b]
        xa = normalise(uv[a][both], k4)
        xb = normalise(uv[b][both], k4)
        E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=thr)
        if E is None:
            continue
        best = None
        for k in range(E.shape[0] // 3):
            n_in, R, t, _ = cv2.recoverPose(E[3 * k: 3 * k + 3], xa, xb, np.eye(3), mask=mask.copy())
            if best is None or n_in > best[0]:
                best = (n_in, R, t[:, 0] / max(np.linalg.norm(t), 1e-12))
        if best is None:
            continue
        _, R, t = best
        Tb = np_T(R, t)
        Ta = np.eye(4)
        X = cv2.triangulatePoints(Ta[:3], Tb[:3], xa.T.astype(np.float64), xb.T.astype(np.float64))
        X = (X[:3] / X[3]).T
        ok = np.isfinite(X).all(1)
        uva, za = _project_np(Ta, X, k4)
        uvb, zb = _project_np(Tb, X, k4)
        err = np.maximum(np.linalg.norm(uva - uv[a][both], axis=1), np.linalg.norm(uvb - uv[b][both], axis=1))
        good = ok & (za > 0) & (zb > 0) & (err < MAX_REPROJ_PX)
        if good.sum() < MIN_PAIR - 2:
            continue
        C_b = -R.T @ t
        ra = X[good] / np.linalg.norm(X[good], axis=1, keepdims=True)
        rb = X[good] - C_b
        rb /= np.linalg.norm(rb, axis=1, keepdims=True)
        ang = np.degrees(np.median(np.arccos(np.clip((ra * rb).sum(1), -1, 1))))
        if ang < MIN_ANGLE_DEG:
            continue
        Xf = np.full((m, 3), np.nan)
        Xf[np.flatnonzero(both)[good]] = X[good]
        out.append((float(good.sum() * min(ang, 20.0)), a, b, Tb, Xf, float(ang)))
    out.sort(key=lambda r: -r[0])
    return out


def bundle_adjust(uv, obs, k4, F, poses, views, robust_scale=3.0, max_iter=30):
    """Refine known features F (m, 3) (NaN = unknown) and poses (T, 4, 4) of ``views`` (T,) bool in place.

    Returns the RMS reprojection error per coordinate over the views, and the per-view RMS (T,) (NaN for
    views not adjusted). Intrinsics k4 (4,) are held fixed.
    """
    fk = np.isfinite(F).all(-1)
    vi = np.flatnonzero(views)
    fi = np.flatnonzero(fk)
    ob = torch.as_tensor(obs[np.ix_(vi, fi)].astype(np.float64))[:, None]  # (V, 1, mf)
    tgt = torch.as_tensor(np.nan_to_num(uv[np.ix_(vi, fi)]))[:, None]  # (V, 1, mf, 2)
    K = torch.as_tensor(k4[None])
    I = torch.eye(4, dtype=torch.float64)[None]
    p0 = torch.as_tensor(F[fi])
    s0 = float(((p0 - p0.mean(0)) ** 2).sum(-1).mean().sqrt())
    gl = {"p": Var(p0.clone())}
    bl = {"T": Var(torch.as_tensor(poses[vi]).clone(), "se3_right")}

    def res(v):
        uvp, front, depth = cameras(structure(v["T"], v["p"]), K, I)
        r = pixel_residual(uvp, front, depth, tgt, ob, K)
        P = v["p"]
        s = ((P - P.mean(0)) ** 2).sum(-1).mean().sqrt()
        return r, (SCALE_WEIGHT * (s - s0)).reshape(1)

    if len(fi) >= 3 and len(vi) >= 2:
        levenberg_marquardt(res, gl, bl, robust=RobustKernel("huber", robust_scale), max_iter=max_iter, ftol=1e-8)
        F[fi] = gl["p"].value.numpy()
        poses[vi] = bl["T"].value.numpy()
    per_view = np.full(len(views), np.nan)
    sq, cnt = 0.0, 0
    for t in vi:
        sel = obs[t] & fk
        pr, z = _project_np(poses[t], F[sel], k4)
        d2 = ((pr - uv[t, sel]) ** 2).sum()
        per_view[t] = np.sqrt(d2 / max(1, 2 * sel.sum())) if (z > 0).all() else np.inf
        sq, cnt = sq + d2, cnt + 2 * sel.sum()
    return float(np.sqrt(sq / max(cnt, 1))), per_view


def _incremental(uv, obs, k4, F, poses, reg, amb, log, max_rounds=20):
    """Steps 2-4 until nothing changes; F, poses, reg, amb are updated in place. Returns the BA RMS."""
    Tn, m = obs.shape
    rejected = np.zeros(Tn, bool)
    rms, per_view = bundle_adjust(uv, obs, k4, F, poses, reg & ~amb, max_iter=10)
    for _round in range(max_rounds):
        changed = False
        # 2. registration, next-best view first
        known = np.isfinite(F).all(-1)
        cand = [(int((obs[t] & known).sum()), t) for t in range(Tn) if not reg[t] and not rejected[t]]
        for nk, t in sorted(cand, reverse=True):
            if nk < MIN_PNP:
                break
            sel = obs[t] & known
            T, ambiguous, e = register_view(F[sel], uv[t, sel], k4)
            if T is None or e > MAX_VIEW_RMS_PX:
                rejected[t] = True
                continue
            poses[t], reg[t], amb[t] = T, True, ambiguous
            changed = True
        # ambiguous views may become unambiguous once more of the structure they see is known
        for t in np.flatnonzero(reg & amb):
            sel = obs[t] & known
            if not _is_planar(F[sel]):
                T, ambiguous, e = register_view(F[sel], uv[t, sel], k4)
                if T is not None and not ambiguous and e <= MAX_VIEW_RMS_PX:
                    poses[t], amb[t] = T, False
                    changed = True
        # 3. triangulation of new features from unambiguous views
        good = reg & ~amb
        for j in np.flatnonzero(~known):
            vs = np.flatnonzero(good & obs[:, j])
            if len(vs) < 2:
                continue
            x = normalise(uv[vs, j], k4)
            X = triangulate_dlt(poses[vs], x)
            if not np.isfinite(X).all() or _ray_angles(poses[vs], X) < np.radians(MIN_ANGLE_DEG):
                continue
            pr, z = _project_np(poses[vs], np.broadcast_to(X, (len(vs), 1, 3)), k4)
            if (z <= 0).any() or np.linalg.norm(pr[:, 0] - uv[vs, j], axis=1).max() > MAX_REPROJ_PX:
                continue
            F[j] = X
            changed = True
        if not changed:
            break
        # 4. bundle adjustment (a few iterations: registration only needs it roughly right); views that
        # do not fit are dropped
        rms, per_view = bundle_adjust(uv, obs, k4, F, poses, reg & ~amb, max_iter=10)
        bad = reg & ~amb & (per_view > MAX_VIEW_RMS_PX)
        if bad.any() and (reg & ~amb).sum() - bad.sum() >= 2:
            reg[bad] = False
            rejected[bad] = True
            poses[bad] = np.nan
            log.append(f"dropped {int(bad.sum())} views that do not fit the structure (> {MAX_VIEW_RMS_PX} px RMS)")
    return rms


def mirror(F: np.ndarray, poses: np.ndarray):
    """The depth-reversed ("Necker") twin of a reconstruction, reflected about the centroid c of the known features.

    With F = c + Y: Y' = D Y, R'_t = D R_t D and the centroid stays where it is in every view
    (t'_t = R_t c + t_t), D = diag(1, 1, -1). Under affine projection the twin reprojects exactly like the
    original (D R_t Y has the same image x, y as R_t Y); only perspective tells them apart, weakly for an
    object a tenth of its distance across, so bundle adjustment from a start in the wrong basin stays there.
    """
    D = np.diag([1.0, 1.0, -1.0])
    c = np.nanmean(F, 0)
    P = poses.copy()
    P[:, :3, 3] = np.einsum("tij,j->ti", poses[:, :3, :3], c) + poses[:, :3, 3]
    P[:, :3, :3] = D @ poses[:, :3, :3] @ D
    return (F - c) @ D, P


def _reconstruct(uv, obs, k4, pair):
    """Incremental SfM from one initial pair. Returns (F, poses, registered, ambiguous, rms, log)."""
    _, a, b, Tb, X0, ang = pair
    Tn, m = obs.shape
    F = X0.copy()
    poses = np.full((Tn, 4, 4), np.nan)
    poses[a], poses[b] = np.eye(4), Tb
    reg = np.zeros(Tn, bool)
    reg[[a, b]] = True
    amb = np.zeros(Tn, bool)
    log = [f"initial pair samples {a}-{b}: {int(np.isfinite(X0).all(-1).sum())} features triangulated, "
           f"median ray angle {ang:.1f} deg"]
    rms = _incremental(uv, obs, k4, F, poses, reg, amb, log)
    # the depth-reversal twin: adjust it on the same views, keep it if it fits better, then grow it again
    good = reg & ~amb
    F2, P2 = mirror(F, poses)
    rms2, _ = bundle_adjust(uv, obs, k4, F2, P2, good, max_iter=25)
    rms, _ = bundle_adjust(uv, obs, k4, F, poses, good, max_iter=25)
    if rms2 < rms:
        log.append(f"depth-reversed twin fits better ({rms2:.3f} vs {rms:.3f} px RMS): taken")
        F, poses = F2, P2
        amb_views = reg & amb
        reg[amb_views], amb[amb_views] = False, False  # re-place them on the new structure
        poses[amb_views] = np.nan
        rms = _incremental(uv, obs, k4, F, poses, reg, amb, log)
    # views that see one plane of the structure only: re-place them on the final structure (a decision
    # taken on the twin, or on an early structure, does not carry over)
    known = np.isfinite(F).all(-1)
    for t in np.flatnonzero(reg):
        sel = obs[t] & known
        if not amb[t] and not _is_planar(F[sel]):
            continue
        T, ambiguous, e = register_view(F[sel], uv[t, sel], k4)
        if T is None:
            reg[t] = amb[t] = False
            poses[t] = np.nan
        else:
            poses[t], amb[t] = T, ambiguous
    rms, per_view = bundle_adjust(uv, obs, k4, F, poses, reg & ~amb, max_iter=30)
    return F, poses, reg, amb, rms, log


def sfm_one_camera(uv: np.ndarray, k4: np.ndarray, tries: int = 3) -> SfMResult:
    """Incremental SfM of the moving object seen by one camera. uv (T, m, 2) with NaN, k4 (4,) nominal."""
    uv = np.asarray(uv, dtype=np.float64)
    obs = np.isfinite(uv).all(-1)
    Tn, m = obs.shape
    pairs = _pair_candidates(uv, obs, k4)
    if not pairs:
        best_shared = 0
        if Tn >= 2:
            sh = obs.astype(int) @ obs.T.astype(int)
            np.fill_diagonal(sh, 0)
            best_shared = int(sh.max())
        raise DVSError(f"structure from motion needs two samples that share >= {MIN_PAIR} features with some "
                       f"parallax; the best pair shares {best_shared}. Collect samples where more markers are "
                       "seen together, or with larger end-effector rotations between them")
    seen = obs.sum(1) >= MIN_PNP
    best = None
    for pair in pairs[:tries]:
        F, poses, reg, amb, rms, log = _reconstruct(uv, obs, k4, pair)
        # quality: views placed, counting the unambiguous ones twice (a structure squashed flat by a poor
        # initial pair makes every view look planar-ambiguous); within 10 %, the lower reprojection error
        q = int(reg.sum()) + int((reg & ~amb).sum())
        if best is None or q > 1.1 * best[0] or (q >= best[0] / 1.1 and rms < best[1]):
            best = (q, rms, F, poses, reg, amb, log, pair)
        # nearly every view placed, a fair share of them unambiguously, at sub-pixel error: not beaten
        if reg.sum() >= 0.95 * seen.sum() and (reg & ~amb).sum() >= 0.4 * reg.sum() and rms < 1.0:
            break
    _, rms, F, poses, reg, amb, log, pair = best
    # 5. gauge: centre on the known features, median depth of their centroid = 1
    fk = np.isfinite(F).all(-1)
    c = F[fk].mean(0)
    Tc = np_T(np.eye(3), c)
    poses[reg] = poses[reg] @ Tc
    F = F - c
    depth = np.median(poses[reg & ~amb, 2, 3]) if (reg & ~amb).any() else 1.0
    s = 1.0 / max(abs(depth), 1e-9)
    F *= s
    poses[reg, :3, 3] *= s
    log.append(f"SfM: {int(fk.sum())}/{m} features, {int(reg.sum())}/{Tn} samples registered "
               f"({int((reg & amb).sum())} ambiguous single-plane views left out of stage a), "
               f"reprojection RMS {rms:.3f} px")
    return SfMResult(F, poses, reg, amb & reg, rms, (pair[1], pair[2]), log)


# ---------------------------------------------------------------------------------------------------
# several cameras: one reconstruction each, aligned on the shared structure


def align_to_reference(ref: SfMResult, other: SfMResult):
    """T_cam_other_cam_ref (4, 4) and the other's poses in the reference object frame, or None.

    Needs >= 3 non-collinear features known by both and >= 1 sample registered by both (several, where
    planar-ambiguous views are among them: the per-sample estimates vote).
    Returns (T_other_ref, T_camother_objref (T, 4, 4) NaN where not registered, n_shared_features, n_agreeing).
    """
    both = ref.feature_ok & other.feature_ok
    if both.sum() < 3:
        return None
    s, S = kabsch(other.p_obj[both], ref.p_obj[both], scale=True)
    if np.linalg.svd(ref.p_obj[both] - ref.p_obj[both].mean(0), compute_uv=False)[1] < 1e-6:
        return None  # collinear
    # rescale the other reconstruction by s, then the rigid S maps its object frame into the reference's
    Tk = other.T_cam_obj.copy()
    Tk[:, :3, 3] *= s
    Tk = Tk @ np_inv(S)  # T_camk_objref
    # one estimate of T_camk_camref per sample registered by both; views that are planar-ambiguous in either
    # camera may carry a flipped pose, so the estimates vote (rotations within CONSENSUS_DEG of each other)
    common = np.flatnonzero(ref.registered & other.registered)
    if len(common) == 0:
        return None
    Ts = np.einsum("tij,tjk->tik", Tk[common], np_inv(ref.T_cam_obj[common]))
    prefer = (ref.pose_ok & other.pose_ok)[common]
    ang = np.array([[_rot_deg(Ts[i], Ts[j]) for j in range(len(common))] for i in range(len(common))])
    votes = (ang < CONSENSUS_DEG).sum(1) + 0.5 * prefer  # unambiguous estimates win ties
    inl = ang[int(np.argmax(votes))] < CONSENSUS_DEG
    U, _, Vt = np.linalg.svd(Ts[inl, :3, :3].sum(0))
    Rm = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return np_T(Rm, np.median(Ts[inl, :3, 3], 0)), Tk, int(both.sum()), int(inl.sum())


def _rot_deg(A, B) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1))))


def initialise_by_sfm(pixels: np.ndarray, K_nominal: np.ndarray) -> StageAInit:
    """pixels (T, c, m, 2) with NaN, K_nominal (c, 4) -> StageAInit with world = reference camera frame.

    One camera: the SfM reconstruction read with world = camera. Several cameras that do not overlap: one
    reconstruction per camera aligned on the shared structure (see the module docstring).
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    Tn, c, m, _ = pixels.shape
    if K_nominal.shape != (c, 4):
        raise DVSError(f"K_nominal must have shape ({c}, 4), found {K_nominal.shape}")
    recs, errors = [], []
    for k in range(c):
        try:
            recs.append(sfm_one_camera(pixels[:, k], K_nominal[k]))
        except DVSError as e:
            recs.append(None)
            errors.append(f"camera {k}: {e}")
    if all(r is None for r in recs):
        raise DVSError("; ".join(errors))
    ref = int(np.argmax([-1 if r is None else int(r.pose_ok.sum()) for r in recs]))
    R0 = recs[ref]
    log = [f"camera {ref}: {line}" for line in R0.log] + errors
    T_cam = np.tile(np.eye(4), (c, 1, 1))
    cam_ok = np.zeros(c, bool)
    cam_ok[ref] = True
    poses = R0.T_cam_obj.copy()
    ok = R0.pose_ok.copy()
    for k in range(c):
        if k == ref or recs[k] is None:
            continue
        al = align_to_reference(R0, recs[k])
        if al is None:
            log.append(f"camera {k}: its reconstruction shares too few features or samples with camera {ref}; "
                       "left out of stage a")
            continue
        T_k_ref, Tk, nf, nt = al
        T_cam[k], cam_ok[k] = T_k_ref, True
        log.append(f"camera {k}: aligned to camera {ref} on {nf} shared features and {nt} common samples")
        add = recs[k].pose_ok & ~ok
        poses[add] = np.einsum("ij,tjk->tik", np_inv(T_k_ref), Tk[add])
        ok |= add
    feature_ok = R0.feature_ok.copy()
    F = fill_unplaced(R0.p_obj, feature_ok)
    poses[~ok] = np.eye(4)
    log.append(f"structure: {feature_ok.sum()}/{m} features, poses: {ok.sum()}/{Tn} samples, "
               f"cameras: {cam_ok.sum()}/{c}")
    return StageAInit(T_cam, K_nominal.copy(), F, poses, ok, cam_ok, feature_ok, ref, log)
