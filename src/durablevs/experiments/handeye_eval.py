"""Our metric export against classic hand-eye calibration (issue 17 item 5), on cells of ``durablevs.sim.zoo``.

``dvs handeye-eval [--families ur5 iiwa7 random6] [--cells 20] [--samples 50] [--out docs/handeye.json]
[--md docs/export.md] [--json]``

Per cell (family x seed; 2 cameras, 3 markers with 4 cm edges, ``samples`` training samples with 0.4 px noise):

* **ours**: ``learn`` on the pixels and joints, then ``io.export.metric_calibration(model, 0.04)`` (the metric
  scale from the learned marker edge).
* **ours + camera_info** (``dvs handeye-eval --add-camera-info`` adds it to a results file): the same with what a
  ROS user has from a checkerboard calibration, ``dvs learn --camera-info``: the intrinsics prior centred on a
  camera_info made from the true intrinsics with each camera's focal lengths off by N(0, 0.3 %) and its principal
  point by N(0, 0.5 px) (:func:`camera_info_intrinsics`, seeded), sigmas ``io.camera_info.CAMERA_INFO_SIGMA``.
* **OpenCV**: ``cv2.calibrateRobotWorldHandEye`` (Shah's method, OpenCV's default) per camera and per marker,
  fed with the datasheet (true) kinematics of the zoo arm and a per-sample ``cv2.solvePnP`` (IPPE_SQUARE) of each
  marker seen, with the nominal intrinsics (~2 % off, what the dataset holds) and, in a second run, the true
  ones; distortion zero (the zoo renders none). A camera's pose is the view-count-weighted mean of its markers'
  estimates (chordal mean of the rotations); each marker's pose on the flange is the mean of the cameras'.

Gauge-free quantities only (the learned base is not the datasheet's: see ``io.export``), against the truth:

* camera-to-camera: the error of the distance between the two optical centres (mm) and the angle of the
  relative-rotation error (deg);
* each camera: the error of its centre's distance from joint 1's axis (mm) and of the angle between its optical
  axis and joint 1's axis (deg);
* markers: every corner seen at 100 held-out joints, in each camera's frame (mm; per cell the median).

A cell counts for "ours at least as good" when our value is <= OpenCV's (both runs), per variant of ours.
Numbers: ``docs/handeye.json``,
rendered by :func:`section` into ``docs/export.md``.

Diagnosis (is a miss the data's or the learner's?): :func:`oracle_fit` (the learner's stage c started from the
true model), :func:`crb_prediction` (Gauss-Newton covariance and the priors' linearised bias, propagated through
the export) and the factor settings of ``FACTORS`` (more samples, less noise, known or no intrinsics prior), run
by :func:`diagnose` (``dvs handeye-eval --out docs/handeye.json --diagnose N``) and rendered by
:func:`diagnosis_section`.

Why this module is long: the OpenCV baseline (PnP flip resolution, RANSAC, pose averaging), our export's scoring
and its diagnosis share the held-out truth and the gauge-free error definitions, so they stay in one module.
"""

from __future__ import annotations

import dataclasses
import logging
import statistics
import time

import cv2
import numpy as np
import torch

from durablevs.core.covariance import parameter_covariance
from durablevs.core.gauge import dh_free_mask, to_base_gauge
from durablevs.core.geometry import np_inv
from durablevs.core.model import GAUGE, DVSModel, Params
from durablevs.core.residuals import intrinsics_prior_weights, square_marker_residual
from durablevs.experiments.common import machine_info
from durablevs.io.atomic import atomic_write, write_json_atomic
from durablevs.io.camera_info import CAMERA_INFO_SIGMA, with_camera_info
from durablevs.io.export import metric_calibration
from durablevs.io.jsonable import to_jsonable
from durablevs.learning.learn import learn
from durablevs.learning.stages import D_PRIOR, stage_c
from durablevs.sim.zoo import chain_fk, make_zoo_cell
from durablevs.solvers import RobustKernel, levenberg_marquardt

log = logging.getLogger(__name__)

FAMILIES = ("ur5", "iiwa7", "random6")
MARKER = 0.04
NOISE = 0.4
TEST = 100
MIN_VIEWS = 5  # a marker seen by a camera in fewer samples is not given to OpenCV for that camera
GOALS = {"cam_cam_distance_mm": 2.0, "cam_cam_rotation_deg": 0.1, "marker_cam_mm": 1.0}
BETTER_CELLS = 18  # of 20
# what a user's checkerboard calibration (a ROS camera_info) gets wrong: each camera's focal lengths by one common
# relative error (fx, fy together: the aspect ratio is far better determined), sigma CI_FOCAL_REL, and the
# principal point by CI_CENTRE_PX per coordinate; drawn per cell from CI_SEED and the cell's seed
CI_FOCAL_REL = 0.003
CI_CENTRE_PX = 0.5
CI_SEED = 17
OURS = ("ours", "ours_camera_info")  # ours with the nominal intrinsics; with a camera_info prior (--camera-info)
OPENCV = ("opencv_nominal", "opencv_true", "opencv_camera_info")  # OpenCV with the nominal / true / camera_info K
CHECK_AGAINST = ("opencv_nominal", "opencv_true")  # the issue's "at least as good as OpenCV" runs


RANSAC_TRIALS = 100
STOP_SHARE = 0.9  # RANSAC stops once this share of the samples are inliers
INLIER_DEG = 10.0  # a PnP rotation within this of the hand-eye prediction is an inlier (PnP of a 4 cm marker
# at 2 m is good to a few degrees)
FLIP_PASSES = 2  # hand-eye solves after the first that re-pick each sample's PnP solution


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _handeye(T_cam_marker: list, T_base_flange: list) -> tuple[np.ndarray, np.ndarray]:
    """cv2.calibrateRobotWorldHandEye for a camera fixed in the base and a marker on the flange: lists of (4, 4)
    -> (T_cam_base, T_flange_marker). AX = ZB with OpenCV's names: "world" = the marker, "cam" = the camera,
    "base" = the flange, "gripper" = the robot base."""
    R_mf, t_mf, R_cb, t_cb = cv2.calibrateRobotWorldHandEye(
        [T[:3, :3].copy() for T in T_cam_marker], [T[:3, 3:4].copy() for T in T_cam_marker],
        [T[:3, :3].copy() for T in T_base_flange], [T[:3, 3:4].copy() for T in T_base_flange])
    return _T(R_cb, t_cb.ravel()), np_inv(_T(R_mf, t_mf.ravel()))


def _pick(S: np.ndarray, T_cb: np.ndarray, T_bf: np.ndarray, T_fm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the index of the PnP solution nearest the prediction T_cb T_bf T_fm, and that angle (deg).
    S (N, 2, 4, 4) the two solutions (the first repeated where IPPE gave one), T_bf (N, 4, 4)."""
    R_pred = np.einsum("ij,njk,kl->nil", T_cb[:3, :3], T_bf[:, :3, :3], T_fm[:3, :3])
    tr = np.einsum("nsji,nji->ns", S[:, :, :3, :3], R_pred)
    ang = np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))
    j = ang.argmin(1)
    return j, ang[np.arange(len(j)), j]


def _ransac_pick(S: np.ndarray, T_bf: np.ndarray, rng, trials: int = RANSAC_TRIALS) -> np.ndarray:
    """Per sample, the PnP solution (of IPPE's two) agreeing with the hand-eye solution of the most samples: each
    trial solves from 3 random samples with random solution choices; inliers are within INLIER_DEG.
    S (N, 2, 4, 4), T_bf (N, 4, 4) -> the chosen index per sample (N,)."""
    N = len(S)
    best, best_n = np.zeros(N, int), -1
    for _ in range(trials):
        idx = rng.choice(N, 3, replace=False)
        try:
            T_cb, T_fm = _handeye(list(S[idx, rng.integers(0, 2, 3)]), list(T_bf[idx]))
        except cv2.error:
            continue
        j, ang = _pick(S, T_cb, T_bf, T_fm)
        n = int((ang < INLIER_DEG).sum())
        if n > best_n:
            best, best_n = j, n
        if best_n >= STOP_SHARE * N:
            break
    return best


def _rotation_mean(Rs: list, w: list) -> np.ndarray:
    """Weighted chordal L2 mean of rotations (3, 3): the rotation nearest the weighted sum (SVD)."""
    M = sum(wi * R for wi, R in zip(w, Rs))
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def _angle_deg(R: np.ndarray) -> float:
    """The rotation angle of R (3, 3), degrees (from its trace; enough for errors well above 1e-6 deg)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def opencv_handeye(cell, ds, K: np.ndarray) -> tuple[np.ndarray, dict, dict]:
    """Classic calibration of every camera from ``ds`` (joints, pixels).

    K (c, 4) intrinsics given to PnP. Returns (T_cam_base (c, 4, 4), NaN where a camera got no marker with
    MIN_VIEWS views; T_flange_marker {k: (4, 4)}; info {"views": [[per marker] per camera]})."""
    h = MARKER / 2
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)  # ArUco / zoo corner order
    T_base_flange = chain_fk(cell.arm.dh, cell.arm.types, ds.joints)
    T_fm: dict = {}
    out = np.full((cell.c, 4, 4), np.nan)
    views = []
    rng = np.random.default_rng(0)
    cv2.setNumThreads(1)
    for i in range(cell.c):
        Km = np.array([[K[i, 0], 0, K[i, 2]], [0, K[i, 1], K[i, 3]], [0, 0, 1.0]])
        est, wts, vi = [], [], []
        for k in range(cell.m // 4):
            px = ds.pixels[:, i, 4 * k : 4 * k + 4]
            seen = np.isfinite(px).all((1, 2))
            vi.append(int(seen.sum()))
            if seen.sum() < MIN_VIEWS:
                continue
            sols, T_bf = [], []
            for t in np.flatnonzero(seen):
                nsol, rvs, tvs, rep = cv2.solvePnPGeneric(obj, px[t].astype(np.float64), Km, np.zeros(5),
                                                          flags=cv2.SOLVEPNP_IPPE_SQUARE)
                if nsol < 1:
                    continue
                order = np.argsort(np.ravel(rep))
                sols.append([_T(cv2.Rodrigues(rvs[j])[0], tvs[j].ravel()) for j in order])
                T_bf.append(T_base_flange[t])
            if len(sols) < 3:
                continue
            S, Tb = np.array([x if len(x) == 2 else x * 2 for x in sols]), np.array(T_bf)
            j = _ransac_pick(S, Tb, rng)
            for _ in range(FLIP_PASSES + 1):
                T_cb, T_fm_k = _handeye(list(S[np.arange(len(S)), j]), list(Tb))
                # IPPE's two solutions of a small square: keep the one the kinematics predict (flip resolution)
                j = _pick(S, T_cb, Tb, T_fm_k)[0]
            R_cm = list(j)
            est.append(T_cb)
            wts.append(len(R_cm))
            T_fm.setdefault(k, []).append((T_fm_k, len(R_cm)))
        views.append(vi)
        if est:
            out[i] = np.eye(4)
            out[i, :3, :3] = _rotation_mean([T[:3, :3] for T in est], wts)
            out[i, :3, 3] = np.average([T[:3, 3] for T in est], axis=0, weights=wts)
    markers = {}
    for k, lst in T_fm.items():
        T = np.eye(4)
        T[:3, :3] = _rotation_mean([x[0][:3, :3] for x in lst], [x[1] for x in lst])
        T[:3, 3] = np.average([x[0][:3, 3] for x in lst], axis=0, weights=[x[1] for x in lst])
        markers[k] = T
    return out, markers, {"views": views}


def gauge_free(T_base_cam: np.ndarray) -> dict:
    """T_base_cam (c, 4, 4) in a frame whose z is joint 1's axis (through the origin) -> the gauge-free numbers:
    {"cam_cam_distance" (m), "R_c0_c1" (3, 3), "axis_distance" (c,) m, "axis_angle" (c,) deg}."""
    t = T_base_cam[:, :3, 3]
    zc = T_base_cam[:, :3, 2]
    return {"cam_cam_distance": float(np.linalg.norm(t[1] - t[0])),
            "R_c0_c1": T_base_cam[0, :3, :3].T @ T_base_cam[1, :3, :3],
            "axis_distance": np.linalg.norm(t[:, :2], axis=1),
            "axis_angle": np.degrees(np.arccos(np.clip(zc[:, 2], -1, 1)))}


def _errors(est: dict, true: dict) -> dict:
    return {"cam_cam_distance_mm": 1e3 * abs(est["cam_cam_distance"] - true["cam_cam_distance"]),
            "cam_cam_rotation_deg": _angle_deg(est["R_c0_c1"].T @ true["R_c0_c1"]),
            "axis_distance_mm": (1e3 * np.abs(est["axis_distance"] - true["axis_distance"])).tolist(),
            "axis_angle_deg": np.abs(est["axis_angle"] - true["axis_angle"]).tolist()}


def _corner_errors(p_est: np.ndarray, p_true: np.ndarray, seen: np.ndarray) -> float:
    """Median corner distance (mm) over the seen (T, c, m) corners; NaN where p_est is missing counts as inf."""
    e = np.linalg.norm(p_est - p_true, axis=-1)[seen]
    return float(np.median(np.where(np.isfinite(e), e, np.inf)) * 1e3) if e.size else float("nan")


def held_out(cell, seed: int) -> dict:
    """The truth a model is scored against: gauge-free numbers, the held-out joints (TEST, n), every corner in each
    camera's frame there (TEST, c, m, 3) and which are seen (TEST, c, m)."""
    tg = cell.dataset(TEST, 7000 + seed, 0.0)
    T_base_cam_true = np_inv(cell.T_world_base) @ np_inv(cell.T_cam_world)
    T_wf = cell.T_world_base @ cell.fk(np.asarray(tg.joints))
    p_world = np.einsum("tij,mj->tmi", T_wf[:, :3, :3], cell.p_flange) + T_wf[:, None, :3, 3]
    p_cam_true = (np.einsum("cij,tmj->tcmi", cell.T_cam_world[:, :3, :3], p_world)
                  + cell.T_cam_world[None, :, None, :3, 3])
    return {"truth": gauge_free(T_base_cam_true), "T_base_cam": T_base_cam_true, "q": np.asarray(tg.joints),
            "p_cam": p_cam_true, "seen": tg.observed}


def model_errors(model: DVSModel, ho: dict, marker: float = MARKER) -> dict:
    """A model's gauge-free errors (``_errors`` keys plus "marker_cam_mm") after ``metric_calibration(model,
    marker)``; ``ho`` from :func:`held_out`."""
    return calibration_errors(metric_calibration(model, marker), ho)


def calibration_errors(cal, ho: dict) -> dict:
    """An exported calibration's gauge-free errors (``_errors`` keys plus "marker_cam_mm") against ``ho``."""
    e = _errors(gauge_free(cal.T_base_cam), ho["truth"])
    e["marker_cam_mm"] = _corner_errors(cal.corners_cam(ho["q"]), ho["p_cam"], ho["seen"])
    return e


def scale_error(cal, cell, ho: dict) -> float:
    """The metric scale's relative error: camera 0's distance from the learned base origin (on joint 1's axis at
    d_1) against the truth's."""
    return float(np.linalg.norm(cal.T_base_cam[0, :3, 3]) /
                 np.linalg.norm(ho["T_base_cam"][0, :3, 3] - [0, 0, cell.arm.dh[0, 1]]) - 1.0)


# Known intrinsics: the prior of stage c around the true K with these relative sigmas (focal, principal point)
KNOWN_K_PRIOR = (1e-5, 1e-5)
LEARN_PRIOR = (0.03, 0.02)  # learn()'s default intrinsics prior
LEARN_MARKER_PRIOR = 400.0  # learn()'s default square-marker prior


def true_params(cell):
    """The zoo cell's true model (as ``cli.core.zoo_true_model`` builds it) in the learner's gauge (world = base,
    |camera 0 centre| = 1): Params."""
    types = cell.joint_types if "P" in cell.joint_types else None
    return to_base_gauge(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world, types)


def known_k(ds, cell):
    """The dataset with the true intrinsics as its nominal ones (for a prior tight at the truth)."""
    return dataclasses.replace(ds, intrinsics=cell.K_true.copy())


def camera_info_intrinsics(cell, seed: int, focal_rel: float = CI_FOCAL_REL) -> np.ndarray:
    """(c, 4) the intrinsics of a checkerboard calibration of the cell's cameras: the truth with each camera's
    focal lengths off by one relative error ~ N(0, focal_rel) and each principal point coordinate by
    N(0, CI_CENTRE_PX) pixels (seeded by CI_SEED and ``seed``: the same draws for every focal_rel)."""
    rng = np.random.default_rng([CI_SEED, seed])
    K = np.asarray(cell.K_true, np.float64).copy()
    K[:, :2] *= 1.0 + focal_rel * rng.standard_normal((len(K), 1))
    K[:, 2:] += CI_CENTRE_PX * rng.standard_normal((len(K), 2))
    return K


def camera_info_data(ds, cell, seed: int, focal_rel: float = CI_FOCAL_REL):
    """The dataset as ``dvs learn --camera-info`` makes it from camera_info files holding
    :func:`camera_info_intrinsics` and zero distortion (plumb_bob; the zoo renders none)."""
    K = camera_info_intrinsics(cell, seed, focal_rel)
    infos = [{"intrinsics": K[k], "distortion": np.zeros(5), "image_size": np.asarray(ds.image_size)[k],
              "model": "plumb_bob"} for k in range(len(K))]
    return with_camera_info(ds, infos)


def oracle_fit(cell, ds, intrinsics_prior: tuple[float, float] | None = LEARN_PRIOR) -> tuple[DVSModel, dict]:
    """The maximum-likelihood fit started from the truth: the learner's final full stage (stage c, LM over the
    DH table, markers, K and cameras; the same Huber kernel, K prior around ``ds.intrinsics`` and square-marker
    prior) from :func:`true_params` on ``ds``. Returns (model, {"cost", "initial_cost", "iterations"})."""
    kp = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None
    out, P = stage_c(np.asarray(ds.joints), ds, true_params(cell), levenberg_marquardt, RobustKernel("huber", 3.0),
                     100, k_prior=kp, marker_prior=LEARN_MARKER_PRIOR if ds.m % 4 == 0 else None)
    return (DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size),
            {"cost": float(out.cost), "initial_cost": float(out.initial_cost), "iterations": int(out.iterations)})


def _rotvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()


def _params_at(P0: Params, x: np.ndarray, dh_idx: np.ndarray) -> Params:
    """P0 moved by x: the free DH entries (additive), p_ee and K (additive), each camera by a left turn and shift
    (6 per camera: rotation vector, translation)."""
    dh, p_ee, K, Tc = (v.detach().numpy().copy() for v in (P0.dh, P0.p_ee, P0.K, P0.T_cam_world))
    k = len(dh_idx)
    dh.reshape(-1)[dh_idx] += x[:k]
    p_ee += x[k : k + p_ee.size].reshape(p_ee.shape)
    k += p_ee.size
    K += x[k : k + K.size].reshape(K.shape)
    k += K.size
    for i in range(len(Tc)):
        d = x[k + 6 * i : k + 6 * i + 6]
        D = _T(cv2.Rodrigues(np.ascontiguousarray(d[:3]))[0], d[3:])
        Tc[i] = D @ Tc[i]
    t = lambda a: torch.as_tensor(a)  # noqa: E731
    return Params(P0.T_world_base.clone(), t(dh), t(p_ee), t(K), t(Tc), P0.joint_types)


def crb_prediction(cell, ds, noise_px: float, intrinsics_prior: tuple[float, float] | None = LEARN_PRIOR,
                   seed: int = 0, eps: float = 1e-6) -> dict:
    """The Cramer-Rao / Gauss-Newton prediction of the exported errors at the truth: C = sigma^2 (J^T J + W)^+ of
    the learner's free parameters (``true_params``; J the pixel Jacobian on ``ds``'s observed corners, W the
    information of the K, square-marker and DH-offset priors; the scale gauge projected out),
    propagated by central differences (step ``eps``) through ``metric_calibration`` to the gauge-free numbers.

    Returns {"cam_cam_distance_mm": predicted median |error| from the noise (0.674 sigma),
    "cam_cam_distance_sigma_mm", "cam_cam_rotation_rms_deg", "marker_cam_rms_mm": the median over seen held-out
    corners of each corner's RMS 3-D error, and "bias_*": the same three quantities' shift caused by the priors
    (the K prior is centred on the nominal intrinsics, not the true ones)}."""
    P0 = true_params(cell)
    ho = held_out(cell, seed)
    dh_idx = np.flatnonzero(dh_free_mask(ds.n, P0.joint_types, P0.dh).numpy().reshape(-1))
    p = len(dh_idx) + P0.p_ee.numel() + P0.K.numel() + 6 * P0.K.shape[0]
    obs = np.repeat(ds.observed[..., None], 2, -1).reshape(-1)
    q = np.asarray(ds.joints)
    kp = intrinsics_prior_weights(ds.intrinsics, ds.image_size, *intrinsics_prior) if intrinsics_prior else None
    K_nom = np.asarray(ds.intrinsics)
    seen = ho["seen"]

    def outputs(P: Params) -> tuple[np.ndarray, np.ndarray]:
        model = DVSModel.from_params(P, gauge=GAUGE, image_size=ds.image_size)
        px = np.nan_to_num(model.predict_np(q).reshape(-1)[obs])
        cal = metric_calibration(model, MARKER)
        g = gauge_free(cal.T_base_cam)
        prior = [D_PRIOR["c"] * P.dh[1:-1, 1].numpy(), square_marker_residual(P.p_ee, LEARN_MARKER_PRIOR).numpy()]
        if kp is not None:
            prior.append(((P.K.numpy() - K_nom) * kp).reshape(-1))
        return (np.concatenate([px, np.concatenate(prior)]),
                np.concatenate([[g["cam_cam_distance"]], g["R_c0_c1"].reshape(-1),
                                cal.corners_cam(ho["q"])[seen].reshape(-1)]))

    n_px = int(obs.sum())
    r0, f0 = outputs(P0)
    Jr, Jf = np.zeros((r0.size, p)), np.zeros((f0.size, p))
    for j in range(p):
        e = np.zeros(p)
        e[j] = eps
        (rp, fp), (rm, fm) = outputs(_params_at(P0, e, dh_idx)), outputs(_params_at(P0, -e, dh_idx))
        Jr[:, j], Jf[:, j] = (rp - rm) / (2 * eps), (fp - fm) / (2 * eps)
    H = Jr.T @ Jr  # pixel rows and prior rows, both in pixels
    # the scale gauge (every length times 1 + e; stage c pins it with a residual) is projected out explicitly: a
    # relative pseudo-inverse cut would also drop the weak focal-length / distance trade this is about
    g = np.concatenate([P0.dh.numpy().copy().reshape(-1) * np.tile([0, 1, 1, 0], ds.n).astype(bool),
                        np.zeros(0)])[dh_idx]
    g = np.concatenate([g, P0.p_ee.numpy().reshape(-1), np.zeros(P0.K.numel())]
                       + [np.r_[np.zeros(3), t] for t in P0.T_cam_world[:, :3, 3].numpy()])
    C1 = parameter_covariance(H, 1.0, gauge=g[:, None])
    C = noise_px**2 * C1
    # the priors' bias (the K prior pulls towards the nominal intrinsics): the linearised shift of the optimum on
    # noise-free pixels, -(J^T J)^+ J^T r with r the prior residuals at the truth (the pixel residuals are 0 there)
    r_prior = np.concatenate([np.zeros(n_px), r0[n_px:]])
    bias = -C1 @ (Jr.T @ r_prior)
    g_d = Jf[0]
    sd = float(np.sqrt(g_d @ C @ g_d))
    # relative rotation: the rotation vector of R0^T R(x), linearised from the matrix entries' derivatives
    R0 = f0[1:10].reshape(3, 3)
    dR = Jf[1:10].reshape(3, 3, p)
    W = np.einsum("ji,jkp->ikp", R0, dR)  # R0^T dR: skew per parameter
    Jrot = np.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2
    srot = float(np.degrees(np.sqrt(np.trace(Jrot @ C @ Jrot.T))))
    Jc = Jf[10:].reshape(-1, 3, p)
    corner_var = np.einsum("kip,pq,kiq->k", Jc, C, Jc)
    corner_bias = np.linalg.norm(Jc @ bias, axis=1)
    return {"cam_cam_distance_mm": 0.6745 * sd * 1e3, "cam_cam_distance_sigma_mm": sd * 1e3,
            "cam_cam_rotation_rms_deg": srot,
            "marker_cam_rms_mm": float(np.median(np.sqrt(np.maximum(corner_var, 0)))) * 1e3,
            "bias_cam_cam_distance_mm": float(abs(g_d @ bias)) * 1e3,
            "bias_cam_cam_rotation_deg": float(np.degrees(np.linalg.norm(Jrot @ bias))),
            "bias_marker_cam_mm": float(np.median(corner_bias)) * 1e3, "parameters": p}


# name -> (samples, noise px, intrinsics): "nominal" = the learner's prior around the dataset's nominal K,
# "known" = a prior tight at the true K, "none" = no K prior (the data's own information), "camera_info" = the
# CAMERA_INFO_SIGMA prior around a checkerboard calibration's K (camera_info_intrinsics); "camera_info_0.1": a
# better calibration, focal lengths off by 0.1 % (the same draws scaled) and a 0.1 % focal prior
FACTORS = {"base": (50, NOISE, "nominal"), "samples_200": (200, NOISE, "nominal"), "noise_0.1": (50, 0.1, "nominal"),
           "known_K": (50, NOISE, "known"), "no_K_prior": (50, NOISE, "none"), "all_three": (200, 0.1, "known"),
           "camera_info": (50, NOISE, "camera_info"), "camera_info_200": (200, NOISE, "camera_info"),
           "camera_info_0.1": (50, NOISE, "camera_info_0.1")}
# camera_info intrinsics mode -> (the focal lengths' relative error sigma, the prior's sigmas)
CI_MODES = {"camera_info": (CI_FOCAL_REL, CAMERA_INFO_SIGMA), "camera_info_0.1": (0.001, (0.001, CAMERA_INFO_SIGMA[1]))}
FACTOR_ROW = {"base": "ours", "camera_info": "ours_camera_info"}  # settings whose learner is a comparison column


def factor_data(cell, seed: int, name: str):
    """The training dataset and the intrinsics prior (None: none) of factor setting ``name`` (FACTORS)."""
    T, noise, kmode = FACTORS[name]
    ds = cell.dataset(T, seed, noise)
    if kmode == "known":
        return known_k(ds, cell), KNOWN_K_PRIOR
    if kmode in CI_MODES:
        rel, sigma = CI_MODES[kmode]
        return camera_info_data(ds, cell, seed, rel), sigma
    return ds, (LEARN_PRIOR if kmode == "nominal" else None)


def diagnose_cell(family: str, seed: int, factors=tuple(FACTORS), learned: bool = True) -> dict:
    """Is the miss the data's or the learner's? Per factor setting (samples, noise px, known intrinsics; "base" is
    the comparison's own data): the oracle refinement's errors and (``learned``) the learner's on the same data."""
    cell = make_zoo_cell(family, 2, seed, marker_size=MARKER)
    ho = held_out(cell, seed)
    out: dict = {}
    for name in factors:
        T, noise, kmode = FACTORS[name]
        ds, prior = factor_data(cell, seed, name)
        r: dict = {"samples": T, "noise_px": noise, "intrinsics": kmode}
        t0 = time.perf_counter()
        model, info = oracle_fit(cell, ds, prior)
        r["oracle"] = {**model_errors(model, ho), **info, "seconds": time.perf_counter() - t0}
        if learned and name not in FACTOR_ROW:  # base, camera_info: the comparison row's columns
            t0 = time.perf_counter()
            try:
                res = learn(ds, seed=seed, intrinsics_prior=prior or (0.0, 0.0))
                r["ours"] = {**model_errors(res.model, ho), "seconds": time.perf_counter() - t0}
            except Exception as ex:  # a failing cell is a row of the table
                r["ours"] = {"error": f"{type(ex).__name__}: {ex}"}
        out[name] = r
    return out


def variant_errors(cell, ds, seed: int, ho: dict) -> dict:
    """The row entries of ours with a camera_info prior (``dvs learn --camera-info``: the CAMERA_INFO_SIGMA prior
    around :func:`camera_info_intrinsics`) on the cell's training data ``ds``: "ours_camera_info" (the errors,
    or {"error"} when learning fails), "opencv_camera_info" (OpenCV given the same camera_info intrinsics) and the
    camera_info's own focal (relative) and principal point (px) errors."""
    ds_ci = camera_info_data(ds, cell, seed)
    out: dict = {"camera_info_focal_error_rel": (ds_ci.intrinsics[:, 0] / cell.K_true[:, 0] - 1.0).tolist(),
                 "camera_info_centre_error_px": (ds_ci.intrinsics[:, 2:] - cell.K_true[:, 2:]).tolist(),
                 # what the same user would feed OpenCV: the camera_info's intrinsics
                 "opencv_camera_info": opencv_errors(cell, ds, ds_ci.intrinsics, ho)}
    t0 = time.perf_counter()
    try:
        res = learn(ds_ci, seed=seed, intrinsics_prior=CAMERA_INFO_SIGMA)
    except Exception as ex:  # a failing cell is a row of the table
        out["ours_camera_info"] = {"error": f"{type(ex).__name__}: {ex}"}
        return out
    out["ours_camera_info"] = {**model_errors(res.model, ho), "learn_s": time.perf_counter() - t0,
                               "focal_error_rel": (res.model.cameras.K.detach().numpy()[:, 0]
                                                   / cell.K_true[:, 0] - 1.0).tolist()}
    # diagnosis, not a method: the same model with the scale that makes camera 0's distance exact (the most a
    # better metric scale, e.g. from a datasheet's link lengths, could give)
    scale_err = scale_error(metric_calibration(res.model, MARKER), cell, ho)
    out["ours_camera_info"]["scale_error_rel"] = scale_err
    out["ours_camera_info_oracle_scale"] = model_errors(res.model, ho, MARKER / (1.0 + scale_err))
    return out


def add_camera_info_variant(r: dict, save_to: str | None = None, command: str = "") -> dict:
    """Add the camera_info variant (:func:`variant_errors`) to every row of results ``r`` that lacks it (in
    place; also returned), then recompute summary and checks; ``save_to``: write ``r`` there after every cell
    (an interrupted run keeps its cells and a rerun goes on from them)."""
    cfg = r["config"]
    cfg.setdefault("command", "dvs handeye-eval --out docs/handeye.json --md docs/export.md")
    cfg["camera_info"] = camera_info_config()
    if command:  # every run, in order (a rerun that finds every cell done only re-renders)
        cfg["commands_added"] = cfg.get("commands_added", []) + [command]
    for row in r["rows"]:
        if "opencv_camera_info" in row or "ours" not in row:
            continue
        t0 = time.perf_counter()
        cell = make_zoo_cell(row["family"], 2, row["seed"], marker_size=MARKER)
        ds = cell.dataset(row["samples"], row["seed"], NOISE)
        row.update(to_jsonable(variant_errors(cell, ds, row["seed"], held_out(cell, row["seed"]))))
        cfg["variant_seconds"] = cfg.get("variant_seconds", 0.0) + time.perf_counter() - t0
        v = row["ours_camera_info"]
        log.info("camera_info %s seed %d: %.2f mm / %.3f deg / %.2f mm", row["family"], row["seed"],
                 v.get("cam_cam_distance_mm", float("nan")), v.get("cam_cam_rotation_deg", float("nan")),
                 v.get("marker_cam_mm", float("nan")))
        _resummarize(r)
        if save_to:
            save(r, save_to)
    _resummarize(r)
    return r


def _resummarize(r: dict) -> None:
    summary = summarize(r["rows"])
    r["summary"], r["checks"] = to_jsonable(summary), to_jsonable(checks(summary))
    if any("diagnosis" in x for x in r["rows"]):
        r["diagnosis_summary"] = to_jsonable(diagnosis_summary(r["rows"]))


def camera_info_config() -> dict:
    return {"focal_error_rel_sigma": CI_FOCAL_REL, "centre_error_px_sigma": CI_CENTRE_PX, "seed": CI_SEED,
            "prior_sigma_focal_rel": CAMERA_INFO_SIGMA[0], "prior_sigma_centre_rel_image": CAMERA_INFO_SIGMA[1]}


def run_cell(family: str, seed: int, samples: int = 50) -> dict:
    """One cell: ours and OpenCV (nominal and true intrinsics), errors of every gauge-free quantity."""
    cell = make_zoo_cell(family, 2, seed, marker_size=MARKER)
    ds = cell.dataset(samples, seed, NOISE)
    row: dict = {"family": family, "seed": seed, "samples": samples}
    ho = held_out(cell, seed)
    t0 = time.perf_counter()
    try:
        res = learn(ds, seed=seed)
    except Exception as ex:  # a failing cell is a row of the table
        row["error"] = f"{type(ex).__name__}: {ex}"
        return row
    row["learn_s"] = time.perf_counter() - t0
    cal = metric_calibration(res.model, MARKER)
    row["scale_error_rel"] = scale_error(cal, cell, ho)
    K_learned = res.model.cameras.K.detach().numpy()
    row["focal_error_rel"] = (K_learned[:, 0] / cell.K_true[:, 0] - 1.0).tolist()
    row["nominal_focal_error_rel"] = (cell.intrinsics[:, 0] / cell.K_true[:, 0] - 1.0).tolist()
    row["ours"] = calibration_errors(cal, ho)
    row.update(variant_errors(cell, ds, seed, ho))
    # diagnosis, not a method: the same model with the scale that makes camera 0's distance exact
    row["ours_oracle_scale"] = model_errors(res.model, ho, MARKER / (1.0 + row["scale_error_rel"]))
    for name, K in (("opencv_nominal", cell.intrinsics), ("opencv_true", cell.K_true)):
        row[name] = opencv_errors(cell, ds, K, ho)
    return row


def opencv_errors(cell, ds, K: np.ndarray, ho: dict) -> dict:
    """OpenCV's hand-eye (:func:`opencv_handeye`, intrinsics K (c, 4)) on ``ds``, scored like ours against the
    held-out truth ``ho``: the ``_errors`` keys, "marker_cam_mm" and "views" (or {"error", "views"})."""
    h = MARKER / 2
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
    T_cb, T_fm, info = opencv_handeye(cell, ds, K)
    r: dict = {"views": info["views"]}
    if not np.isfinite(T_cb).all():
        r["error"] = "a camera got no marker with enough views"
        return r
    r.update(_errors(gauge_free(np_inv(T_cb)), ho["truth"]))
    p_fl = np.full((cell.m, 3), np.nan)
    for k, T in T_fm.items():
        p_fl[4 * k : 4 * k + 4] = sq @ T[:3, :3].T + T[:3, 3]
    T_bf = chain_fk(cell.arm.dh, cell.arm.types, ho["q"])
    p_b = np.einsum("tij,mj->tmi", T_bf[:, :3, :3], p_fl) + T_bf[:, None, :3, 3]
    p_c = np.einsum("cij,tmj->tcmi", T_cb[:, :3, :3], p_b) + T_cb[None, :, None, :3, 3]
    r["marker_cam_mm"] = _corner_errors(p_c, ho["p_cam"], ho["seen"])
    return r


DIAG_KEYS = ("cam_cam_distance_mm", "cam_cam_rotation_deg", "marker_cam_mm")
CRB_KEYS = {"cam_cam_distance_mm": ("cam_cam_distance_mm", "bias_cam_cam_distance_mm"),
            "cam_cam_rotation_deg": ("cam_cam_rotation_rms_deg", "bias_cam_cam_rotation_deg"),
            "marker_cam_mm": ("marker_cam_rms_mm", "bias_marker_cam_mm")}


def crb_cell(family: str, seed: int, factors=("base",)) -> dict:
    """:func:`crb_prediction` per factor setting of one cell: {factor: prediction}."""
    cell = make_zoo_cell(family, 2, seed, marker_size=MARKER)
    out = {}
    for name in factors:
        ds, prior = factor_data(cell, seed, name)
        out[name] = crb_prediction(cell, ds, FACTORS[name][1], prior, seed=seed)
    return out


def merge_diagnosis(r: dict, family: str, seed: int, diag: dict | None = None, crb: dict | None = None) -> None:
    """Attach a cell's :func:`diagnose_cell` (and :func:`crb_cell`) results to its row of ``r`` (in place), then
    recompute ``r["diagnosis_summary"]``."""
    row = next(x for x in r["rows"] if x["family"] == family and x["seed"] == seed)
    d = row.setdefault("diagnosis", {})
    for name, v in (diag or {}).items():
        d.setdefault(name, {}).update(to_jsonable(v))
    for name, v in (crb or {}).items():
        T, noise, kmode = FACTORS[name]
        d.setdefault(name, {"samples": T, "noise_px": noise, "intrinsics": kmode})["crb"] = to_jsonable(v)
    r["diagnosis_summary"] = diagnosis_summary(r["rows"])


def diagnosis_summary(rows: list[dict]) -> dict:
    """Per factor setting: the cells diagnosed, the medians of the oracle refinement's errors (and the learner's
    where run; for "base" the comparison's "ours" on the same cells), the CRB predictions' medians, and for "base"
    the cells where ours is within 5 % (or 0.05 mm / 0.005 deg) of the oracle."""
    out: dict = {}
    for name in FACTORS:
        rs = [x for x in rows if name in x.get("diagnosis", {})]
        if not rs:
            continue
        s: dict = {"samples": FACTORS[name][0], "noise_px": FACTORS[name][1], "intrinsics": FACTORS[name][2]}
        for who in ("oracle", "ours"):
            src = [x.get(FACTOR_ROW[name]) if (who == "ours" and name in FACTOR_ROW)
                   else x["diagnosis"][name].get(who) for x in rs]
            src = [v for v in src if v and "error" not in v]
            if src:
                s[who] = {"cells": len(src), **{k: statistics.median(v[k] for v in src) for k in DIAG_KEYS}}
        cr = [x["diagnosis"][name]["crb"] for x in rs if "crb" in x["diagnosis"][name]]
        if cr:
            s["crb"] = {"cells": len(cr), **{f"{k}_{part}": statistics.median(v[ck] for v in cr)
                                             for k, cks in CRB_KEYS.items()
                                             for part, ck in zip(("noise", "bias"), cks)}}
        ours = [(x.get(FACTOR_ROW[name]) if name in FACTOR_ROW else x["diagnosis"][name].get("ours"),
                 x["diagnosis"][name].get("oracle")) for x in rs]
        pairs = [(a, b) for a, b in ours if a and b and "error" not in a]
        if pairs:
            tol = {"cam_cam_distance_mm": 0.05, "cam_cam_rotation_deg": 0.005, "marker_cam_mm": 0.05}
            s["ours_at_oracle"] = {k: sum(abs(a[k] - b[k]) <= max(tol[k], 0.05 * b[k]) for a, b in pairs)
                                   for k in DIAG_KEYS}
            s["pairs"] = len(pairs)
        out[name] = s
    return out


def diagnose(r: dict, cells: int, factors=tuple(FACTORS), crb_factors=("base", "known_K"),
             learned: bool = False) -> dict:
    """Diagnose the first ``cells`` seeds of every family of results ``r`` (in place; also returned): the oracle
    refinement per factor setting (and the learner on the other settings when ``learned``), and the CRB
    prediction per ``crb_factors``."""
    for fam in r["config"]["families"]:
        for seed in range(cells):
            if not any(x["family"] == fam and x["seed"] == seed for x in r["rows"]):
                continue
            diag = diagnose_cell(fam, seed, factors, learned) if factors else None
            merge_diagnosis(r, fam, seed, diag, crb_cell(fam, seed, crb_factors) if crb_factors else None)
            log.info("diagnosed %s seed %d", fam, seed)
    return r


FACTOR_LABELS = {"base": "the comparison's data (50 samples, 0.4 px, K prior 3 %/2 % around the nominal K)",
                 "samples_200": "200 samples", "noise_0.1": "0.1 px noise", "known_K": "known intrinsics",
                 "no_K_prior": "no intrinsics prior", "all_three": "200 samples, 0.1 px, known intrinsics",
                 "camera_info": "camera_info prior (K off by 0.3 % / 0.5 px, prior 0.3 % / 0.3 %)",
                 "camera_info_200": "camera_info prior, 200 samples",
                 "camera_info_0.1": "camera_info prior, K off by 0.1 % / 0.5 px, prior 0.1 % / 0.3 %"}


def diagnosis_section(r: dict) -> str:
    """The "information limit or learner?" section from ``r["diagnosis_summary"]`` ("" when absent)."""
    ds = r.get("diagnosis_summary")
    if not ds:
        return ""
    L = ["## Is the miss the data's or the learner's?", "",
         "Oracle refinement: the learner's final full stage (stage c: LM over the DH table, markers, intrinsics and "
         "cameras with the same Huber kernel, intrinsics prior and square-marker prior) started from the true "
         "model on the same training data, exported with the same marker edge: the maximum-likelihood (MAP) fit "
         "the learner aims at. CRB: the Gauss-Newton covariance sigma^2 (J^T J + W)^+ at the truth propagated by "
         "central differences through the export (noise part: predicted median |error| 0.674 sigma for the "
         "distance, RMS for the rotation and per corner), and the priors' bias (the intrinsics prior is centred "
         "on the nominal intrinsics, ~2 % off, or on the camera_info's), linearised. Medians over the cells "
         "diagnosed (`diagnose_cell`, "
         "`crb_cell` in `durablevs.experiments.handeye_eval`; `dvs handeye-eval --diagnose N`).", "",
         "| data | cells | cam-cam distance (mm) oracle / ours | rotation (deg) oracle / ours | "
         "marker corners (mm) oracle / ours | CRB noise / bias: distance (mm), rotation (deg), corners (mm) |",
         "| --- | --- | --- | --- | --- | --- |"]
    for name, s in ds.items():
        o, u, c = s.get("oracle", {}), s.get("ours", {}), s.get("crb")
        cells = o.get("cells", c["cells"] if c else 0)
        cells = f"{cells} (ours {u['cells']})" if u and u.get("cells") != cells else cells
        cols = [f"{_f(o.get(k), '.3f' if 'deg' in k else '.2f')} / {_f(u.get(k), '.3f' if 'deg' in k else '.2f')}"
                for k in DIAG_KEYS]
        crb = ("n/a" if not c else
               f"{_f(c['cam_cam_distance_mm_noise'])} / {_f(c['cam_cam_distance_mm_bias'])}, "
               f"{_f(c['cam_cam_rotation_deg_noise'], '.3f')} / {_f(c['cam_cam_rotation_deg_bias'], '.3f')}, "
               f"{_f(c['marker_cam_mm_noise'])} / {_f(c['marker_cam_mm_bias'])} ({c['cells']} cells)")
        L.append(f"| {FACTOR_LABELS.get(name, name)} | {cells} | " + " | ".join(cols) + f" | {crb} |")
    b = ds.get("base", {})
    for name, x in ds.items():
        if "ours_at_oracle" in x:
            a = x["ours_at_oracle"]
            L += ["", f"Ours within 5 % of the oracle refinement ({FACTOR_LABELS.get(name, name)}): distance "
                  f"{a['cam_cam_distance_mm']}/{x['pairs']}, rotation {a['cam_cam_rotation_deg']}/{x['pairs']}, "
                  f"corners {a['marker_cam_mm']}/{x['pairs']} cells."]
    if "ours_at_oracle" in b:
        L += ["", conclusion(ds)]
    if "camera_info" in ds:
        L += ["", camera_info_conclusion(ds)]
    return "\n".join(L + [""])


def camera_info_conclusion(ds: dict) -> str:
    """What limits ours with a camera_info prior, in words, from ``diagnosis_summary`` (medians)."""
    def txt(name: str, who: str = "oracle") -> str:
        o = ds.get(name, {}).get(who, {})
        return (f"{_f(o.get('cam_cam_distance_mm'))} mm / {_f(o.get('cam_cam_rotation_deg'), '.3f')} deg / "
                f"{_f(o.get('marker_cam_mm'))} mm")

    ci, ci1 = ds["camera_info"], ds.get("camera_info_0.1", {})
    cr, cr1 = ci.get("crb", {}), ci1.get("crb", {})
    return ("With a camera_info prior the learner is again at the optimum of its cost (ours within 5 % of the "
            f"oracle refinement on {ci.get('ours_at_oracle', {}).get('cam_cam_distance_mm', 'n/a')} of "
            f"{ci.get('pairs', 'n/a')} cells diagnosed). What limits it is the camera_info's own error: its focal "
            "lengths (0.3 %) pass into the camera distances through the focal-distance trade, and its principal "
            "point (0.5 px) turns the camera by about 0.5 / f rad, which moves the corners sideways by that times "
            "their depth: biases that more samples do not remove (CRB: noise "
            f"{_f(cr.get('cam_cam_distance_mm_noise'))} mm, bias "
            f"{_f(cr.get('cam_cam_distance_mm_bias'))} mm for the camera-camera distance; corners noise "
            f"{_f(cr.get('marker_cam_mm_noise'))} mm, bias {_f(cr.get('marker_cam_mm_bias'))} mm). Oracle medians, "
            f"distance / rotation / corners: camera_info prior {txt('camera_info')}; with 200 samples "
            f"{txt('camera_info_200')} (ours {txt('camera_info_200', 'ours')}); with a 0.1 % calibration "
            f"{txt('camera_info_0.1')} (ours {txt('camera_info_0.1', 'ours')}; CRB bias of the distance "
            f"{_f(cr1.get('cam_cam_distance_mm_bias'))} mm, of the corners {_f(cr1.get('marker_cam_mm_bias'))} mm); "
            f"known intrinsics {txt('known_K')}; 200 samples, 0.1 px and known intrinsics {txt('all_three')}. So a "
            "checkerboard calibration brings the rotation to its goal, and the distance and corners to about 3 "
            "mm; the 2 mm and 1 mm goals need intrinsics better than a 0.1 % / 0.5 px calibration together with "
            "more samples or less noise.")


def conclusion(ds: dict) -> str:
    """The diagnosis in words, its numbers from ``diagnosis_summary`` (medians of the oracle refinement)."""
    b, o = ds["base"], lambda name: ds.get(name, {}).get("oracle", {})  # noqa: E731
    cr = b.get("crb", {})
    txt = lambda name: (f"{_f(o(name).get('cam_cam_distance_mm'))} mm / "  # noqa: E731
                        f"{_f(o(name).get('cam_cam_rotation_deg'), '.3f')} deg / {_f(o(name).get('marker_cam_mm'))} mm")
    return ("So the learner is at the maximum-likelihood optimum of its own cost (our errors equal the oracle "
            f"refinement's on {b['ours_at_oracle']['cam_cam_distance_mm']} of {b['pairs']} cells), and the miss is "
            "the data's: from 4 cm markers at 0.6-3 m the focal length trades with the camera distance at almost no "
            "pixel cost, and a focal error is a scale error of every camera. With the nominal intrinsics (~2 % off) "
            f"that trade is set by noise (CRB median {_f(cr.get('cam_cam_distance_mm_noise'))} mm) and by the "
            "intrinsics prior pulling towards the nominal values (its linearised bias, median "
            f"{_f(cr.get('cam_cam_distance_mm_bias'))} mm; it does not shrink with the noise). Oracle medians, "
            f"distance / rotation / corners: base {txt('base')}; 0.1 px noise {txt('noise_0.1')} (the distance "
            f"barely better: the bias stays); 200 samples {txt('samples_200')}; no intrinsics prior "
            f"{txt('no_K_prior')}; known "
            f"intrinsics {txt('known_K')}; 200 samples, 0.1 px and known intrinsics {txt('all_three')}. The goals "
            "(2 mm, 0.1 deg, 1 mm) are out of reach for these cells with nominal intrinsics; a user needs "
            "calibrated intrinsics (e.g. a checkerboard calibration: the known-intrinsics row, at the distance and "
            "rotation goals at 50 samples) and more samples or less noise on top for the corners' 1 mm and for "
            "margin (the noise part scales with sigma / sqrt(samples)).")


def _scalar(r: dict, key: str) -> float:
    """r[key] as one number (a list: its largest); NaN when absent or None (a results file's null)."""
    v = r.get(key)
    if isinstance(v, list):
        v = [x for x in v if x is not None]
        v = max(v) if v else None
    return float("nan") if v is None else float(v)


KEYS = ("cam_cam_distance_mm", "cam_cam_rotation_deg", "axis_distance_mm", "axis_angle_deg", "marker_cam_mm")


def summarize(rows: list[dict]) -> list[dict]:
    """Per family (and "all"): median of every quantity for each method, and the cells where ours <= OpenCV's."""
    out = []
    groups = sorted({r["family"] for r in rows}, key=lambda f: FAMILIES.index(f) if f in FAMILIES else 99)
    for fam in groups + ["all"]:
        rs = [r for r in rows if fam in ("all", r["family"])]
        s: dict = {"family": fam, "cells": len(rs), "failed": sum("ours" not in r for r in rs)}
        for meth in OURS + OPENCV + ("ours_oracle_scale", "ours_camera_info_oracle_scale"):
            s[meth] = {}
            for key in KEYS:
                vals = [_scalar(r[meth], key) for r in rs if meth in r and key in r[meth]]
                s[meth][key] = statistics.median(vals) if vals else float("nan")
        s["variant_cells"] = {v: sum(v in r and "error" not in r[v] for r in rs) for v in OURS}
        s["failed_variants"] = {v: sum(v in r and "error" in r[v] for r in rs) for v in OURS}
        # "better_than_M": cells where ours (nominal K) <= OpenCV run M; "better": the same per variant of ours
        s["better"] = {v: {meth: {key: sum(1 for r in rs if v in r and key in r[v] and (
            key not in r.get(meth, {}) or _scalar(r[v], key) <= _scalar(r[meth], key))) for key in KEYS}
            for meth in OPENCV} for v in OURS}
        for meth in OPENCV:
            s[f"better_than_{meth}"] = s["better"]["ours"][meth]
        out.append(s)
    return out


def checks(summary: list[dict]) -> list[dict]:
    """The issue's "Must show" per variant of ours (OURS) and family: medians within GOALS, ours <= OpenCV on
    >= 18 of 20 cells against both runs of CHECK_AGAINST (nominal and true intrinsics); "better_camera_info" (ours
    <= OpenCV given the camera_info's intrinsics, where measured) is reported, not checked."""
    out = []
    for v in OURS:
        for s in summary:
            if s["family"] == "all" or v not in s or not s.get("variant_cells", {}).get(v, 1):
                continue
            need = int(np.ceil(BETTER_CELLS / 20 * s["cells"]))
            bt = s.get("better", {}).get(v) or {m: s[f"better_than_{m}"] for m in CHECK_AGAINST}
            for key, goal in GOALS.items():
                med = s[v][key]
                b1, b2 = bt["opencv_nominal"][key], bt["opencv_true"][key]
                out.append({"variant": v, "family": s["family"], "quantity": key, "median": med, "goal": goal,
                            "better_nominal": b1, "better_true": b2,
                            "better_camera_info": bt.get("opencv_camera_info", {}).get(key),
                            "cells": s["cells"], "need": need,
                            "passed": bool(med <= goal and b1 >= need and b2 >= need)})
    return out


def handeye_eval(families=FAMILIES, cells: int = 20, samples: int = 50, command: str = "") -> dict:
    """Every cell (``run_cell``) of ``families`` x seeds 0..cells-1: rows, summary (``summarize``) and checks."""
    rows = []
    t0 = time.perf_counter()
    for fam in families:
        for seed in range(cells):
            rows.append(run_cell(fam, seed, samples))
            r = rows[-1]
            log.info("handeye %s seed %d: ours cam-cam %.2f mm / %.3f deg, markers %.2f mm; with camera_info "
                     "%.2f mm / %.3f deg / %.2f mm; OpenCV %.2f mm",
                     fam, seed, r.get("ours", {}).get("cam_cam_distance_mm", float("nan")),
                     r.get("ours", {}).get("cam_cam_rotation_deg", float("nan")),
                     r.get("ours", {}).get("marker_cam_mm", float("nan")),
                     r.get("ours_camera_info", {}).get("cam_cam_distance_mm", float("nan")),
                     r.get("ours_camera_info", {}).get("cam_cam_rotation_deg", float("nan")),
                     r.get("ours_camera_info", {}).get("marker_cam_mm", float("nan")),
                     r.get("opencv_nominal", {}).get("cam_cam_distance_mm", float("nan")))
    summary = summarize(rows)
    out = {"config": {"command": command, "families": list(families), "cells": cells, "samples": samples,
                      "marker_size_m": MARKER, "noise_px": NOISE, "cameras": 2, "test_joints": TEST,
                      "opencv_method": "CALIB_ROBOT_WORLD_HAND_EYE_SHAH", "pnp": "SOLVEPNP_IPPE_SQUARE",
                      "camera_info": camera_info_config()},
           "rows": rows, "summary": summary, "checks": checks(summary),
           "seconds": time.perf_counter() - t0, "machine": machine_info()}
    return to_jsonable(out)


def _f(x, fmt=".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(float(x), fmt)


LABELS = {"cam_cam_distance_mm": "camera-camera distance (mm)", "cam_cam_rotation_deg": "camera-camera rotation (deg)",
          "axis_distance_mm": "camera distance from joint 1's axis (mm, worse camera)",
          "axis_angle_deg": "optical axis angle to joint 1's axis (deg, worse camera)",
          "marker_cam_mm": "marker corners in camera frames, held-out joints (mm)"}


def scale_note(rows: list[dict]) -> str:
    """A paragraph on where our metric error comes from: the scale's error against the learned focal lengths'."""
    rs = [r for r in rows if "scale_error_rel" in r and "focal_error_rel" in r]
    if not rs:
        return ""
    sc = np.array([r["scale_error_rel"] for r in rs])
    fo = np.array([r["focal_error_rel"][0] for r in rs])
    nom = np.array([abs(r["nominal_focal_error_rel"][0]) for r in rs])
    corr = float(np.corrcoef(sc, fo)[0, 1]) if len(rs) > 2 else float("nan")
    return (f"Where our error comes from: the metric scale's relative error (camera 0's distance from the base) has "
            f"median {np.median(np.abs(sc)) * 100:.2f} % (absolute value) over {len(rs)} cells; camera 0's learned "
            f"focal length's relative error median {np.median(np.abs(fo)) * 100:.2f} % (the nominal one's: "
            f"{np.median(nom) * 100:.2f} %); correlation between the signed scale and focal errors "
            f"{_f(corr, '.2f')}. From images a camera's distance trades with its focal "
            "length, so a focal error is a scale error of every camera distance (OpenCV's translations take their "
            "metres from the datasheet kinematics instead, but its per-sample PnP of a 4 cm marker at 1-3 m is "
            "good to a few degrees only).")


VARIANT_LABELS = {"ours": "ours, nominal K (no user data)",
                  "ours_camera_info": "ours + camera_info prior (a checkerboard calibration)"}
SHORT = {"ours": "ours", "ours_camera_info": "ours + camera_info"}
OPENCV_LABELS = {"opencv_nominal": "OpenCV nominal K", "opencv_true": "OpenCV true K",
                 "opencv_camera_info": "OpenCV camera_info K"}


def _variants(r: dict) -> list[str]:
    """The variants of ours with results in ``r`` (rows with that key)."""
    return [v for v in OURS if any(v in x for x in r.get("rows", []))] or ["ours"]


def _n(s: dict, v: str) -> int:
    """The cells of summary ``s`` that variant ``v`` was measured on (without error)."""
    return s.get("variant_cells", {}).get(v, s["cells"] - s.get("failed", 0))


def section(r: dict) -> str:
    """docs/export.md's comparison section from ``docs/handeye.json``: medians per method, the cells where each
    variant of ours is at least as good as each OpenCV run, the issue's goals per variant (misses in bold)."""
    cfg = r["config"]
    vs = _variants(r)
    ci = cfg.get("camera_info", camera_info_config())
    L = ["## Comparison with OpenCV hand-eye calibration", "",
         f"`dvs handeye-eval --out docs/handeye.json --md docs/export.md` ({cfg['cells']} zoo cells per family, "
         f"{cfg['cameras']} cameras, 3 markers of {cfg['marker_size_m'] * 100:g} cm, {cfg['samples']} samples with "
         f"{cfg['noise_px']} px noise; {cfg['test_joints']} held-out joints). OpenCV: "
         "`calibrateRobotWorldHandEye` (Shah) with the datasheet (true) kinematics and a per-sample "
         "`solvePnP` (IPPE_SQUARE) of each marker, once with the nominal intrinsics (~2 % off) and once with the "
         "true ones. Ours: `dvs learn` then `dvs export --marker-size 0.04`, from the images and joints alone "
         "(nominal intrinsics as the prior centre, 3 % / 2 %)"
         + ("" if "ours_camera_info" not in vs else
            f", and with what a ROS user has from a checkerboard calibration: `dvs learn --camera-info "
            f"camera_0.yaml,camera_1.yaml` with the camera_info's intrinsics as the prior centre and sigmas "
            f"{ci['prior_sigma_focal_rel'] * 100:g} % (focal) / {ci['prior_sigma_centre_rel_image'] * 100:g} % of "
            f"the image (principal point), the camera_info made from the true intrinsics with each camera's "
            f"focal lengths off by N(0, {ci['focal_error_rel_sigma'] * 100:g} %) and its principal point by "
            f"N(0, {ci['centre_error_px_sigma']:g} px) per coordinate (seeded; `dvs handeye-eval --add-camera-info`)")
         + ("" if "ours_camera_info" not in vs else "; OpenCV is also given the same camera_info's intrinsics")
         + ". Medians over cells; `k/N` = cells where that variant of ours is at least as good as that OpenCV "
         "run.", ""]
    cvs = [m for m in OPENCV if any(m in x for x in r.get("rows", []))] or list(CHECK_AGAINST)
    L += ["| family | quantity | " + " | ".join(VARIANT_LABELS[v] for v in vs) + " | "
          + " | ".join(OPENCV_LABELS[m] for m in cvs) + " |", "|" + " --- |" * (2 + len(vs) + len(cvs))]
    for s in r["summary"]:
        for key in KEYS:
            fmt = ".3f" if "deg" in key else ".2f"
            cols = [_f(s.get(v, {}).get(key), fmt) for v in vs] + [_f(s.get(m, {}).get(key), fmt) for m in cvs]
            L.append(f"| {s['family']} | {LABELS[key]} | " + " | ".join(cols) + " |")
    pairs = [(v, m) for v in vs for m in cvs]
    L += ["", "Cells where each variant of ours is at least as good as each OpenCV run:", "",
          "| family | quantity | " + " | ".join(f"{SHORT[v]} <= {OPENCV_LABELS[m]}" for v, m in pairs) + " |",
          "|" + " --- |" * (2 + len(pairs))]
    for s in r["summary"]:
        better = s.get("better", {})
        for key in KEYS:
            cols = []
            for v, m in pairs:
                bt = better.get(v) or {c: s[f"better_than_{c}"] for c in CHECK_AGAINST}
                cols.append(f"{bt[m][key]}/{_n(s, v)}" if m in bt else "n/a")
            L.append(f"| {s['family']} | {LABELS[key]} | " + " | ".join(cols) + " |")
    L += ["", "Issue 17's goals (per family): median camera-camera distance error <= 2 mm, rotation <= 0.1 deg, "
          "marker corners <= 1 mm, each at least as good as OpenCV on >= 18 of 20 cells, for both OpenCV runs."]
    for v in vs:
        cs = [c for c in r["checks"] if c.get("variant", "ours") == v]
        third = any(c.get("better_camera_info") is not None for c in cs)
        L += ["", f"Goals for {VARIANT_LABELS[v]}: {sum(c['passed'] for c in cs)} of {len(cs)} met.", "",
              "| family | quantity | median | goal | <= OpenCV nominal K | <= OpenCV true K | "
              + ("<= OpenCV camera_info K (not a goal) | " if third else "") + "passed |",
              "|" + " --- |" * (7 + third)]
        for c in cs:
            fmt = ".3f" if "deg" in c["quantity"] else ".2f"
            med = _f(c["median"], fmt)
            med = med if c["median"] is not None and c["median"] <= c["goal"] else f"**{med}**"
            b = [f"{c[k]}/{c['cells']}" if c[k] >= c["need"] else f"**{c[k]}/{c['cells']}**"
                 for k in ("better_nominal", "better_true")]
            if third:
                b.append(f"{c.get('better_camera_info')}/{c['cells']}")
            L.append(f"| {c['family']} | {c['quantity']} | {med} | {c['goal']:g} | " + " | ".join(b)
                     + f" | {'yes' if c['passed'] else '**no**'} |")
    L += ["", scale_note(r.get("rows", []))]
    cin = camera_info_note(r)
    if cin:
        oc = allsum_of(r).get("ours_camera_info_oracle_scale", {})
        if oc and oc.get("cam_cam_distance_mm") is not None:
            cin += (" The same models with the scale that makes camera 0's distance exact (the most a better "
                    "metric scale, e.g. from the datasheet's link lengths, could give; a diagnosis): camera-camera "
                    f"distance {_f(oc['cam_cam_distance_mm'])} mm, marker corners {_f(oc['marker_cam_mm'])} mm.")
        L += ["", cin]
    allsum = [s for s in r["summary"] if s["family"] == "all"]
    if allsum and "ours_oracle_scale" in allsum[0]:
        o = allsum[0]["ours_oracle_scale"]
        L += ["", "The same learned models (nominal K) with the scale that makes camera 0's distance exact (a "
              "diagnosis, not a method: it needs the truth), all cells: camera-camera distance "
              f"{_f(o['cam_cam_distance_mm'])} mm, rotation {_f(o['cam_cam_rotation_deg'], '.3f')} deg (unchanged: "
              f"rotations do not depend on the scale), marker corners {_f(o['marker_cam_mm'])} mm (medians). So the "
              "scale is not what keeps the marker corners far from 1 mm: a camera turned by a small angle with its "
              "principal point moved to match predicts the same pixels, and that turn moves the points in the "
              "camera frame sideways by the angle times their depth (1-3 m here), as the camera-camera rotation "
              "error shows."]
    diag = diagnosis_section(r)
    if diag:
        L += ["", diag]
    failed = sum(s["failed"] for s in r["summary"] if s["family"] == "all")
    fv = next((s.get("failed_variants", {}) for s in r["summary"] if s["family"] == "all"), {})
    wall = f"Wall time {r['seconds'] / 60:.1f} min"
    if cfg.get("variant_seconds"):
        wall += f" (the camera_info variant's runs, added later, together: {cfg['variant_seconds'] / 60:.1f} min)"
    L += ["", f"Cells where learning failed: {failed}"
          + "".join(f"; {VARIANT_LABELS[v]}: {fv[v]}" for v in vs if v != "ours" and v in fv)
          + f". {wall} on a CPU shared with other jobs (not a timing figure).", ""]
    return "\n".join(L)


def allsum_of(r: dict) -> dict:
    """The "all" row of ``r["summary"]`` ({} when absent)."""
    return next((s for s in r.get("summary", []) if s["family"] == "all"), {})


def camera_info_note(r: dict) -> str:
    """A paragraph on the camera_info variant: the focal errors it was given and kept, against its scale."""
    rs = [x for x in r.get("rows", []) if "focal_error_rel" in x.get("ours_camera_info", {})]
    if not rs:
        return ""
    given = np.abs([x["camera_info_focal_error_rel"] for x in rs]).ravel()
    kept = np.abs([x["ours_camera_info"]["focal_error_rel"] for x in rs]).ravel()
    cc = np.array([x["ours_camera_info"]["cam_cam_distance_mm"] for x in rs])
    ad = np.array([_scalar(x["ours_camera_info"], "axis_distance_mm") for x in rs])
    return (f"With the camera_info prior ({len(rs)} cells): the camera_info's focal lengths are off by median "
            f"{np.median(given) * 100:.2f} % (absolute), the learned ones by {np.median(kept) * 100:.2f} %; a "
            f"camera's distance follows its focal length (the trade above), so at 1-3 m that is a few mm: camera "
            f"distance from joint 1's axis median {_f(float(np.median(ad)))} mm (worse camera), camera-camera "
            f"distance {_f(float(np.median(cc)))} mm.")


PREAMBLE = """# Exporting a metric calibration

`dvs export MODEL.json --marker-size METRES --out DIR [--base-height M] [--flange-from URDF]` turns a learned
model into files a ROS user loads: `camera_<k>.yaml` (camera_info), `extrinsics.yaml`, `robot.urdf`,
`markers.yaml` and `handeye_camera_<k>.yaml` (easy_handeye style). The frames, the scale and what images cannot
fix are described in `durablevs.io.export` and in the README ("Exporting a calibration for ROS").

Checks (tests/io/test_export.py): the URDF loaded by pinocchio and by our URDF reader reproduces the model's
flange pose and every marker corner within 1e-9 (model units times scale) at 100 random joints; PyBullet's pip
build is float32 inside (it returns float32 link positions), so there the agreement is float32's (about 1e-7 m
per metre of reach), checked at the same 100 joints. With a datasheet URDF (`--flange-from`) and
`--base-height`, the export equals the datasheet chain within 1e-9 m.

"""


def write_markdown(r: dict, path: str) -> None:
    text = PREAMBLE + section(r)
    atomic_write(path, lambda f: f.write(text), "w", ".md")


def save(r: dict, path: str) -> None:
    write_json_atomic(path, r)
