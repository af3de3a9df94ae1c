"""The hypotheses the online learner weighs after an alarm: one class per way the cell can have changed.

Index letters: T samples, n joints, m features, c cameras, G detection groups (markers).

Each hypothesis says which parameters it frees (``variables``), how it is started (``starts``: extra starting
points besides the current model and the previous step's fit), how it is fitted (``fit``: Levenberg-Marquardt
on the samples' pixel residuals with everything else held as data, plus the hypothesis's own prior), how it is
scored (the :class:`Fit`'s ``p``, free parameters in the penalty ``ln(N) p``, and ``z``, its residuals) and
what adopting it means (``kind``, ``module``, ``cameras``, ``features``, ``invalidate``):

=====================  ====================================  =================================
hypothesis             free                                  reported as
=====================  ====================================  =================================
CameraMoved            T_cam_world[k] (6), or + K[k] (10)    ``camera-moved`` / ``camera-changed``
HandCameraMoved        T_cam_ee[k] (6), or + K[k] (10)       ``hand-camera-moved`` / ``hand-camera-changed``
DistortionChanged      dist[k] (its lens model) + K[k] (4)   ``distortion-changed`` (distorted cameras only)
FeaturesMoved          the features' p_ee (3 each)           ``features-moved``
WorldMarkerMoved       a world marker's p_world (3 each)     ``world-marker-moved``
ToolChanged            one rigid transform of all p_ee (6)   ``tool-changed``
KinematicsChanged      base pose (6) + DH table + d_n        ``kinematics-changed``
EndEffectorElsewhere   one pose offset per sample (6 T)      (a stand-in; never adopted)
=====================  ====================================  =================================

Mounted models (``core.mounts``: hand cameras ``H``, world features ``W``) keep the parameter arrays; the mount
says the frame of a row: ``T_cam_world[k]`` of a hand camera is its T_cam_ee (so ``CameraMoved`` is for fixed
cameras and ``HandCameraMoved`` for hand cameras: the same free row, another meaning and start), ``p_ee[j]`` of
a world feature is its world position (``FeaturesMoved`` for features on the end effector, ``WorldMarkerMoved``
for world markers). Every fit goes through the mount-aware projection ``mounted_cameras`` (a hand camera sees a
world feature at K T_cam_ee inv(T_world_ee) p_world), so no fit assumes fixed cameras.

Hypotheses are immutable and compare by value, so they key warm starts and the modules being refined.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.func import jacfwd

from durablevs.core import kernels
from durablevs.core.gauge import dh_free_mask
from durablevs.core.geometry import dist_mask, invert_T, se3_exp, transform_points
from durablevs.core.kernels import ModelArrays
from durablevs.core.model import Params, cameras, cameras_mounted, fk, structure
from durablevs.core.mounts import hand_cameras, motion_sign, world_features
from durablevs.core.residuals import pixel_residual, square_marker_residual
from durablevs.online.detector import SampleBuffer, detection_groups, pixel_z
from durablevs.solvers import RobustKernel, Var, levenberg_marquardt
from durablevs.vision.pnp import pnp

PARAM_NAMES = ("T_world_base", "dh", "p_ee", "K", "T_cam_world")


@dataclass
class FitSettings:
    """What every fit shares: pixel noise ``sigma``, the Huber ``robust`` kernel, the square-marker prior weight
    (None: off) and the kinematic prior's (length, angle) sigmas (see ``OnlineLearner``)."""

    sigma: float
    robust: RobustKernel
    marker_prior: float | None
    kin_prior: tuple[float, float]


@dataclass
class Fit:
    """A fitted hypothesis: the model P with the module re-fitted, ``p`` free parameters (effective for the
    kinematics), and for hypotheses that are not a model (``EndEffectorElsewhere``) their residuals z (T, c, m)."""

    P: Params
    p: float
    z: np.ndarray | None = None


@dataclass
class Samples:
    """Samples as the solvers take them: q (T, n), uv (T, c, m, 2) with NaN as 0, obs (T, c, m) as 0/1."""

    q: torch.Tensor
    uv: torch.Tensor
    obs_f: torch.Tensor
    obs: np.ndarray
    px: np.ndarray

    @classmethod
    def of(cls, q: np.ndarray, px: np.ndarray) -> Samples:
        obs = np.isfinite(px).all(-1)
        return cls(torch.as_tensor(q), torch.as_tensor(np.nan_to_num(px)), torch.as_tensor(obs.astype(np.float64)),
                   obs, px)


def mounts(P: Params) -> tuple[np.ndarray, np.ndarray]:
    """P's mounts: hand (c,) bool (cameras on the end effector), world (m,) bool (features fixed in the world)."""
    return (hand_cameras(P.camera_mount, P.K.shape[0]),  # type: ignore[attr-defined]
            world_features(P.feature_mount, P.p_ee.shape[0]))  # type: ignore[attr-defined]


def mounted_cameras(T_world_ee: torch.Tensor, p_ee: torch.Tensor, K: torch.Tensor, T_cam_world: torch.Tensor,
                    dist: torch.Tensor | None, hand: np.ndarray, world: np.ndarray):
    """The mount-aware camera stage (``core.model.cameras_mounted``) with the mounts as masks: T_world_ee
    (T, 4, 4), p_ee (m, 3) (rows of world features: p_world), K (c, 4), T_cam_world (c, 4, 4) (rows of hand
    cameras: T_cam_ee), dist (c, 8) or None, hand (c,) bool, world (m,) bool -> uv (T, c, m, 2), in_front
    (T, c, m), depth (T, c, m). A hand camera's pose in the world at a sample is T_cam_ee inv(T_world_ee)."""
    if not hand.any() and not world.any():
        return cameras(structure(T_world_ee, p_ee), K, T_cam_world, dist)
    return cameras_mounted(T_world_ee, p_ee, K, T_cam_world, dist, "".join("H" if h else "W" for h in hand),
                           "".join("W" if w else "E" for w in world))


def anchor_points(P: Params, q: np.ndarray, k: int) -> np.ndarray:
    """The model's features in the frame camera k is fixed in (the world for a fixed camera, the end effector
    for a hand camera) at joints q (T, n) -> (T, m, 3): a PnP against them gives camera k's row of T_cam_world."""
    hand, world = mounts(P)
    with torch.no_grad():
        T_ee = fk(torch.as_tensor(q), P.T_world_base, P.dh, P.joint_types)
        X = structure(T_ee, P.p_ee)
        if world.any():
            X = torch.where(torch.as_tensor(world)[:, None], P.p_ee.expand_as(X), X)
        if hand[k]:
            X = transform_points(invert_T(T_ee), X)
    return X.numpy()


def _tool_points(T_tool: torch.Tensor, p_ee: torch.Tensor, world: np.ndarray) -> torch.Tensor:
    """The end-effector features moved rigidly by T_tool (4, 4); world features stay."""
    moved = transform_points(T_tool, p_ee)
    return torch.where(torch.as_tensor(world)[:, None], p_ee, moved) if world.any() else moved


def gauge_length(P: Params) -> float:
    """The model's unit of length as the learned gauge fixes it: camera 0's distance from the world origin, or,
    when camera 0 is a hand camera, the distance from the world origin to the centroid of the world features
    (1.0 when neither is defined)."""
    hand, world = mounts(P)
    if hand[0]:
        L = float(P.p_ee[torch.as_tensor(world)].mean(0).norm()) if world.any() else 0.0
    else:
        Tc0 = P.T_cam_world[0].detach()
        L = float((Tc0[:3, :3].T @ Tc0[:3, 3]).norm())
    return L if L > 0 and np.isfinite(L) else 1.0


def _pixel_residuals(v: dict, base: dict, s: Samples):
    """Pixel residuals of the model ``base`` with the free values ``v`` substituted; ``dT`` (T, 4, 4) offsets
    the end-effector per sample, ``T_tool`` (4, 4) moves every end-effector feature rigidly."""
    a = {**base, **{kk: vv for kk, vv in v.items() if kk in base}}
    T_ee = fk(s.q, a["T_world_base"], a["dh"], base.get("joint_types"))
    if "dT" in v:
        T_ee = T_ee @ v["dT"]
    p_ee = a["p_ee"] if "T_tool" not in v else _tool_points(v["T_tool"], a["p_ee"], base["world"])
    dist = v["dist"] if "dist" in v else base.get("dist")
    uvp, front, depth = mounted_cameras(T_ee, p_ee, a["K"], a["T_cam_world"], dist, base["hand"], base["world"])
    return pixel_residual(uvp, front, depth, s.uv, s.obs_f, a["K"])


class Hypothesis:
    """One way the cell may have changed. Subclasses define ``name``, ``group`` (hypotheses of the same group
    re-learn the same module and do not compete for the margin), the event fields and ``variables``."""

    name: str = ""
    kind: str = ""
    module: str = ""

    @property
    def group(self) -> tuple:
        raise NotImplementedError

    def cameras(self) -> list:
        """Cameras the change concerns (reported in the event)."""
        return []

    def features(self, m: int) -> list:
        """Features the change concerns, of m (reported in the event)."""
        return []

    def invalidate(self, buffer: SampleBuffer, t0: int) -> None:
        """Drop what the change invalidated in the samples older than t0 (default: everything)."""
        buffer.invalidate_before(t0)

    def starts(self, P: Params, q: np.ndarray, px: np.ndarray) -> list:
        """Starting points besides the current model P and the previous fit (default: none)."""
        return []

    def variables(self, P0: Params, P: Params, s: Samples, cfg: FitSettings, anchor: Params | None):
        """-> (free Vars by parameter name, number of free parameters, prior callable(values) or None).
        P0: the starting point; P: the model whose other parameters are held as data."""
        raise NotImplementedError

    def fit(self, cfg: FitSettings, P: Params, q: np.ndarray, px: np.ndarray, start: Params | None = None,
            max_iter: int = 30, anchor: Params | None = None, effective_dof: bool = False) -> Fit:
        """Re-fit the module on samples q (T, n), px (T, c, m, 2), the rest of P held as data.

        start: a starting point (default P). anchor, effective_dof: the kinematics' prior centre and whether
        to count the parameters the samples determine (see ``KinematicsChanged``); ignored by the others."""
        s = Samples.of(q, px)
        P0 = P if start is None else start
        base: dict = dict(zip(PARAM_NAMES, P.astuple()))
        base["joint_types"] = P.joint_types
        base["dist"] = P.dist
        base["hand"], base["world"] = mounts(P)
        gl, p, prior = self.variables(P0, P, s, cfg, anchor)
        if p == 0:
            return Fit(P, 0)

        def res(v):
            return _pixel_residuals(v, base, s), (prior(v) if prior is not None else None)

        v = levenberg_marquardt(res, gl, None, robust=cfg.robust, max_iter=max_iter, ftol=1e-8).values
        return self.result(v, P, s, base, cfg, p, effective_dof=effective_dof, anchor=anchor)

    def result(self, v: dict, P: Params, s: Samples, base: dict, cfg: FitSettings, p: float,
               effective_dof: bool = False, anchor: Params | None = None) -> Fit:
        """The fitted model: P with the solver's values ``v`` substituted (base: P's tensors by name)."""
        new = {kk: v[kk].detach() for kk in PARAM_NAMES + ("dist",) if kk in v}
        return Fit(dataclasses.replace(P, **new, dist_models=self.dist_models(P)), p)

    def dist_models(self, P: Params) -> list | None:
        """The cameras' lens models after this hypothesis (default: unchanged)."""
        return P.dist_models


@dataclass(frozen=True)
class CameraHypothesis(Hypothesis):
    """A change of camera ``k`` alone (its group, the cameras it touches, and the samples it invalidates); the
    subclasses say what of the camera is free."""

    k: int
    module = "camera"

    @property
    def group(self) -> tuple:
        return ("camera", self.k)

    def cameras(self) -> list:
        return [self.k]

    def invalidate(self, buffer: SampleBuffer, t0: int) -> None:
        buffer.invalidate_before(t0, cameras=[self.k])


@dataclass(frozen=True)
class CameraMoved(CameraHypothesis):
    """Camera k moved (its pose, 6 parameters) or, ``with_K``, also changed its intrinsics (10, with a weak
    prior at the current intrinsics, 10 %). ``added``: a camera just registered; its intrinsics prior is
    ``K_prior`` = ((4,) nominal K, (4,) weights in pixels per unit). Started also from a PnP of its pixels.
    For a fixed camera (mount ``W``); a hand camera's change is :class:`HandCameraMoved`."""

    k: int
    with_K: bool = False
    added: bool = False
    K_prior: tuple | None = field(default=None, compare=False, hash=False)

    name = property(lambda self: f"camera {self.k} {'pose+intrinsics' if self.with_K else 'pose'}")
    kind = property(lambda self: "camera-changed" if self.with_K else "camera-moved")

    def starts(self, P: Params, q: np.ndarray, px: np.ndarray) -> list:
        """The model with camera k's pose from a PnP of its pixels against the model's 3-D features."""
        k = self.k
        obs = np.isfinite(px[:, k]).all(-1)
        if obs.sum() < 6:
            return []
        X = anchor_points(P, q, k)  # world points for a fixed camera, end-effector points for a hand camera
        T = pnp(X[obs], px[:, k][obs], P.K[k].numpy())
        if T is None:
            return []
        Tc = P.T_cam_world.clone()
        Tc[k] = torch.as_tensor(T)
        return [dataclasses.replace(P, T_cam_world=Tc)]

    def variables(self, P0, P, s, cfg, anchor):
        k, c = self.k, s.px.shape[1]
        fr = torch.zeros(c, 6, dtype=torch.bool)
        fr[k] = True
        gl = {"T_cam_world": Var(P0.T_cam_world.clone(), "se3_left", free=fr)}
        p, prior = 6, None
        if self.with_K:
            fK = torch.zeros(c, 4, dtype=torch.bool)
            fK[k] = True
            gl["K"] = Var(P0.K.clone(), free=fK)
            p += 4
            if self.K_prior is None:  # an existing camera: a weak prior at its current intrinsics (10 %)
                K0 = P.K[k].clone()
                wK = 1.0 / (0.1 * torch.cat([K0[:2], K0[:2]]))
            else:
                K0, wK = (torch.as_tensor(np.asarray(x, float)) for x in self.K_prior)
            prior = lambda v: (v["K"][k] - K0) * wK  # noqa: E731  (pixels of residual, as learn.py)
        return gl, p, prior


@dataclass(frozen=True)
class HandCameraMoved(CameraMoved):
    """Hand camera k moved on its mount (the flange): its T_cam_ee (6, the camera's row of ``T_cam_world``) or,
    ``with_K``, also its intrinsics (10, under the 10 % prior of ``CameraMoved``). Started also from a PnP of
    its pixels against the model's features in the end-effector frame (``anchor_points``)."""

    name = property(lambda self: f"hand camera {self.k} {'mount+intrinsics' if self.with_K else 'mount'}")
    kind = property(lambda self: "hand-camera-changed" if self.with_K else "hand-camera-moved")


@dataclass(frozen=True)
class FeaturesMoved(Hypothesis):
    """The features ``idx`` (a marker's corners, group g) moved on the end-effector: their p_ee (3 each) are
    free; a whole printed square marker keeps the square-marker prior (``FitSettings.marker_prior``)."""

    idx: tuple
    g: int = field(default=-1, compare=False)  # the marker's index, for the name only

    name = property(lambda self: f"marker {self.g}")
    kind = "features-moved"
    module = "features"

    @property
    def group(self) -> tuple:
        return ("features", self.g)

    def features(self, m: int) -> list:
        return list(self.idx)

    def invalidate(self, buffer: SampleBuffer, t0: int) -> None:
        buffer.invalidate_before(t0, features=list(self.idx))

    def variables(self, P0, P, s, cfg, anchor):
        idx, m = list(self.idx), s.px.shape[2]
        fr = torch.zeros(m, 3, dtype=torch.bool)
        fr[idx] = True
        gl = {"p_ee": Var(P0.p_ee.clone(), free=fr)}
        prior = None
        groups = sorted({j // 4 for j in idx})
        if cfg.marker_prior and m % 4 == 0 and sorted(idx) == [4 * g + i for g in groups for i in range(4)]:
            # the corners of a printed square marker, as learn.py assumes (5 of the 12 coordinates pinned)
            sel = torch.as_tensor(sorted(idx))
            w = float(cfg.marker_prior)
            prior = lambda v: square_marker_residual(v["p_ee"][sel], w)  # noqa: E731
        return gl, 3 * len(idx), prior


@dataclass(frozen=True)
class WorldMarkerMoved(FeaturesMoved):
    """A marker fixed in the world (its corners ``idx``, group g) moved: their world positions (the rows of
    p_ee of world features, 3 each) are free, under the square-marker prior as ``FeaturesMoved``."""

    name = property(lambda self: f"world marker {self.g}")
    kind = "world-marker-moved"


@dataclass(frozen=True)
class DistortionChanged(CameraHypothesis):
    """Camera k's lens changed (refocused, a different lens, a zoom step): its distortion coefficients and its
    intrinsics are free (the camera's lens model, or plumb_bob for a camera that had none: 5 + 4 parameters,
    the intrinsics under the 10 % prior of ``CameraMoved``), its pose held."""

    k: int

    name = property(lambda self: f"camera {self.k} lens")
    kind = "distortion-changed"

    def model_name(self, P: Params) -> str:
        mo = P.dist_models[self.k] if P.dist_models is not None else "none"
        return mo if mo != "none" else "plumb_bob"

    def dist_models(self, P: Params) -> list | None:
        c = P.K.shape[0]
        out = list(P.dist_models) if P.dist_models is not None else ["none"] * c
        out[self.k] = self.model_name(P)
        return out

    def variables(self, P0, P, s, cfg, anchor):
        k, c = self.k, s.px.shape[1]
        fd = torch.zeros(c, 8, dtype=torch.bool)
        fd[k] = torch.as_tensor(dist_mask(self.model_name(P)))
        d0 = P0.dist.clone() if P0.dist is not None else torch.zeros(c, 8, dtype=torch.float64)
        fK = torch.zeros(c, 4, dtype=torch.bool)
        fK[k] = True
        gl = {"dist": Var(d0, free=fd), "K": Var(P0.K.clone(), free=fK)}
        K0 = P.K[k].clone()
        wK = 1.0 / (0.1 * torch.cat([K0[:2], K0[:2]]))
        return gl, int(fd.sum()) + 4, lambda v: (v["K"][k] - K0) * wK


@dataclass(frozen=True)
class ToolChanged(Hypothesis):
    """The tool changed: one rigid transform T_tool (6) of every feature in the end-effector frame (features fixed
    in the world stay)."""

    name = "tool"
    kind = "tool-changed"
    module = "features"

    @property
    def group(self) -> tuple:
        return ("tool",)

    def features(self, m: int) -> list:
        return list(range(m))

    def variables(self, P0, P, s, cfg, anchor):
        return {"T_tool": Var(torch.eye(4, dtype=torch.float64), "se3_right")}, 6, None

    def result(self, v, P, s, base, cfg, p, effective_dof=False, anchor=None):
        with torch.no_grad():
            p_ee = _tool_points(v["T_tool"], P.p_ee, base["world"])
        return Fit(dataclasses.replace(P, p_ee=p_ee), p)


@dataclass(frozen=True)
class EndEffectorElsewhere(Hypothesis):
    """The end-effector is elsewhere: one free pose offset per sample seen by >= 3 features (6 each). Any
    kinematic change is a special case of it; it stands in for the kinematics while too few samples determine
    them, can block a decision but is never adopted. Its fit carries its residuals z."""

    name = "end-effector elsewhere"
    kind = "kinematics-changed"
    module = "kinematics"

    @property
    def group(self) -> tuple:
        return ("kinematics",)

    def variables(self, P0, P, s, cfg, anchor):
        T, c, m = s.obs.shape
        moves = motion_sign(P.camera_mount, P.feature_mount, c, m) != 0  # type: ignore[attr-defined]
        seen = (s.obs & moves[None]).reshape(T, -1).sum(1) >= 3  # pixels that depend on the end-effector pose
        fr = torch.zeros(T, 6, dtype=torch.bool)
        fr[torch.as_tensor(seen)] = True
        return {"dT": Var(torch.eye(4, dtype=torch.float64).repeat(T, 1, 1), "se3_right", free=fr)}, \
            6 * int(seen.sum()), None

    def result(self, v, P, s, base, cfg, p, effective_dof=False, anchor=None):
        A = ModelArrays.from_params(P)  # the residuals of the fitted offsets through the numpy kernel
        T_ee = kernels.fk(A, s.q.numpy()) @ v["dT"].detach().numpy()
        uv, front = kernels.pixels(A, T_ee)
        return Fit(P.clone(), p, pixel_z(uv, front, s.px, cfg.sigma))


@dataclass(frozen=True)
class KinematicsChanged(Hypothesis):
    """The kinematics changed: base pose (6) + the DH table's free entries + d_n, with a Gaussian prior tying
    them to ``anchor`` (default: the model before the change), sigmas ``FitSettings.kin_prior`` (length
    relative to the model's unit length, ``gauge_length``, angle in radians)."""

    name = "kinematics"
    kind = "kinematics-changed"
    module = "kinematics"

    @property
    def group(self) -> tuple:
        return ("kinematics",)

    @staticmethod
    def _scales(A: Params, cfg: FitSettings) -> tuple[float, float]:
        return cfg.kin_prior[0] * gauge_length(A), cfg.kin_prior[1]

    @staticmethod
    def free_mask(n: int, joint_types: str | None = None, dh=None) -> torch.Tensor:
        """(n, 4) bool: the DH entries the learner frees (joint types and dh as ``core.gauge.dh_free_mask``),
        plus d_n (in the learned gauge it is the structure's, but the structure is data now)."""
        mask = dh_free_mask(n, joint_types, dh)
        mask[n - 1, 1] = True
        return mask

    def variables(self, P0, P, s, cfg, anchor):
        n = P.dh.shape[0]
        mask = self.free_mask(n, P.joint_types, P.dh)
        gl = {"T_world_base": Var(P0.T_world_base.clone(), "se3_right"), "dh": Var(P0.dh.clone(), free=mask)}
        p = 6 + int(mask.sum())
        A = anchor if anchor is not None else P
        sl, sa = self._scales(A, cfg)
        dh0, Tb0 = A.dh.clone(), A.T_world_base.clone()
        scale = torch.tensor([1 / sa, 1 / sl, 1 / sl, 1 / sa], dtype=torch.float64) * mask.double()
        sig = cfg.sigma

        def prior(v):
            Tb = v["T_world_base"]
            dR = Tb0[:3, :3].T @ Tb[:3, :3]
            rot = 0.5 * torch.stack([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
            return sig * torch.cat([(Tb[:3, 3] - Tb0[:3, 3]) / sl, rot / sa, ((v["dh"] - dh0) * scale).reshape(-1)])

        return gl, p, prior

    def result(self, v, P, s, base, cfg, p, effective_dof=False, anchor=None):
        out = super().result(v, P, s, base, cfg, p)
        if effective_dof:
            sl, sa = self._scales(anchor if anchor is not None else P, cfg)
            out.p = self.effective_dof(v, s, base, cfg.sigma, sl, sa)
        return out

    def effective_dof(self, v: dict, s: Samples, base: dict, sigma: float, sl: float, sa: float) -> float:
        """Effective number of kinematic parameters the samples determine, tr(H (H + L)^-1), with H the data's
        Gauss-Newton information and L the prior's (Hastie, Tibshirani & Friedman, "The elements of statistical
        learning", eq. 3.50). With few samples the prior pins most of the 25 directions, and counting them all
        in the penalty would favour any simpler hypothesis that fits worse (e.g. a rigid tool change)."""
        n = base["dh"].shape[0]
        mask = self.free_mask(n, base.get("joint_types"), base["dh"])
        idx = torch.nonzero(mask.reshape(-1)).reshape(-1)
        S = torch.zeros(n * 4, idx.numel(), dtype=torch.float64)
        S[idx, torch.arange(idx.numel())] = 1.0
        Tb, dh = v["T_world_base"].detach(), v["dh"].detach()

        def f(d):
            dhd = dh + (S @ d[6:]).reshape(n, 4)
            T_ee = fk(s.q, Tb @ se3_exp(d[:6]), dhd, base.get("joint_types"))
            uvp, front, depth = mounted_cameras(T_ee, base["p_ee"], base["K"], base["T_cam_world"], base.get("dist"),
                                                base["hand"], base["world"])
            return pixel_residual(uvp, front, depth, s.uv, s.obs_f, base["K"]).reshape(-1)

        J = jacfwd(f)(torch.zeros(6 + idx.numel(), dtype=torch.float64))
        H = (J.T @ J).numpy() / sigma ** 2
        col = np.tile(np.array([1 / sa, 1 / sl, 1 / sl, 1 / sa]) ** 2, (n, 1)).reshape(-1)[idx.numpy()]
        Lam = np.diag(np.concatenate([np.full(3, 1 / sl ** 2), np.full(3, 1 / sa ** 2), col]))
        return float(np.trace(np.linalg.solve(H + Lam, H)))


@dataclass
class Candidate:
    """A hypothesis weighed at one attribution step. ``decidable``: it may be adopted (the kinematics and the
    tool need ``kin_min_samples`` samples); ``ok``: its extra condition holds (a camera needs another camera's
    view of the end-effector in the same samples, else "camera k moved" and "the end-effector is elsewhere" look
    alike). ``fit``, ``cost`` (robust cost / sigma^2), ``J`` (penalised) and ``evidence`` (anomalous detections
    it explains) are filled in by the learner."""

    hyp: Hypothesis
    decidable: bool = True
    ok: bool = True
    fit: Fit | None = None
    cost: float = 0.0
    J: float = 0.0
    evidence: int = 0


def candidates(obs: np.ndarray, anom: np.ndarray, T: int, kin_min_samples: int, dist_models=None,
               camera_mount: str | None = None, feature_mount: str | None = None) -> list:
    """The hypotheses worth fitting, in a fixed order: each camera (pose, then pose + intrinsics), each marker,
    the tool, the kinematics (or, with fewer than ``kin_min_samples`` samples, its stand-in).

    obs (T, c, m) observed features; anom (c, G) detection groups anomalous in some sample: a camera or a
    marker with no anomalous detection cannot explain anything and is not fitted. ``dist_models`` (c names or
    None): cameras whose lens model is not "none" also get "the lens changed" (None: no camera; a pinhole
    model's candidates are those of a model without distortion). ``camera_mount`` / ``feature_mount``
    (``core.mounts``, None: all default): a hand camera's change is ``HandCameraMoved``, a world marker's
    ``WorldMarkerMoved``; the tool is a candidate only when some feature rides on the end effector."""
    c, m = obs.shape[1], obs.shape[2]
    hand, world = hand_cameras(camera_mount, c), world_features(feature_mount, m)
    out = []
    for k in range(c):
        if not obs[:, k].any() or not anom[k].any():
            continue
        cls = HandCameraMoved if hand[k] else CameraMoved
        for with_K in (False, True):
            out.append(Candidate(cls(k, with_K),
                                 ok=(c == 1 or int(obs[:, [i for i in range(c) if i != k]].sum()) >= 4)))
        if dist_models is not None and dist_models[k] != "none":
            out.append(Candidate(DistortionChanged(k)))
    grp = detection_groups(m)
    for g in range(int(grp.max()) + 1):
        idx = np.flatnonzero(grp == g)
        if not obs[:, :, idx].any() or not anom[:, g].any():
            continue
        mcls = WorldMarkerMoved if world[idx].all() else FeaturesMoved
        out.append(Candidate(mcls(tuple(int(i) for i in idx), g)))
    enough = T >= kin_min_samples
    if not world.all():
        out.append(Candidate(ToolChanged(), decidable=enough))
    out.append(Candidate(KinematicsChanged()) if enough else Candidate(EndEffectorElsewhere(), decidable=False))
    return out
