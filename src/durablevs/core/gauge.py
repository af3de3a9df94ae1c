"""The model's gauge (``core.model.GAUGE``): which DH entries are free, and re-expressing a model in the gauge.

Index letters: n joints, m features, c cameras. Rows are 0-based below: row j maps DH frame j to frame j+1,
its theta / d act along joint j's axis z_j, its a / alpha place axis j+1.

Revolute arms: theta_0 = d_0 = 0 (a turn about / slide along the first axis is a move of the world, absorbed by
the cameras) and the whole last row is zero (rigid after the last joint, absorbed by the features).

Prismatic rows (``joint_types``). A slide has a direction and no line: moving its axis sideways changes
nothing, and a constant translation commutes with it, so it can sit before or after the slide. Each prismatic
joint therefore removes two DH degrees of freedom (the count of identifiable parameters is 4 per revolute and 2
per prismatic joint, Everett, Driels & Mooring 1987), and a world made of slides up to the first revolute axis
has no preferred origin. We fix, on top of the revolute gauge:

* prismatic joint j >= 1: d_{j-1} = a_{j-1} = 0, its axis passes through the origin of frame j-1 (no
  translation between the previous frame and the slide; the translation after it is in d_j, a_j, d_{j+1});
* a leading block of slides (rows 0..k-1 prismatic, row k the first revolute one): the world origin is on
  axis k, at the foot of its common normal with axis k+1: d_{k-1} = a_{k-1} = 0 and d_k = 0 (the first
  revolute row's d, for k < n - 1; d_0 is the slide's offset, already fixed);
* a slide parallel to the joint before it (|sin alpha_{j-1}| < sin 3 deg, e.g. a SCARA's vertical axis after
  its vertical elbow; needs ``dh``): theta_j (the slide's constant turn) trades with theta_{j-1} and is held;
* the last row stays zero (a slide's offset and the rigid rest after it are absorbed by the features);
* scale: a slide moves q metres, so a model with a prismatic joint is metric; the camera-0 distance is not
  a gauge then (``to_base_gauge`` leaves the scale alone when ``joint_types`` has a ``P``).
"""

from __future__ import annotations

import numpy as np
import torch

from durablevs.core.model import Params

Tensor = torch.Tensor


PARALLEL_SIN = float(np.sin(np.radians(3.0)))  # a slide this close to parallel to the previous axis


def dh_free_mask(n: int, joint_types: str | None = None, dh=None) -> Tensor:
    """(n, 4) bool: the free DH entries. Revolute arm: all but theta_0, d_0 and the whole last row; prismatic
    rows fix more (see the module docstring). joint_types: n letters R/P (None: all R); dh (n, 4): the current
    table, to detect a slide parallel to the axis before it (optional)."""
    free = torch.ones(n, 4, dtype=torch.bool)
    free[0, 0] = free[0, 1] = False
    types = joint_types or "R" * n
    for j in range(1, n):
        if types[j] == "P":
            free[j - 1, 1] = free[j - 1, 2] = False
            if dh is not None and abs(np.sin(float(dh[j - 1][3]))) < PARALLEL_SIN:
                free[j, 0] = False
    k = next((j for j, t in enumerate(types) if t == "R"), n)  # the first revolute row
    if k >= 1:
        free[k - 1, 1] = free[k - 1, 2] = False
        if k < n - 1:
            free[k, 1] = False
    free[n - 1] = False
    return free


def to_base_gauge(T_world_base: np.ndarray, dh: np.ndarray, p_ee: np.ndarray, K: np.ndarray,
                  T_cam_world: np.ndarray, joint_types: str | None = None, dist=None, dist_models=None) -> Params:
    """Re-express a model so that world = base frame and |camera 0 centre| = 1 (the documented gauge; with a
    prismatic joint the model is metric and keeps its scale).

    T_world_base (4, 4), dh (n, 4), p_ee (m, 3), K (c, 4), T_cam_world (c, 4, 4), joint_types (n letters or
    None) -> Params (float64 tensors). ``dist`` (c, 8) tensor or None and ``dist_models`` (c names or None), the
    cameras' lens, are carried as they are (a lens acts on normalised coordinates: no gauge)."""
    T_cam = np.einsum("cij,jk->cik", T_cam_world, T_world_base)
    metric = bool(joint_types) and "P" in str(joint_types)
    s = 1.0 if metric else 1.0 / max(np.linalg.norm(T_cam[0, :3, 3]), 1e-12)
    dh = dh.copy()
    dh[:, 1:3] *= s
    T_cam = T_cam.copy()
    T_cam[:, :3, 3] *= s
    t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))  # noqa: E731
    return Params(t(np.eye(4)), t(dh), t(p_ee * s), t(K), t(T_cam), joint_types if metric else None, dist,
                  dist_models)
