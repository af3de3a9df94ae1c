"""sim.corrupt: reproducible wrong detections with the ground-truth mask."""

from __future__ import annotations

import ast
import pathlib

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.sim import corrupt as corrupt_module
from durablevs.sim.corrupt import corrupt
from durablevs.sim.zoo import make_zoo_cell

ALLOWED = {"durablevs.io.dataset", "durablevs.core.errors"}


@pytest.fixture(scope="module")
def clean():
    return make_zoo_cell("ur5", 2, 0).dataset(40, 1, 0.4)


def test_corrupt_imports_nothing_of_the_model():
    tree = ast.parse(pathlib.Path(corrupt_module.__file__).read_text())
    found = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    found |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    ours = {m for m in found if m.split(".")[0] == "durablevs"}
    assert ours and ours <= ALLOWED, ours - ALLOWED


def test_reproducible_and_the_mask_is_what_moved(clean):
    a, b = corrupt(clean, 3), corrupt(clean, 3)
    np.testing.assert_array_equal(np.nan_to_num(a.dataset.pixels), np.nan_to_num(b.dataset.pixels))
    assert not np.array_equal(np.nan_to_num(a.dataset.pixels), np.nan_to_num(corrupt(clean, 4).dataset.pixels))
    moved = np.linalg.norm(np.nan_to_num(a.dataset.pixels - clean.pixels), axis=-1) > 1e-9
    np.testing.assert_array_equal(moved, a.wrong)
    assert not (a.dataset.observed ^ clean.observed).any()  # edge occlusion moves corners, removes none
    kinds = np.stack(list(a.kinds.values()))
    assert (kinds.sum(0) <= 1).all() and np.array_equal(kinds.any(0), a.wrong)  # one kind per observation
    c = a.info["counts"]
    assert c["displaced"] == round(0.05 * clean.observed.sum())
    off = a.offset_px[a.kinds["displaced"]]
    assert off.min() >= 5 - 1e-9 and off.max() <= 60 + 1e-9
    assert c["swap"] >= 8 and c["flip"] >= 4 and c["half_hidden"] == 2 * round(0.5 * clean.T)


def test_swap_exchanges_two_markers_and_flip_rotates_the_corner_order(clean):
    a = corrupt(clean, 0, displaced=0, half_hidden=0)
    t, k = np.argwhere(a.kinds["swap"].any(-1))[0]
    g = np.flatnonzero(a.kinds["swap"][t, k].reshape(-1, 4).any(-1))
    assert len(g) == 2
    P, Q = clean.pixels[t, k].reshape(-1, 4, 2), a.dataset.pixels[t, k].reshape(-1, 4, 2)
    np.testing.assert_array_equal(Q[g[0]], P[g[1]])
    np.testing.assert_array_equal(Q[g[1]], P[g[0]])
    mk, cam = a.info["flip_marker"], a.info["flip_camera"]
    t = np.flatnonzero(a.kinds["flip"][:, cam].any(-1))[0]
    sl = slice(4 * mk, 4 * mk + 4)
    np.testing.assert_array_equal(a.dataset.pixels[t, cam, sl], np.roll(clean.pixels[t, cam, sl], -1, 0))


def test_half_hidden_edge_moves_two_corners_towards_the_visible_side_and_nan_mode_removes(clean):
    a = corrupt(clean, 1, displaced=0, swaps=0, flip=False)
    t, k = np.argwhere(a.kinds["half_hidden"].any(-1))[0]
    j = np.flatnonzero(a.kinds["half_hidden"][t, k])
    assert len(j) == 2 and j[0] // 4 == j[1] // 4
    side = np.linalg.norm(np.diff(clean.pixels[t, k, 4 * (j[0] // 4):4 * (j[0] // 4) + 4], axis=0), axis=-1).mean()
    assert (a.offset_px[t, k, j] > 0.25 * side).all() and (a.offset_px[t, k, j] < 0.85 * side).all()  # perspective
    b = corrupt(clean, 1, displaced=0, swaps=0, flip=False, occlusion="nan")
    assert not b.wrong.any() and b.hidden.sum() == 4 * round(0.5 * clean.T)
    assert not b.dataset.observed[b.hidden].any()


def test_bad_arguments_are_one_line_errors(clean):
    with pytest.raises(DVSError, match="occlusion"):
        corrupt(clean, occlusion="blur")
    with pytest.raises(DVSError, match="displaced"):
        corrupt(clean, displaced=1.5)
