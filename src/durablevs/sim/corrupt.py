"""Wrong marker detections injected into a clean dataset, reproducibly, with the ground-truth mask of what was
made wrong (issue 16, item 3). Like ``sim.zoo`` this module imports nothing of the model (numpy,
``durablevs.io.dataset`` and ``durablevs.core.errors`` only; tests/sim/test_corrupt.py checks it), so the
learner cannot share a mistake with the data it is tested on.

Index letters: T samples, c cameras, m = 4 K features (K markers, 4 corners each, ordered by marker id then
corner, the corners in the detector's order around the quad).

What each kind is, physically (what ArUco gives):

* ``displaced``: a share of the observed corners (default 5 %) moved by 5-60 px in a random direction (a corner
  refinement that locked onto a neighbouring edge, a reflection).
* ``swap``: in a share of the samples (default 2 %, at least one) two markers seen by the same camera read with
  each other's id: their 4 corners exchanged (all 8 observations wrong).
* ``flip``: one marker's orientation misread (a bit error decoded as the same id turned by 90 degrees): the
  detector reports its corners in a cyclically shifted order, corner j at the image position of corner j+1.
  A planar-pose flip of ``solvePnP`` (the mirrored IPPE solution) changes the pose, not the corners; for a
  corner-based learner the orientation misread is the flip that reaches the data. One marker, in one camera, in
  ``flip_share`` of the samples where that camera sees it (default 10 %, at least one).
* ``half_hidden``: in a share of the samples (default 50 %) one marker seen by one camera is half covered by an
  occluder with a straight edge parallel to one side. ``occlusion="edge"`` (default): the quad detector still
  decodes it and reports the two hidden corners where the marker's border meets the occluder edge, a fraction
  h in [0.4, 0.6] of the side back towards the visible corners (two wrong observations, each off by h x side).
  ``occlusion="nan"``: the detector drops the marker (all 4 corners NaN, which is what ArUco does when the bits
  cannot be decoded); nothing wrong is observed, and ``hidden`` records what was removed.

The kinds are applied in the order half_hidden, flip, swap, displaced, each to observations no earlier kind
touched, so every wrong observation has one kind.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset

KINDS = ("half_hidden", "flip", "swap", "displaced")
OCCLUSIONS = ("edge", "nan")


@dataclass
class Corrupted:
    """``dataset``: a copy of the input with wrong detections. ``wrong`` (T, c, m) bool: observations whose
    pixels were made wrong (observed in ``dataset`` and not where the feature is). ``hidden`` (T, c, m) bool:
    observations removed (``occlusion="nan"``). ``kinds``: {kind: (T, c, m) bool}, which kind made each wrong
    observation. ``offset_px`` (T, c, m): how far each wrong observation was moved (0 elsewhere). ``info``:
    counts and the choices made (flip marker and camera, occlusion mode)."""

    dataset: Dataset
    wrong: np.ndarray
    hidden: np.ndarray
    kinds: dict
    offset_px: np.ndarray
    info: dict = field(default_factory=dict)


def _marker_seen(obs: np.ndarray) -> np.ndarray:
    """obs (T, c, m) -> (T, c, K): all 4 corners observed."""
    T, c, m = obs.shape
    return np.asarray(obs.reshape(T, c, m // 4, 4).all(-1))


def corrupt(ds: Dataset, seed: int = 0, displaced: float = 0.05, displace_px: tuple = (5.0, 60.0),
            swaps: float = 0.02, flip: bool = True, flip_share: float = 0.10, half_hidden: float = 0.5,
            occlusion: str = "edge") -> Corrupted:
    """Corrupt ``ds`` (pixels (T, c, m, 2), m a multiple of 4) reproducibly from ``seed``; see the module
    docstring for the kinds. Shares are of observed corners (``displaced``) or of samples (``swaps``,
    ``half_hidden``); 0 switches a kind off (``flip=False`` for the flip)."""
    if ds.pixels is None:
        raise DVSError("corrupt: the dataset has no 'pixels' (T, c, m, 2)")
    if ds.m % 4:
        raise DVSError(f"corrupt: m must be a multiple of 4 (marker corners), found {ds.m}")
    if occlusion not in OCCLUSIONS:
        raise DVSError(f"corrupt: occlusion must be one of {', '.join(OCCLUSIONS)}, found {occlusion!r}")
    for name, v in (("displaced", displaced), ("swaps", swaps), ("flip_share", flip_share),
                    ("half_hidden", half_hidden)):
        if not 0.0 <= v <= 1.0:
            raise DVSError(f"corrupt: {name} must be a share in [0, 1], found {v}")
    lo, hi = (float(x) for x in displace_px)
    if not 0 < lo <= hi:
        raise DVSError(f"corrupt: displace_px must be (low, high) pixels with 0 < low <= high, found {displace_px}")
    rng = np.random.default_rng(seed)
    px = ds.pixels.copy()
    T, c, m, _ = px.shape
    obs0 = np.isfinite(px).all(-1)
    kinds = {k: np.zeros((T, c, m), bool) for k in KINDS}
    hidden = np.zeros((T, c, m), bool)
    info: dict = {"seed": seed, "occlusion": occlusion}

    def touched() -> np.ndarray:
        return np.any([v for v in kinds.values()], 0) | hidden

    # half-hidden markers: one (camera, marker) per chosen sample
    n_hh = int(round(half_hidden * T))
    for t in rng.permutation(T)[:n_hh]:
        cand = np.argwhere(_marker_seen(obs0[t : t + 1])[0])  # (N, 2) camera, marker
        if not len(cand):
            continue
        k, mk = cand[rng.integers(len(cand))]
        sl = slice(4 * mk, 4 * mk + 4)
        if occlusion == "nan":
            px[t, k, sl] = np.nan
            hidden[t, k, sl] = True
            continue
        q = px[t, k, sl].copy()  # (4, 2) corners in order around the quad
        i = int(rng.integers(4))  # hidden side: corners i and i+1; their neighbours i-1 and i+2 stay visible
        h = rng.uniform(0.4, 0.6)
        for a, b in ((i, (i - 1) % 4), ((i + 1) % 4, (i + 2) % 4)):
            px[t, k, 4 * mk + a] = q[b] + (1.0 - h) * (q[a] - q[b])
            kinds["half_hidden"][t, k, 4 * mk + a] = True
    info["half_hidden_samples"] = n_hh

    # one marker's orientation misread (corner order shifted by one) in one camera
    if flip:
        seen = _marker_seen(obs0 & ~touched())  # (T, c, K)
        counts = seen.sum(0)  # (c, K)
        if counts.max() > 0:
            k, mk = np.unravel_index(int(np.argmax(counts + rng.uniform(0, 0.5, counts.shape))), counts.shape)
            ts = np.flatnonzero(seen[:, k, mk])
            n_f = max(1, int(round(flip_share * len(ts))))
            for t in rng.permutation(ts)[:n_f]:
                sl = slice(4 * mk, 4 * mk + 4)
                px[t, k, sl] = np.roll(px[t, k, sl], -1, axis=0)
                kinds["flip"][t, k, sl] = True
            info.update(flip_marker=int(mk), flip_camera=int(k), flip_samples=int(n_f))

    # ID swaps: two markers seen by the same camera exchange their corners
    n_sw = max(1, int(round(swaps * T))) if swaps > 0 else 0
    done = 0
    for t in rng.permutation(T):
        if done >= n_sw:
            break
        seen = _marker_seen(obs0[t : t + 1] & ~touched()[t : t + 1])[0]  # (c, K)
        cams = np.flatnonzero(seen.sum(-1) >= 2)
        if not len(cams):
            continue
        k = int(cams[rng.integers(len(cams))])
        a, b = rng.choice(np.flatnonzero(seen[k]), 2, replace=False)
        sa, sb = slice(4 * a, 4 * a + 4), slice(4 * b, 4 * b + 4)
        px[t, k, sa], px[t, k, sb] = px[t, k, sb].copy(), px[t, k, sa].copy()
        kinds["swap"][t, k, sa] = kinds["swap"][t, k, sb] = True
        done += 1
    info["swap_samples"] = done

    # displaced corners
    free = np.argwhere(obs0 & ~touched())
    n_d = int(round(displaced * int(obs0.sum())))
    pick = free[rng.permutation(len(free))[: min(n_d, len(free))]]
    ang = rng.uniform(0, 2 * np.pi, len(pick))
    mag = rng.uniform(lo, hi, len(pick))
    for (t, k, j), a_, r_ in zip(pick, ang, mag, strict=True):
        px[t, k, j] += r_ * np.array([np.cos(a_), np.sin(a_)])
        kinds["displaced"][t, k, j] = True
    info["displaced"] = int(len(pick))

    offset = np.where(obs0, np.linalg.norm(np.nan_to_num(px - ds.pixels), axis=-1), 0.0)
    wrong = np.any([v for v in kinds.values()], 0)
    # a swap or flip that moved a corner onto (almost) where it was is not wrong
    for k_ in ("swap", "flip"):
        kinds[k_] &= offset > 1e-9
    wrong = np.any([v for v in kinds.values()], 0)
    offset = np.where(wrong, offset, 0.0)
    info["counts"] = {k: int(v.sum()) for k, v in kinds.items()}
    info["wrong"] = int(wrong.sum())
    info["hidden"] = int(hidden.sum())
    info["observed"] = int(np.isfinite(px).all(-1).sum())
    out = Dataset(None if ds.joints is None else ds.joints.copy(), px, ds.image_size, ds.intrinsics, ds.actions,
                  dict(ds.extra), ds.joint_types)
    return Corrupted(out, wrong, hidden, kinds, offset, info)
