"""Stage-a starts: degeneracy found, alternatives tried, the one that explains the data kept."""

import numpy as np

from durablevs.core.metrics import error_stats
from durablevs.learning.learn import learn
from durablevs.learning.starts import stage_a_candidates, start_degeneracy, starting_intrinsics
from durablevs.learning.triangulation_start import initialise_by_triangulation
from durablevs.sim.zoo import make_zoo_cell


def test_an_ordinary_cell_runs_the_first_start_only(ur5_learned):
    st = ur5_learned.model.meta["start"]
    assert st["used"] == "triangulation 0-1" and st["candidates_tried"] == 1
    assert ur5_learned.fit is not None and ur5_learned.fit.explains
    assert ur5_learned.model.meta["fit"]["explains"] and ur5_learned.stages[0]["start"] == st["used"]


def test_candidates_cover_every_pair_the_homography_and_sfm():
    cell = make_zoo_cell("planar", 3, 2)
    ds = cell.dataset(30, 2, 0.4)
    names = [n for n, _ in stage_a_candidates(ds.pixels, starting_intrinsics(ds))]
    assert len([n for n in names if n.startswith("triangulation") and "homography" not in n]) == 3
    assert names[1].endswith("(homography)") and names[-1] == "structure from motion"


def test_all_parallel_axes_arm_whose_essential_matrix_start_fails():
    """Zoo planar arm, 2 cameras, seed 24: the essential-matrix start of the only pair lands in a wrong basin
    (learned before this start logic: held-out error 2.0x the floor). It is flagged as degenerate, the
    alternatives are tried, and the model kept explains the data and predicts at the floor."""
    cell = make_zoo_cell("planar", 2, 24)
    tr, te = cell.dataset(50, 24, 0.4), cell.dataset(100, 10**6 + 24, 0.4)
    first = initialise_by_triangulation(tr.pixels, starting_intrinsics(tr))
    assert set(start_degeneracy(first)) - {"planar_motion"}  # suspect on its own terms, not only the motion
    res = learn(tr)
    assert res.fit is not None and res.fit.explains and res.fit.sigma_px < 0.5
    assert res.model.meta["start"]["used"] != "triangulation 0-1"
    floor = error_stats(cell.render(te.joints), te.pixels)["mean"]
    assert error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] < 1.05 * floor


def test_start_degeneracy_finds_a_collinear_structure():
    cell = make_zoo_cell("ur5", 2, 1)
    ds = cell.dataset(30, 1, 0.4)
    init = initialise_by_triangulation(ds.pixels, starting_intrinsics(ds))
    assert "collinear" not in start_degeneracy(init) and "planar" not in start_degeneracy(init)
    init.p_ee = init.p_ee * np.array([1.0, 1e-3, 1e-3])  # squash the structure onto a line ...
    init.T_world_ee[:] = init.T_world_ee[0]  # ... that does not move
    assert "collinear" in start_degeneracy(init)
