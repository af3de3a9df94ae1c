"""A stage-a start for one camera that moves relative to a planar set of points (a marker board seen by a hand
camera; a flat marker seen by a fixed camera): plane from homographies, then per-view PnP.

Index letters: T samples, m features.

Incremental structure from motion struggles here: a planar target seen by one camera makes every registration
two-fold ambiguous (the planar PnP twin) and the essential matrix degenerate. With the nominal intrinsics the
plane itself is easy: in a reference view r the board is the plane n . X = 1 (camera-r frame); the homography
from view r to view t (normalised coordinates) is H = R + t n^T, and of the up to four decompositions of each H
(Malis & Vargas 2007, ``cv2.decomposeHomographyMat``) the true normal is the one shared by every view. The
points are then the rays of view r cut by that plane, and each view's pose is the planar PnP (IPPE, Collins &
Bartoli 2014) of those points, the better of its two solutions, refined by Levenberg-Marquardt.
"""

from __future__ import annotations

import cv2
import numpy as np

from durablevs.core.errors import DVSError
from durablevs.learning.triangulation_start import StageAInit, fill_unplaced

PLANAR_RMS = 0.02  # s3 / s1 of the recovered points above which the target is not treated as planar
NORMAL_AGREE_DEG = 8.0  # candidate normals of two views within this angle count as the same plane
MIN_SHARED = 4  # features a view shares with the reference view for a homography


def _normalised(uv: np.ndarray, k4: np.ndarray) -> np.ndarray:
    """pixels (..., 2) -> normalised image coordinates (..., 2) of the pinhole k4 = [fx, fy, cx, cy]."""
    return (uv - k4[2:]) / k4[:2]


def plane_normal(x: np.ndarray, obs: np.ndarray, r: int) -> tuple[np.ndarray, int]:
    """The board plane n . X = 1 in view r's frame from the homographies to the other views: x (T, m, 2)
    normalised coordinates, obs (T, m) bool -> (n (3,), number of views agreeing)."""
    cands = []
    for t in range(len(x)):
        both = obs[r] & obs[t]
        if t == r or both.sum() < MIN_SHARED:
            continue
        H, _ = cv2.findHomography(x[r][both], x[t][both], 0)
        if H is None:
            continue
        _, _, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
        xr = np.concatenate([x[r][both], np.ones((int(both.sum()), 1))], 1)
        views = []
        for tt, nn in zip(ts, ns):
            nn = nn.reshape(3)
            if (xr @ nn > 0).all() and np.linalg.norm(tt) > 1e-3:  # the points in front of view r
                views.append(nn / np.linalg.norm(nn))
        cands.append(views)
    flat = [v for views in cands for v in views]
    if not flat:
        raise DVSError("planar start: no homography between the views")
    cos_tol = np.cos(np.radians(NORMAL_AGREE_DEG))
    best, support = None, -1
    for v in flat:
        agree = [max(views, key=lambda u: u @ v) for views in cands if views and max(u @ v for u in views) > cos_tol]
        if len(agree) > support:
            best, support = np.mean(agree, 0), len(agree)
    assert best is not None
    return best / np.linalg.norm(best), support


def initialise_planar(pixels: np.ndarray, K0: np.ndarray) -> StageAInit:
    """Stage-a start of camera 0 of pixels (T, c, m, 2) with NaN (cameras > 0 are left out), nominal K0 (c, 4):
    world = camera 0's frame in the reference view, scale = that view's distance to the board plane. Raises
    DVSError when the points are not planar or too few views share them."""
    px = pixels[:, 0]
    Tn, m = px.shape[:2]
    c = pixels.shape[1]
    k4 = K0[0]
    obs = np.isfinite(px).all(-1)
    if obs.sum(1).max() < 6:
        raise DVSError("planar start: no view sees 6 features")
    x = np.where(obs[..., None], _normalised(np.nan_to_num(px), k4), 0.0)
    r = int(np.argmax(obs.sum(1)))
    n, support = plane_normal(x, obs, r)
    if support < 2:
        raise DVSError("planar start: the views do not agree on a plane")
    Kc = np.array([[k4[0], 0, k4[2]], [0, k4[1], k4[3]], [0, 0, 1.0]])
    X = np.full((m, 3), np.nan)
    xr = np.concatenate([x[r], np.ones((m, 1))], 1)
    X[obs[r]] = xr[obs[r]] / (xr[obs[r]] @ n)[:, None]
    poses = np.tile(np.eye(4), (Tn, 1, 1))
    ok = np.zeros(Tn, bool)

    def register(t):
        sel = obs[t] & np.isfinite(X[:, 0])
        if sel.sum() < 4:
            return None
        nsol, rv, tv, err = cv2.solvePnPGeneric(X[sel], px[t][sel], Kc, None, flags=cv2.SOLVEPNP_IPPE)
        if not nsol:
            return None
        k = int(np.argmin(np.asarray(err).reshape(-1)))
        rvec, tvec = cv2.solvePnPRefineLM(X[sel], px[t][sel], Kc, None, rv[k].copy(), tv[k].copy())
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.reshape(3)
        return T

    for t in range(Tn):
        T = register(t)
        if T is not None:
            poses[t], ok[t] = T, True
    # features the reference view missed: the ray of each registered view that sees them, cut by the plane
    n_w = n  # the plane in the world (= reference camera) frame: n . X = 1
    for j in np.flatnonzero(~np.isfinite(X[:, 0])):
        pts = []
        for t_j in np.flatnonzero(ok & obs[:, j]):
            Rt, tt = poses[t_j, :3, :3], poses[t_j, :3, 3]
            ctr = -Rt.T @ tt
            d = Rt.T @ np.array([x[t_j, j, 0], x[t_j, j, 1], 1.0])
            lam = (1 - n_w @ ctr) / (n_w @ d)
            if lam > 0:
                pts.append(ctr + lam * d)
        if pts:
            X[j] = np.median(pts, 0)
    feature_ok = np.isfinite(X[:, 0])
    if feature_ok.sum() > obs[r].sum():  # the new features: register every view again with all of them
        for t in range(Tn):
            T = register(t)
            if T is not None:
                poses[t], ok[t] = T, True
    Xc = X[feature_ok]
    sv = np.linalg.svd(Xc - Xc.mean(0), compute_uv=False)
    if sv[2] / sv[0] > PLANAR_RMS:
        raise DVSError(f"planar start: the points are not planar (s3/s1 {sv[2] / sv[0]:.3f})")
    camera_ok = np.zeros(c, bool)
    camera_ok[0] = True
    T_cam_world = np.tile(np.eye(4), (c, 1, 1))
    lines = [f"planar start: reference view {r}, plane normal agreed by {support} views, {int(ok.sum())}/{Tn} "
             f"views registered, {int(feature_ok.sum())}/{m} features"]
    # the features are in the world (= reference camera) frame and each pose maps them into camera 0
    return StageAInit(T_cam_world, K0.copy(), fill_unplaced(X, feature_ok), poses, ok, camera_ok, feature_ok, 0, lines,
                      {"planar_support": support})
