import numpy as np
import pytest
import torch

from durablevs.core.metrics import error_stats
from durablevs.core.model import fk
from durablevs.io.dataset import Dataset
from durablevs.io.model_file import load_model, model_from_dict, model_to_dict, save_model
from durablevs.learning.learn import learn
from durablevs.learning.poe import axes_to_dh, fit_poe
from durablevs.learning.triangulation_start import initialise_by_triangulation
from durablevs.sim.synthetic import ROBOTS, make_synthetic_cell


def _ratio(model, cell, test):
    floor = error_stats(cell.true_model().predict_np(test.joints), test.pixels)["mean"]
    return error_stats(model.predict_np(test.joints), test.pixels)["mean"] / floor


def test_gauge_fixed_learning_recovers_the_floor(ur5_cell, ur5_data, ur5_learned):
    model = ur5_learned.model
    assert _ratio(model, ur5_cell, ur5_data[1]) < 1.08
    # the documented gauge holds
    P = model.params()
    assert torch.allclose(P.T_world_base, torch.eye(4, dtype=torch.float64))
    assert float(P.dh[0, 0]) == 0.0 and float(P.dh[0, 1]) == 0.0
    assert torch.all(P.dh[-1] == 0)
    assert abs(float(P.T_cam_world[0, :3, 3].norm()) - 1.0) < 1e-6
    # learned noise level near the true 0.4 px
    assert 0.3 < model.meta["noise_sigma_px"] < 0.5


def test_the_kinematic_structure_step_holds_the_true_structure(ur5_cell, ur5_data, ur5_learned):
    """Opt-in with joints: the UR5's twists (0, +-90 deg) and zero lengths are held exactly, the
    likelihood-ratio test accepts them, and the model predicts no worse than the free one."""
    assert "kinematic_structure" not in ur5_learned.model.meta  # off by default with joints
    res = learn(ur5_data[0], snap_structure=True)
    st = res.model.meta["kinematic_structure"]
    assert st["snapped"] and st["delta_chi2"] <= st["limit"] and st["held"] >= 8
    dh = res.model.params().dh.numpy()
    true_alpha = ur5_cell.robot.dh[:-1, 3]
    assert np.array_equal(np.abs(dh[:-1, 3]), np.abs(true_alpha))
    assert res.stages[-1]["stage"].startswith("c (snapped") and res.stages[-1]["kept"]
    assert _ratio(res.model, ur5_cell, ur5_data[1]) <= _ratio(ur5_learned.model, ur5_cell, ur5_data[1]) + 0.01


def test_model_file_roundtrip_identical_predictions(tmp_path, ur5_data, ur5_learned):
    path = tmp_path / "m.json"
    save_model(ur5_learned.model, str(path))
    m2 = load_model(str(path))
    q = ur5_data[1].joints
    assert np.array_equal(ur5_learned.model.predict_np(q), m2.predict_np(q))
    d = model_to_dict(m2)
    assert d["format"] == "durablevs-model" and d["version"] == 4 and d["joint_types"] == "R" * d["n"] and d["gauge"]
    d["parameters"]["dh"] = d["parameters"]["dh"][:-1]
    from durablevs.core.errors import DVSError

    with pytest.raises(DVSError, match="dh"):
        model_from_dict(d)


def test_missing_observations_single_camera_features_and_empty_samples():
    cell = make_synthetic_cell("xarm6", 2, 3)
    tr = cell.dataset(45, 5, 0.4)
    px = tr.pixels.copy()
    rng = np.random.default_rng(0)
    px[rng.random(px.shape[:3]) < 0.15] = np.nan  # random dropouts
    px[:, 1, 8:12] = np.nan  # marker 2 seen by camera 0 only
    px[[3, 17]] = np.nan  # two samples where nothing is seen
    ds = Dataset(tr.joints, px, tr.image_size, tr.intrinsics)
    res = learn(ds)
    te = cell.dataset(60, 6, 0.4)
    # marker 2 was never seen by camera 1 in training: its test pixels there are extrapolated
    assert _ratio(res.model, cell, te) < 1.25
    assert 0.3 < res.model.meta["noise_sigma_px"] < 0.5


@pytest.mark.parametrize("method", ["nofull", "onlyfull"])
def test_ablations_run_and_full_is_not_worse(method, ur5_cell, ur5_data, ur5_learned):
    res = learn(ur5_data[0], method=method)
    assert res.model.meta["method"] == method
    assert _ratio(res.model, ur5_cell, ur5_data[1]) >= _ratio(ur5_learned.model, ur5_cell, ur5_data[1]) - 1e-3


def test_lbfgs_reference_method_runs(ur5_data):
    res = learn(ur5_data[0].subset(np.arange(20)), method="lbfgs", lbfgs_max_iter=150)
    assert res.model.meta["method"] == "lbfgs"
    # stages a, b, c, then the lens choice's fits (learning.distortion), each named "c (distortion MODEL)"
    names = [s["stage"] for s in res.stages]
    assert [n[0] for n in names[:3]] == ["a", "b", "c"]
    assert all(n.startswith("c (distortion ") for n in names[3:])
    assert all(s["cost"] < s["initial_cost"] for s in res.stages)
    assert np.isfinite(res.train_error["mean"]) and res.train_error["mean"] < 5.0


@pytest.mark.parametrize("robot", ["ur5", "xarm6", "iiwa7"])
def test_axes_to_dh_reproduces_the_kinematics_exactly(robot):
    """True joint lines at a configuration -> our DH table -> same ee motion as the true chain."""
    spec = ROBOTS[robot]
    n = len(spec.dh)
    rng = np.random.default_rng(1)
    dh = torch.as_tensor(spec.dh)
    I = torch.eye(4, dtype=torch.float64)
    q = spec.home + rng.uniform(-0.4, 0.4, (30, n))
    T_true = fk(torch.as_tensor(q), I, dh).numpy()
    # POE fit on exact poses gives the true axes; then convert
    w, p, M, q_ref, rms, inl = fit_poe(q, T_true, np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]))
    assert rms < 1e-8 and inl.all()
    T_base, dh_ours, T_n_ref = axes_to_dh(w, p, q_ref, M[:3, 3])
    assert dh_ours[0, 0] == 0 and dh_ours[0, 1] == 0 and np.all(dh_ours[-1] == 0)
    G = np.linalg.inv(T_n_ref) @ M
    T_ours = fk(torch.as_tensor(q), torch.as_tensor(T_base), torch.as_tensor(dh_ours)).numpy() @ G
    assert np.allclose(T_ours, T_true, atol=1e-7)


def test_triangulation_initialisation_recovers_cameras_up_to_similarity(ur5_cell):
    ds = ur5_cell.dataset(40, 9, 0.0)
    init = initialise_by_triangulation(ds.pixels, ur5_cell.K)  # exact intrinsics, no noise
    assert init.camera_ok.all() and init.sample_ok.mean() > 0.6
    # relative pose of the two cameras: rotation exact, translation direction exact
    Tt = ur5_cell.T_cam_world
    rel_true = Tt[1] @ np.linalg.inv(Tt[0])
    rel = init.T_cam_world[1] @ np.linalg.inv(init.T_cam_world[0])
    assert np.allclose(rel[:3, :3], rel_true[:3, :3], atol=1e-6)
    d1 = rel[:3, 3] / np.linalg.norm(rel[:3, 3])
    d2 = rel_true[:3, 3] / np.linalg.norm(rel_true[:3, 3])
    assert np.allclose(d1, d2, atol=1e-6)


def test_square_marker_prior_is_zero_on_squares_and_not_on_other_shapes():
    from durablevs.core.residuals import square_marker_residual
    from durablevs.sim.synthetic import marker_layout

    p_ee, _ = marker_layout(3)
    r = square_marker_residual(torch.as_tensor(p_ee), 400.0)
    assert r.shape == (15,) and float(r.abs().max()) < 1e-9
    # scale and rigid motion do not matter
    assert float(square_marker_residual(torch.as_tensor(p_ee * 7.0 + 1.0), 400.0).abs().max()) < 1e-9
    bad = p_ee.copy()
    bad[0] += 0.002  # a corner 2 mm off on a 4 cm marker
    assert float(square_marker_residual(torch.as_tensor(bad), 400.0).abs().max()) > 5.0
    rect = p_ee.copy()
    rect[4:8] = rect[4:8].mean(0) + (rect[4:8] - rect[4:8].mean(0)) * np.array([1.0, 1.0, 1.3])
    assert float(square_marker_residual(torch.as_tensor(rect), 400.0).abs().max()) > 1.0
