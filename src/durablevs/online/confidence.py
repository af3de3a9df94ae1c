"""Is a re-learned module determined by its samples? The predicted pixel uncertainty of its predictions.

Index letters: T samples (fit), Q configurations (prediction), n joints, m features, c cameras, p the module's
parameters (a camera: 4 intrinsics + 6 pose, or 6 with the intrinsics held; features: 3 each).

The module's Gauss-Newton covariance (``durablevs.core.covariance``) from the pixel residuals of the samples
it was fitted on, everything else held as data (the same conditioning as the fit; the gauge is fixed because
the rest of the model is), with the intrinsics prior of a new camera as information; then the pixel standard
deviation of the module's predictions at the configurations the model is used at (the buffer's joints and
training-like draws from the model's joint support, or perturbations of the buffered joints). A module is
*confident* when that std (RMS over the predictions) is at most ``CONFIDENT_STD`` x the pixel noise sigma:
one view of a new camera with free intrinsics leaves focal length and distance traded against each other, and
its std at other configurations is many times the noise.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch.func import jacfwd

from durablevs.core.covariance import dist_free_mask, normal_matrix, parameter_covariance, prediction_std
from durablevs.core.geometry import se3_exp
from durablevs.core.jacobians import stage_a_jacobians
from durablevs.core.model import Params, cameras, fk, structure
from durablevs.core.support import JointSupport
from durablevs.online.events import ChangeEvent
from durablevs.online.hypotheses import CameraMoved, FeaturesMoved, Hypothesis, mounted_cameras, mounts

log = logging.getLogger("durablevs.online.learner")

CONFIDENT_STD = 1.0  # a module is determined when its predictions' pixel std is at most this x sigma
PERTURB_RAD = 0.3  # without a joint support: predictions checked this far (per joint) from the buffered joints


def module_columns(P: Params, q: np.ndarray, obs: np.ndarray, camera: int | None, with_K: bool,
                   features, with_dist: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The pixel-residual Jacobian of one module at joints q (T, n), observed mask obs (T, c, m):
    -> J (T, c*m*2, p) (camera k: [K_k (4, if with_K), T_cam_world_k (6), the coefficients of its lens model
    (if with_dist and the camera has one, ``core.covariance.dist_free_mask``)]; features: their p_ee (3 each)),
    depth (T, c, m) camera-frame z. Distorted cameras project through their distortion (``P.dist``)."""
    dist = getattr(P, "dist", None)
    hand, world = mounts(P)
    if hand.any() or world.any():
        return _mounted_columns(P, q, obs, camera, with_K, features, hand, world)
    with torch.no_grad():
        T_ee = fk(torch.as_tensor(np.asarray(q, dtype=np.float64)), P.T_world_base, P.dh, P.joint_types)
        J, _ = stage_a_jacobians(T_ee, P.p_ee, P.K, P.T_cam_world, torch.as_tensor(obs.astype(np.float64)), dist)
        _, _, depth = cameras(structure(T_ee, P.p_ee), P.K, P.T_cam_world, dist)
    if camera is not None:
        cols = [J["K"][:, :, camera]] if with_K else []
        cols.append(J["T_cam_world"][:, :, camera])
        if with_dist and dist is not None:
            free = torch.as_tensor(dist_free_mask(P)[camera])
            cols.append(J["dist"][:, :, camera][..., free])
        Jm = torch.cat(cols, -1)
    else:
        Jm = J["p_ee"][:, :, list(features)].flatten(-2)
    return Jm.numpy(), depth.numpy()


def _mounted_columns(P: Params, q: np.ndarray, obs: np.ndarray, camera: int | None, with_K: bool, features,
                     hand: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``module_columns`` of a mounted model, by forward-mode autodiff through ``hypotheses.mounted_cameras``
    (the analytic stage-a blocks assume fixed cameras and end-effector features). The camera's pose columns
    are a left perturbation of its row of T_cam_world (T_cam_ee for a hand camera); the covariance of the
    predictions does not depend on that choice. The lens is held (as ``module_columns`` without with_dist)."""
    dist = P.dist
    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    w = torch.as_tensor(obs.astype(np.float64))[..., None]  # (T, c, m, 1)
    with torch.no_grad():
        T_ee = fk(qt, P.T_world_base, P.dh, P.joint_types)
    if camera is not None:
        nK = 4 if with_K else 0

        def f(d):
            K = P.K.clone()
            if with_K:
                K = torch.cat([K[:camera], (K[camera] + d[:4])[None], K[camera + 1:]])
            Tk = se3_exp(d[nK:nK + 6]) @ P.T_cam_world[camera]
            Tc = torch.cat([P.T_cam_world[:camera], Tk[None], P.T_cam_world[camera + 1:]])
            return mounted_cameras(T_ee, P.p_ee, K, Tc, dist, hand, world)[0] * w

        p = nK + 6
    else:
        idx = torch.as_tensor(list(features))

        def f(d):
            p_ee = P.p_ee.index_add(0, idx, d.reshape(-1, 3))
            return mounted_cameras(T_ee, p_ee, P.K, P.T_cam_world, dist, hand, world)[0] * w

        p = 3 * len(idx)
    J = jacfwd(f)(torch.zeros(p, dtype=torch.float64))  # (T, c, m, 2, p)
    with torch.no_grad():
        depth = mounted_cameras(T_ee, P.p_ee, P.K, P.T_cam_world, dist, hand, world)[2]
    return J.reshape(J.shape[0], -1, p).numpy(), depth.numpy()


def module_pixel_std(P: Params, q_fit: np.ndarray, px_fit: np.ndarray, q_pred: np.ndarray, sigma: float, *,
                     camera: int | None = None, with_K: bool = True, K_weights=None, features=None) -> float:
    """RMS predicted pixel std (px) of camera ``camera``'s (or the features ``features``') predictions at q_pred
    (Q, n), for the module fitted on q_fit (T, n), px_fit (T, c, m, 2) (NaN = not seen) with noise sigma.
    K_weights (4,): the camera's intrinsics prior weights (px per unit), counted as information when with_K."""
    obs = np.isfinite(px_fit).all(-1)
    J_fit, _ = module_columns(P, q_fit, obs, camera, with_K, features)
    prior = None
    if camera is not None and with_K and K_weights is not None:
        prior = np.concatenate([np.asarray(K_weights, dtype=np.float64), np.zeros(6)])
    C = parameter_covariance(normal_matrix(J_fit), sigma, prior)
    c, m = P.K.shape[0], P.p_ee.shape[0]
    Q = len(q_pred)
    Jp, depth = module_columns(P, q_pred, np.ones((Q, c, m), dtype=bool), camera, with_K, features)
    Jp = Jp.reshape(Q, c, m, 2, -1)
    sel = depth > 0.0
    keep = np.zeros((c, m), dtype=bool)
    if camera is not None:
        keep[camera] = True
    else:
        keep[:, list(features)] = True
    sel &= keep[None]
    if not sel.any():
        return float("inf")
    std = prediction_std(Jp[sel], C)
    return float(np.sqrt(np.mean(std**2)))


def prediction_joints(entries: Iterable, support: JointSupport | None) -> np.ndarray:
    """(Q, n) configurations at which a new module's predictions must hold: the buffer entries' joints (the
    latest 200) and 20 training-like draws from the model's joint support; without a support (older models),
    20 draws within PERTURB_RAD of the buffered joints (a module must hold near where it is used, not only at
    the samples it was fitted on)."""
    q = [e.q for e in list(entries)[-200:]]
    rng = np.random.default_rng(0)
    if support is not None:
        q += list(support.draw(20, rng))
    elif q:
        base = np.array(q)[rng.integers(len(q), size=20)]
        q += list(base + rng.uniform(-PERTURB_RAD, PERTURB_RAD, base.shape))
    return np.array(q)


def hypothesis_std(hyp: Hypothesis, K_k: np.ndarray, std_of: Callable[..., float]) -> float:
    """The predicted pixel std of a re-learned camera or marker module (NaN for the other modules): std_of
    (camera=, with_K=, K_weights=) / std_of(features=) -> px. A camera just added counts its intrinsics as free
    under their prior (also while they are held at it); an existing camera re-fitted with intrinsics under the
    10 % prior at its current K_k (4,) (as ``CameraMoved.variables``); a moved camera by its pose only."""
    if isinstance(hyp, CameraMoved):
        free_K = hyp.with_K or hyp.added
        w = None
        if free_K and hyp.K_prior is not None:
            w = np.asarray(hyp.K_prior[1], dtype=np.float64)
        elif free_K and not hyp.added:
            K_k = np.asarray(K_k, dtype=np.float64)
            w = 1.0 / (0.1 * np.r_[K_k[:2], K_k[:2]])
        return std_of(camera=hyp.k, with_K=free_K, K_weights=w)
    if isinstance(hyp, FeaturesMoved):
        return std_of(features=list(hyp.idx))
    return float("nan")


def recheck(ev: ChangeEvent, hyp: Hypothesis, t: int, std: float, sigma: float) -> tuple[Hypothesis, bool]:
    """An update ``ev`` (its module ``hyp``) that was not confident, after a refinement at sample t, whose
    module's predicted pixel std is ``std`` now (``hypothesis_std``). Updates ``ev.pixel_std_px`` and, once
    it is at most CONFIDENT_STD x sigma, ``ev.confident`` / ``ev.confident_at``. Returns the hypothesis to
    refine from now on (a new camera whose intrinsics were held gets them freed) and whether it is determined."""
    ev.pixel_std_px = std
    if not std <= CONFIDENT_STD * sigma:
        return hyp, False
    ev.confident, ev.confident_at = True, t
    log.info(f"t={t}: the {ev.kind} module is determined now (predicted pixel std {std:.2g} px)")
    if isinstance(hyp, CameraMoved) and not hyp.with_K:
        hyp = dataclasses.replace(hyp, with_K=True)  # the same class (a hand camera stays one)
    return hyp, True
