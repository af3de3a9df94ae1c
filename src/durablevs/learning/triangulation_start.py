"""Initialisation of stage a (cameras, feature structure, per-sample end-effector poses) by triangulation.

Index letters: T samples, c cameras, m features. The initial world frame is the frame of the reference
camera (the one of the best-connected camera pair) and the scale is |baseline of that pair| = 1.

1. best camera pair (most features seen by both at the same sample); essential matrix (five-point +
   RANSAC, OpenCV) from normalised coordinates with the nominal intrinsics; relative pose by
   ``recoverPose`` (cheirality test: the one of four solutions that puts the points in front of both);
2. every (sample, feature) seen by both is triangulated (``triangulatePoints``);
3. other cameras join by PnP (``solvePnPRansac``) against those 3-D points; cameras sharing too few join
   after step 5, by PnP against the structure placed at the recovered poses;
4. the structure F is built at the best-observed sample, and the other samples are aligned to it with the
   closed-form rigid fit (Arun et al. 1987 / Kabsch), chaining through samples that share >= 3 features,
   each newly aligned sample adding the features it saw to F;
5. samples with too few triangulated features are placed by PnP from one camera against F, and features
   seen in one camera only are triangulated from two samples of that camera (the robot moved, the camera
   did not: two virtual views of the end-effector frame); 4-5 repeat until nothing changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import kabsch, np_inv, np_T
from durablevs.vision.pnp import MIN_PNP, pnp
from durablevs.vision.triangulation import in_front, normalise, triangulate_pair

MIN_PAIR = 8  # correspondences for a robust essential matrix


@dataclass
class StageAInit:
    T_cam_world: np.ndarray  # (c, 4, 4), world = reference camera frame
    K: np.ndarray  # (c, 4)
    p_ee: np.ndarray  # (m, 3)
    T_world_ee: np.ndarray  # (T, 4, 4)
    sample_ok: np.ndarray  # (T,) bool: pose recovered
    camera_ok: np.ndarray  # (c,) bool: camera registered
    feature_ok: np.ndarray  # (m,) bool: feature position recovered
    ref_camera: int
    log: list


def initialise_by_triangulation(pixels: np.ndarray, K_nominal: np.ndarray,
                                usable: np.ndarray | None = None) -> StageAInit:
    """pixels (T, c, m, 2) with NaN, K_nominal (c, 4) -> StageAInit. Needs c >= 2 cameras with overlap."""
    Tn, c, m, _ = pixels.shape
    obs = np.isfinite(pixels).all(-1)
    if usable is not None:
        obs &= usable[:, None, None]
    log = []
    # 1. best pair
    shared = np.zeros((c, c), int)
    for i in range(c):
        for j in range(i + 1, c):
            shared[i, j] = shared[j, i] = (obs[:, i] & obs[:, j]).sum()
    a, b = np.unravel_index(np.argmax(shared), shared.shape)
    a, b = int(min(a, b)), int(max(a, b))
    if c < 2 or shared[a, b] < MIN_PAIR:
        raise DVSError(f"triangulation needs two cameras sharing >= {MIN_PAIR} observations; the best pair shares "
                       f"{0 if c < 2 else shared[a, b]} (use the single-camera structure-from-motion start)")
    both = obs[:, a] & obs[:, b]
    xa = normalise(pixels[:, a][both], K_nominal[a])
    xb = normalise(pixels[:, b][both], K_nominal[b])
    thr = 1.5 / float(np.mean(K_nominal[[a, b], :2]))
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=thr)
    if E is None:
        raise DVSError("the essential matrix could not be estimated from the camera pair; "
                       "are the nominal intrinsics right?")
    E = E[:3]
    _, R, t, _ = cv2.recoverPose(E, xa, xb, np.eye(3), mask=mask)
    T_cam = np.full((c, 4, 4), np.nan)
    T_cam[a] = np.eye(4)
    T_cam[b] = np_T(R, t[:, 0] / np.linalg.norm(t))
    log.append(f"cameras {a}-{b}: essential matrix from {both.sum()} correspondences, {int(mask.sum())} inliers")
    cam_ok = np.zeros(c, bool)
    cam_ok[[a, b]] = True
    # 2. triangulate everything seen by >= 2 registered cameras
    Xw = np.full((Tn, m, 3), np.nan)

    def retriangulate():
        Xw[:] = np.nan
        regs = np.flatnonzero(cam_ok)
        for t in range(Tn):
            for j in range(m):
                cams = [k for k in regs if obs[t, k, j]]
                if len(cams) < 2:
                    continue
                # the pair with the widest baseline among those that see it
                best, bi = None, -1.0
                for ii in range(len(cams)):
                    for jj in range(ii + 1, len(cams)):
                        ci, cj = cams[ii], cams[jj]
                        base = np.linalg.norm(np_inv(T_cam[ci])[:3, 3] - np_inv(T_cam[cj])[:3, 3])
                        if base > bi:
                            best, bi = (ci, cj), base
                ci, cj = best
                X = triangulate_pair(T_cam[ci], T_cam[cj], normalise(pixels[t, ci, j][None], K_nominal[ci]),
                                 normalise(pixels[t, cj, j][None], K_nominal[cj]))
                if in_front(T_cam[ci], X)[0] and in_front(T_cam[cj], X)[0]:
                    Xw[t, j] = X[0]

    retriangulate()
    # 3. other cameras by PnP against triangulated points
    for k in range(c):
        if cam_ok[k]:
            continue
        sel = obs[:, k] & np.isfinite(Xw).all(-1)
        Tk = pnp(Xw[sel], pixels[:, k][sel], K_nominal[k])
        if Tk is not None:
            T_cam[k] = Tk
            cam_ok[k] = True
            log.append(f"camera {k}: PnP against {sel.sum()} triangulated points")
    retriangulate()

    # 4-5. structure and poses
    F = np.full((m, 3), np.nan)
    poses = np.full((Tn, 4, 4), np.nan)
    tri = np.isfinite(Xw).all(-1)  # (T, m)
    r = int(np.argmax(tri.sum(1)))
    if tri[r].sum() < 3:
        raise DVSError("no sample has >= 3 features triangulated from two cameras; cannot build the structure")
    poses[r] = np.eye(4)
    F[tri[r]] = Xw[r, tri[r]]
    changed = True
    while changed:
        changed = False
        # Kabsch chaining, most-shared first
        while True:
            known = np.isfinite(F).all(-1)
            cand = [(int((tri[t] & known).sum()), t) for t in range(Tn) if np.isnan(poses[t, 0, 0])]
            cand = [ct for ct in cand if ct[0] >= 3]
            if not cand:
                break
            _, t = max(cand)
            sh = tri[t] & known
            poses[t] = kabsch(F[sh], Xw[t, sh])
            new = tri[t] & ~known
            if new.any():
                F[new] = (Xw[t, new] - poses[t][:3, 3]) @ poses[t][:3, :3]
            changed = True
        known = np.isfinite(F).all(-1)
        # PnP for samples without enough triangulated features
        for t in range(Tn):
            if np.isfinite(poses[t, 0, 0]):
                continue
            best = None
            for k in np.flatnonzero(cam_ok):
                sel = obs[t, k] & known
                if sel.sum() >= MIN_PNP and (best is None or sel.sum() > best[0]):
                    best = (sel.sum(), k, sel)
            if best is None:
                continue
            _, k, sel = best
            T_cam_ee = pnp(F[sel], pixels[t, k][sel], K_nominal[k])
            if T_cam_ee is not None:
                poses[t] = np_inv(T_cam[k]) @ T_cam_ee
                changed = True
        # cameras that did not register yet: PnP against the structure at known poses
        for k in range(c):
            if cam_ok[k]:
                continue
            have = np.isfinite(poses[:, 0, 0])
            sel = obs[:, k] & known[None] & have[:, None]
            if sel.sum() < MIN_PNP:
                continue
            P = np.einsum("tij,mj->tmi", poses[:, :3, :3], np.nan_to_num(F)) + poses[:, None, :3, 3]
            Tk = pnp(P[sel], pixels[:, k][sel], K_nominal[k])
            if Tk is not None:
                T_cam[k], cam_ok[k] = Tk, True
                log.append(f"camera {k}: joined late by PnP against the structure ({sel.sum()} points)")
                changed = True
        # features seen by one camera only: triangulate from two samples of that camera
        have = np.isfinite(poses[:, 0, 0])
        for j in np.flatnonzero(~known):
            best = None
            for k in np.flatnonzero(cam_ok):
                ts = np.flatnonzero(obs[:, k, j] & have)
                if len(ts) < 2:
                    continue
                # virtual cameras T_cam_ee = T_cam_world T_world_ee; pick the pair with the largest rotation
                Tv = np.einsum("ij,tjk->tik", T_cam[k], poses[ts])
                ang = np.array([[np.arccos(np.clip((np.trace(Tv[p, :3, :3].T @ Tv[q, :3, :3]) - 1) / 2, -1, 1))
                                 for q in range(len(ts))] for p in range(len(ts))])
                p, q = np.unravel_index(np.argmax(ang), ang.shape)
                if best is None or ang[p, q] > best[0]:
                    best = (ang[p, q], k, Tv[p], Tv[q], ts[p], ts[q])
            if best is None or best[0] < np.radians(3):
                continue
            _, k, Tp, Tq, tp, tq = best
            X = triangulate_pair(Tp, Tq, normalise(pixels[tp, k, j][None], K_nominal[k]),
                             normalise(pixels[tq, k, j][None], K_nominal[k]))
            if in_front(Tp, X)[0] and in_front(Tq, X)[0]:
                F[j] = X[0]
                changed = True
    sample_ok = np.isfinite(poses[:, 0, 0])
    feature_ok = np.isfinite(F).all(-1)
    if feature_ok.any():
        F[~feature_ok] = F[feature_ok].mean(0)
    poses[~sample_ok] = np.eye(4)
    T_cam[~cam_ok] = np.eye(4)
    log.append(f"structure: {feature_ok.sum()}/{m} features, poses: {sample_ok.sum()}/{Tn} samples, "
               f"cameras: {cam_ok.sum()}/{c}")
    return StageAInit(T_cam, K_nominal.copy(), F, poses, sample_ok, cam_ok, feature_ok, a, log)
