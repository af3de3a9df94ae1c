"""Structural updates: a camera added to the cell, features added to the end-effector.

Index letters: T samples, n joints, m features, c cameras. The proposals here are the closed-form starts; the
learner refines them (``CameraMoved`` / ``FeaturesMoved`` fits) and adopts them when they explain the pixels.

* A new camera k joins by PnP (OpenCV) of its pixels against the model's 3-D feature positions at the samples'
  joints, with nominal intrinsics; without them, by a DLT (``durablevs.vision.camera_dlt.dlt_camera``).
* A new feature is triangulated from the two of its views, in the model's cameras at the model's end-effector
  poses, with the widest angle between the rays (``durablevs.vision.moving_views.triangulate_body_point``).

In a mounted model (``core.mounts``) an added camera is fixed in the world and added features ride on the end
effector; they are located against / triangulated in the model's fixed cameras.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from durablevs.core.model import Params, fk, structure
from durablevs.online.detector import SampleBuffer
from durablevs.online.hypotheses import mounts
from durablevs.vision.camera_dlt import dlt_camera
from durablevs.vision.moving_views import triangulate_body_point
from durablevs.vision.pnp import pnp


def world_points(P: Params, q: np.ndarray) -> np.ndarray:
    """q (T, n) -> the model's feature positions in the world, (T, m, 3) (world features where they are)."""
    with torch.no_grad():
        X = structure(fk(torch.as_tensor(q), P.T_world_base, P.dh, P.joint_types), P.p_ee).numpy()
    world = mounts(P)[1]
    return np.where(world[None, :, None], P.p_ee.numpy()[None], X) if world.any() else X


def _extended(P: Params, **kw) -> Params:
    """P with new rows (kw: the extended arrays); an added camera is fixed in the world (``W``) and added features
    ride on the end effector (``E``), so the mount strings grow by default letters."""
    cm, fm = P.camera_mount, P.feature_mount  # type: ignore[attr-defined]
    if cm is not None and "K" in kw:
        cm = cm + "W" * (kw["K"].shape[0] - len(cm))
    if fm is not None and "p_ee" in kw:
        fm = fm + "E" * (kw["p_ee"].shape[0] - len(fm))
    return dataclasses.replace(P, camera_mount=cm, feature_mount=fm, **kw)


@dataclass
class Proposal:
    """A closed-form structural start: the model P extended by the new camera or features, the samples it came
    from (q (T, n), px (T, c, m, 2) at the extended size), and for a camera its intrinsics prior
    (((4,) nominal K, (4,) weights) or None), the method (PnP | DLT) and the number of 3-D/2-D points used."""

    P: Params
    entries: list
    q: np.ndarray
    px: np.ndarray
    K_prior: tuple | None = None
    method: str = ""
    points: int = 0


def propose_camera(P: Params, entries: list, k: int, K_nominal: np.ndarray | None,
                   new_image_size: np.ndarray | None) -> Proposal | None:
    """Camera k (= the model's c) from the buffered samples that have it: PnP with the nominal intrinsics
    K_nominal (4,) (needs 8 observations), else a DLT (needs 12 in two samples). new_image_size (c', 2): the
    image sizes of the added cameras, for the intrinsics prior (default 2 (cx, cy) + 1). None: not yet."""
    m = P.p_ee.shape[0]
    entries = [e for e in entries if e.px.shape[0] > k]
    q, px = SampleBuffer.stack(entries, k + 1, m)
    obs = np.isfinite(px[:, k]).all(-1)
    if obs.sum() < 8:
        return None
    X = world_points(P, q)[obs]
    uv = px[:, k][obs]
    if K_nominal is not None:
        T_ck = pnp(X, uv, K_nominal)
        K_init = K_nominal.copy()
        size = (new_image_size[k] if new_image_size is not None and k < len(new_image_size)
                else 2 * K_nominal[2:] + 1)
        K_prior = (K_nominal, np.concatenate([1.0 / (0.03 * K_nominal[:2]), 1.0 / (0.02 * size)]))
    else:
        if obs.sum() < 12 or obs.any(-1).sum() < 2:
            return None
        got = dlt_camera(X, uv)
        if got is None:
            return None
        K_init, T_ck = got
        K_prior = None
    if T_ck is None:
        return None
    dist = None if P.dist is None else torch.cat([P.dist, torch.zeros(1, 8, dtype=P.dist.dtype)])
    models = None if P.dist_models is None else list(P.dist_models) + ["none"]
    P_ext = _extended(P, K=torch.cat([P.K, torch.as_tensor(K_init)[None]]),
                      T_cam_world=torch.cat([P.T_cam_world, torch.as_tensor(T_ck)[None]]), dist=dist,
                      dist_models=models)
    return Proposal(P_ext, entries, q, px, K_prior, "PnP" if K_nominal is not None else "DLT", int(obs.sum()))


def propose_features(P: Params, entries: list, m_new: int) -> Proposal | None:
    """Features m..m_new-1 from the buffered samples that have them, each triangulated in the end-effector frame;
    None while one of them has fewer than two usable views."""
    c, m = P.K.shape[0], P.p_ee.shape[0]
    entries = [e for e in entries if e.px.shape[1] > m]
    q, px = SampleBuffer.stack(entries, c, m_new)
    with torch.no_grad():
        T_world_ee = fk(torch.as_tensor(q), P.T_world_base, P.dh, P.joint_types).numpy()
    fixed = ~mounts(P)[0]  # triangulated in the fixed cameras (a hand camera sees an ee feature at one pixel)
    Tc = P.T_cam_world.numpy()[fixed]
    K = P.K.numpy()[fixed]
    new = []
    for j in range(m, m_new):
        X = triangulate_body_point(px[:, fixed, j], T_world_ee, Tc, K)
        if X is None:
            return None
        new.append(X)
    P_ext = _extended(P, p_ee=torch.cat([P.p_ee, torch.as_tensor(np.array(new))]))
    return Proposal(P_ext, entries, q, px)
