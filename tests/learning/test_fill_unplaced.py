"""Stand-in positions of features a start could not place (the fix of a NaN fit: a never-placed marker collapsed
to one point, where the square-marker prior divides by a zero diagonal)."""

import numpy as np
import torch

from durablevs.core.residuals import square_marker_residual
from durablevs.learning.triangulation_start import fill_unplaced


def test_unplaced_marker_becomes_a_small_square_of_the_placed_markers_size():
    edge = 0.05
    sq = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * edge / 2
    F = np.concatenate([sq + [0.3, 0, 0], sq + [0, 0.2, 0.1], np.full((4, 3), np.nan)])
    ok = np.isfinite(F).all(-1)
    G = fill_unplaced(F, ok)
    assert np.array_equal(G[ok], F[ok]) and np.isfinite(G).all()
    c = G[8:]
    assert np.isclose(np.linalg.norm(c[2] - c[0]) / np.sqrt(2), edge)  # the placed markers' edge
    r = square_marker_residual(torch.as_tensor(G), 400.0)
    assert torch.isfinite(r).all() and r.abs().max() < 1e-9  # a true square: the prior is satisfied
    # the old stand-in (every unplaced corner at the centroid) made the prior NaN
    H = F.copy()
    H[~ok] = F[ok].mean(0)
    assert not torch.isfinite(square_marker_residual(torch.as_tensor(H), 400.0)).all()


def test_nothing_placed_or_everything_placed():
    F = np.random.default_rng(0).normal(size=(8, 3))
    assert np.array_equal(fill_unplaced(F, np.ones(8, bool)), F)
    assert np.isfinite(fill_unplaced(np.full((8, 3), np.nan), np.zeros(8, bool))).all()
