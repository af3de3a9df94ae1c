"""Kinematic-structure snapping: hold the DH twists at multiples of 90 deg and small link offsets / lengths at 0
where a likelihood-ratio test accepts it (industrial arms are built that way).

Index letters: n joints. DH tables (n, 4) float64, columns theta_offset, d, a, alpha.
"""

from __future__ import annotations

import logging
import math

import torch
from scipy.special import chdtri

from durablevs.core.gauge import dh_free_mask
from durablevs.core.model import Params

log = logging.getLogger(__name__)

SNAP_ALPHA = math.radians(5.0)  # a learned twist this close to a multiple of 90 deg is a structure candidate
SNAP_LENGTH = 0.02  # model units (|camera 0 centre| = 1, ~2-3 cm in a 1-1.5 m cell): a d or a this small, too
SNAP_LEVEL = 0.99  # the likelihood-ratio test that accepts the snapped structure


def structure_candidates(dh: torch.Tensor, free: torch.Tensor, alpha_tol: float = SNAP_ALPHA,
                         length_tol: float = SNAP_LENGTH, lengths: bool = True):
    """The kinematic structure a learned DH table (n, 4) suggests: twists within ``alpha_tol`` of a multiple of
    90 deg and (``lengths``) link offsets / lengths d, a within ``length_tol`` (model units) of 0, among the
    ``free`` (n, 4) entries. Returns (dh (n, 4) with those entries set exactly, snapped (n, 4) bool)."""
    dh = dh.clone()
    snapped = torch.zeros_like(free)
    right = math.pi / 2
    alpha_near = torch.round(dh[:, 3] / right) * right
    snapped[:, 3] = free[:, 3] & ((dh[:, 3] - alpha_near).abs() < alpha_tol)
    if lengths:
        snapped[:, 1:3] = free[:, 1:3] & (dh[:, 1:3].abs() < length_tol)
    dh[:, 3] = torch.where(snapped[:, 3], alpha_near, dh[:, 3])
    dh[:, 1:3] = torch.where(snapped[:, 1:3], torch.zeros_like(dh[:, 1:3]), dh[:, 1:3])
    return dh, snapped


def snap_kinematic_structure(P: Params, cost: float, sigma: float, refit, stages: list):
    """Hold the kinematic structure a learned model suggests (:func:`structure_candidates`) at its exact
    values, re-solve, and keep the result if the cost rose by no more than the ``SNAP_LEVEL`` quantile of
    chi-square with one degree of freedom per held entry (a likelihood-ratio test, costs in units of
    sigma_pixel^2); if all candidates fail, the twists alone are tried.

    P: the learned parameters, ``cost`` their stage cost, sigma the pixel noise (px). ``refit(P_s, dh_free)``
    re-solves from P_s with only the ``dh_free`` (n, 4) DH entries free and returns (P, extra, cost), appending
    a stage record to ``stages`` (marked here with ``kept``). Returns (P, extra or None, report).
    """
    n = P.dh.shape[0]
    free = dh_free_mask(n, P.joint_types, P.dh)
    tried = []
    for lengths in (True, False):
        dh, snapped = structure_candidates(P.dh, free, lengths=lengths)
        k = int(snapped.sum())
        if k == 0 or (tried and k == tried[-1]["held"]):
            continue
        P2, extra, cost2 = refit(Params(P.T_world_base, dh, P.p_ee, P.K, P.T_cam_world, P.joint_types),
                                 free & ~snapped)
        d_chi2 = (cost2 - cost) / sigma ** 2
        limit = float(chdtri(k, 1.0 - SNAP_LEVEL))  # the chi-square SNAP_LEVEL quantile
        rep = {"held": k, "delta_chi2": float(d_chi2), "limit": limit,
               "twists": [int(i) for i in torch.nonzero(snapped[:, 3]).reshape(-1)],
               "zero_d": [int(i) for i in torch.nonzero(snapped[:, 1]).reshape(-1)],
               "zero_a": [int(i) for i in torch.nonzero(snapped[:, 2]).reshape(-1)]}
        tried.append(rep)
        ok = d_chi2 <= limit
        stages[-1]["kept"] = bool(ok)
        log.info(f"  kinematic structure: {k} DH entries held ({len(rep['twists'])} twists at multiples of 90 deg, "
                 f"{len(rep['zero_d']) + len(rep['zero_a'])} lengths at 0): cost +{d_chi2:.1f} sigma^2 "
                 f"(limit {limit:.1f}) -> {'kept' if ok else 'rejected'}")
        if ok:
            return P2, extra, {"snapped": True, **rep, "tried": len(tried)}
    return P, None, {"snapped": False, "tried": tried}
