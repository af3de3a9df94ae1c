"""Stage-a starts: degeneracy found, alternatives tried, the one that explains the data kept."""

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.core.metrics import error_stats
from durablevs.learning.learn import learn
from durablevs.learning.starts import stage_a_candidates, start_degeneracy, starting_intrinsics
from durablevs.learning.triangulation_start import initialise_by_triangulation, pose_from_homography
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
    alternatives are tried, and the model kept explains the data and predicts at the floor. With the outlier
    tests on (the default), the poor screening fit's excluded markers are refitted by the whole learner, which
    starts from the pair again on the pixels kept and lands in the right basin; the warm refit with everything
    back keeps it: at the floor too."""
    cell = make_zoo_cell("planar", 2, 24)
    tr, te = cell.dataset(50, 24, 0.4), cell.dataset(100, 10**6 + 24, 0.4)
    first = initialise_by_triangulation(tr.pixels, starting_intrinsics(tr))
    assert set(start_degeneracy(first)) - {"planar_motion"}  # suspect on its own terms, not only the motion
    floor = error_stats(cell.render(te.joints), te.pixels)["mean"]
    plain = learn(tr, outliers=False)
    assert plain.model.meta["start"]["used"] != "triangulation 0-1"
    for res in (plain, learn(tr)):
        assert res.fit is not None and res.fit.explains and res.fit.sigma_px < 0.5
        assert error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] < 1.05 * floor


def test_start_degeneracy_finds_a_collinear_structure():
    cell = make_zoo_cell("ur5", 2, 1)
    ds = cell.dataset(30, 1, 0.4)
    init = initialise_by_triangulation(ds.pixels, starting_intrinsics(ds))
    assert "collinear" not in start_degeneracy(init) and "planar" not in start_degeneracy(init)
    init.p_ee = init.p_ee * np.array([1.0, 1e-3, 1e-3])  # squash the structure onto a line ...
    init.T_world_ee[:] = init.T_world_ee[0]  # ... that does not move
    assert "collinear" in start_degeneracy(init)


def test_homography_pose_of_a_planar_scene():
    """Points on a plane (where the essential matrix is ill-conditioned): the homography decomposition, the
    visibility filter and the reprojection choice give camera b's true rotation and baseline direction."""
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.5, 0.5, (60, 2)), np.full(60, 3.0)]  # the plane z = 3 in camera a
    X[:, 2] += 0.3 * X[:, 0]  # tilted
    R = Rotation.from_rotvec([0.05, -0.25, 0.03]).as_matrix()
    t = np.array([0.6, 0.05, 0.1])
    Xb = X @ R.T + t
    xa, xb = X[:, :2] / X[:, 2:], Xb[:, :2] / Xb[:, 2:]
    R_est, t_est, inliers = pose_from_homography(xa, xb, 1e-3)
    assert inliers == 60
    assert np.degrees(Rotation.from_matrix(R_est @ R.T).magnitude()) < 0.1
    assert np.degrees(np.arccos(t_est[:, 0] @ t / np.linalg.norm(t) / np.linalg.norm(t_est))) < 0.5
