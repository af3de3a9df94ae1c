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

from dataclasses import dataclass, field

import cv2
import numpy as np

from durablevs.core.errors import DVSError
from durablevs.core.geometry import kabsch, np_inv, np_T
from durablevs.vision.pnp import MIN_PNP, pnp
from durablevs.vision.triangulation import in_front, normalise, triangulate_pair

MIN_PAIR = 8  # correspondences for a robust essential matrix


def fill_unplaced(F: np.ndarray, feature_ok: np.ndarray) -> np.ndarray:
    """Stand-in positions for the features a start could not place: F (m, 3) (NaN or anything where
    ``feature_ok`` (m,) is False) -> (m, 3). An unplaced corner goes to the centroid of the placed features plus its
    corner's offset in a small square (the median edge of the markers whose 4 corners were placed, else a tenth of
    the structure's radius): a marker never collapses to one point, where the square-marker prior
    (``core.residuals.square_marker_residual``) divides by its zero diagonal and the whole fit turns NaN."""
    F = np.array(F, dtype=np.float64)
    ok = np.asarray(feature_ok, bool)
    if ok.all():
        return F
    if not ok.any():
        return np.nan_to_num(F)
    ctr = F[ok].mean(0)
    m = F.shape[0]
    edge = 0.0
    if m % 4 == 0:
        full = ok.reshape(-1, 4).all(1)
        if full.any():
            c = F.reshape(-1, 4, 3)[full]
            edge = float(np.median(np.linalg.norm(c[:, 2] - c[:, 0], axis=-1))) / np.sqrt(2.0)
    if not edge > 0:
        edge = 0.1 * float(np.sqrt(((F[ok] - ctr) ** 2).sum(-1).mean())) or 1e-3
    h = edge / 2
    square = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    for j in np.flatnonzero(~ok):
        F[j] = ctr + square[j % 4]
    return F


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
    diagnostics: dict = field(default_factory=dict)  # e.g. the pair, its inlier share, the baseline/depth ratio


def camera_pairs(pixels: np.ndarray) -> list[tuple[int, int]]:
    """pixels (T, c, m, 2) with NaN -> the camera pairs (a < b) sharing >= MIN_PAIR observations at the same
    samples, most shared first (the first is the pair :func:`initialise_by_triangulation` picks by default)."""
    obs = np.isfinite(pixels).all(-1)
    c = obs.shape[1]
    shared = [(int((obs[:, i] & obs[:, j]).sum()), i, j) for i in range(c) for j in range(i + 1, c)]
    return [(i, j) for n, i, j in sorted(shared, key=lambda x: -x[0]) if n >= MIN_PAIR]


def pose_from_homography(xa: np.ndarray, xb: np.ndarray, thr: float):
    """Relative pose (R, t) of camera b from camera a for near-planar points: xa, xb (N, 2) normalised
    coordinates. Where the points are (nearly) coplanar the essential matrix is ill-conditioned, while the
    homography is not; ``decomposeHomographyMat`` gives up to four (R, t, plane normal) solutions, the
    visibility test (points in front of both cameras) leaves one or two, and the one whose triangulated
    points reproject best is kept. Returns None when no solution passes."""
    H, mask = cv2.findHomography(xa, xb, cv2.RANSAC, thr)
    if H is None:
        return None
    _, Rs, ts, normals = cv2.decomposeHomographyMat(H, np.eye(3))
    inl = mask.ravel().astype(bool)
    pa = xa[inl].reshape(-1, 1, 2).astype(np.float32)  # the visibility filter takes float32 points
    pb = xb[inl].reshape(-1, 1, 2).astype(np.float32)
    keep = cv2.filterHomographyDecompByVisibleRefpoints(Rs, normals, pa, pb)
    best = None
    for i in (np.asarray(keep).ravel() if keep is not None else range(len(Rs))):
        R, t = Rs[int(i)], ts[int(i)][:, 0]
        if np.linalg.norm(t) < 1e-12:
            continue
        Tb = np_T(R, t / np.linalg.norm(t))
        X = triangulate_pair(np.eye(4), Tb, xa[inl], xb[inl])
        front = in_front(np.eye(4), X) & in_front(Tb, X)
        proj = X @ R.T + t / np.linalg.norm(t)
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - xb[inl], axis=-1)
        score = (int(front.sum()), -float(np.median(err)))
        if best is None or score > best[0]:
            best = (score, R, t[:, None], int(inl.sum()))
    return None if best is None else best[1:]


def initialise_by_triangulation(pixels: np.ndarray, K_nominal: np.ndarray,
                                usable: np.ndarray | None = None, pair: tuple[int, int] | None = None,
                                relative_pose: str = "essential") -> StageAInit:
    """pixels (T, c, m, 2) with NaN, K_nominal (c, 4) -> StageAInit. Needs c >= 2 cameras with overlap.

    ``pair``: the camera pair to start from (default: the one sharing the most observations);
    ``relative_pose``: "essential" (five-point, any scene) or "homography" (near-planar scenes,
    :func:`pose_from_homography`)."""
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
    a, b = np.unravel_index(np.argmax(shared), shared.shape) if pair is None else pair
    a, b = int(min(a, b)), int(max(a, b))
    if c < 2 or shared[a, b] < MIN_PAIR:
        raise DVSError(f"triangulation needs two cameras sharing >= {MIN_PAIR} observations; the best pair shares "
                       f"{0 if c < 2 else shared[a, b]} (use the single-camera structure-from-motion start)")
    both = obs[:, a] & obs[:, b]
    xa = normalise(pixels[:, a][both], K_nominal[a])
    xb = normalise(pixels[:, b][both], K_nominal[b])
    thr = 1.5 / float(np.mean(K_nominal[[a, b], :2]))
    if relative_pose == "homography":
        hp = pose_from_homography(xa, xb, thr)
        if hp is None:
            raise DVSError(f"no relative pose of cameras {a}-{b} from the homography")
        R, t, n_inl = hp
    else:
        E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=thr)
        if E is None:
            raise DVSError("the essential matrix could not be estimated from the camera pair; "
                           "are the nominal intrinsics right?")
        E = E[:3]
        _, R, t, _ = cv2.recoverPose(E, xa, xb, np.eye(3), mask=mask)
        n_inl = int(mask.sum())
    T_cam = np.full((c, 4, 4), np.nan)
    T_cam[a] = np.eye(4)
    T_cam[b] = np_T(R, t[:, 0] / np.linalg.norm(t))
    log.append(f"cameras {a}-{b}: {relative_pose} from {both.sum()} correspondences, {n_inl} inliers")
    diagnostics = {"pair": [a, b], "relative_pose": relative_pose, "inlier_share": n_inl / max(1, int(both.sum()))}
    cam_ok = np.zeros(c, bool)
    cam_ok[[a, b]] = True
    # 2. triangulate everything seen by >= 2 registered cameras
    Xw = np.full((Tn, m, 3), np.nan)

    def retriangulate():
        Xw[:] = np.nan
        regs = np.flatnonzero(cam_ok)
        centre = {k: np_inv(T_cam[k])[:3, 3] for k in regs}  # optical centres (once, not per point)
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
                        base = np.linalg.norm(centre[ci] - centre[cj])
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
        # Kabsch chaining, most-shared first (ties: the latest sample). The shared counts change only when a
        # feature joins the structure, so they are kept per sample and recounted then: linear in T, where
        # recounting every sample at every step was quadratic (20 s of a 3000-sample start)
        known = np.isfinite(F).all(-1)
        shared_known = (tri & known).sum(1)  # (T,)
        unposed = np.isnan(poses[:, 0, 0])
        order = np.arange(Tn)
        while True:
            key = np.where(unposed & (shared_known >= 3), shared_known * Tn + order, -1)  # (count, t) as one int
            t = int(np.argmax(key))
            if key[t] < 0:
                break
            sh = tri[t] & known
            poses[t] = kabsch(F[sh], Xw[t, sh])
            unposed[t] = np.isnan(poses[t, 0, 0])
            new = tri[t] & ~known
            if new.any():
                F[new] = (Xw[t, new] - poses[t][:3, 3]) @ poses[t][:3, :3]
                known = np.isfinite(F).all(-1)
                shared_known = (tri & known).sum(1)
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
    F = fill_unplaced(F, feature_ok)
    poses[~sample_ok] = np.eye(4)
    T_cam[~cam_ok] = np.eye(4)
    log.append(f"structure: {feature_ok.sum()}/{m} features, poses: {sample_ok.sum()}/{Tn} samples, "
               f"cameras: {cam_ok.sum()}/{c}")
    depth = np.nanmedian(np.linalg.norm(Xw[np.isfinite(Xw).all(-1)], axis=-1)) if np.isfinite(Xw).any() else np.nan
    diagnostics["baseline_over_depth"] = float(1.0 / depth) if np.isfinite(depth) and depth > 0 else float("nan")
    return StageAInit(T_cam, K_nominal.copy(), F, poses, sample_ok, cam_ok, feature_ok, a, log, diagnostics)
