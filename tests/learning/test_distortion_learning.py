"""Learning chooses the lens model: a distorted zoo cell (cv2.projectPoints with plumb_bob coefficients) gets
distortion and fits to the noise floor where the pinhole cannot; inference through the distorted model finds
the joints of exact targets."""

import numpy as np
import pytest

from durablevs.cli.core import zoo_true_model
from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.inference.joints import infer_joints
from durablevs.inference.pose import infer_pose
from durablevs.learning import distortion as dist_mod
from durablevs.learning.distortion import bic, undistorted_pixels
from durablevs.learning.learn import learn
from durablevs.sim.zoo import make_distorted_zoo_cell, make_zoo_cell


def test_learning_selects_distortion_on_a_distorted_cell():
    cell = make_distorted_zoo_cell("ur5", 2, 0)
    tr, te = cell.dataset(40, 1, 0.4), cell.dataset(60, 2, 0.4)
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    res = learn(tr)
    d = res.model.meta["distortion"]
    assert all(mo != "none" for mo in d["models"]), d["models"]
    assert set(d["bic"]) >= {"none", "radial"}
    ratio = error_stats(res.model.predict_np(te.joints), te.pixels)["mean"] / floor
    assert ratio < 1.1
    # k1 of the camera with the stronger distortion is recovered to a few hundredths
    k = int(np.argmax(np.abs(cell.distortion[:, 0])))
    assert abs(d["coefficients"][k][0] - cell.distortion[k, 0]) < 0.05
    with pytest.raises(DVSError, match="distortion mode"):
        learn(tr, distortion="fisheye")


def test_inference_and_undistortion_with_a_distorted_model():
    cell = make_distorted_zoo_cell("iiwa7", 2, 1)
    M = zoo_true_model(cell)
    A = kernels.prepare(M)
    q = cell.sample_joints(3, np.random.default_rng(0))
    uv = cell.project(q)
    assert np.nanmax(np.abs(kernels.predict(A, q)[0] - uv)) < 1e-9
    # undistortion (numpy kernel and cv2) agree and give the model's pinhole projection
    und = kernels.undistort_pixels(A, uv)
    und_cv = undistorted_pixels(uv, A.K, A.dist)
    A0 = kernels.ModelArrays(A.T_world_base, A.dh, A.p_ee, A.K, A.T_cam_world)
    assert np.nanmax(np.abs(und - und_cv)) < 1e-6
    assert np.nanmax(np.abs(und - kernels.predict(A0, q)[0])) < 1e-6
    pose = infer_pose(A, uv[:1])
    assert pose.rms_px[0] < 1e-6
    res = infer_joints(A, uv[:1], q0=q[:1] + 0.05)
    assert res.rms_px[0] < 1e-4 and np.nanmax(np.abs(kernels.predict(A, res.q)[0] - uv[:1])) < 1e-4
    assert bic(np.array([10.0]), np.array([100.0]), "rational")[0] > bic(np.array([10.0]), np.array([100.0]),
                                                                            "none")[0]


def test_online_distortion_changed_hypothesis_recovers_the_new_lens():
    from durablevs.online.hypotheses import CameraMoved, DistortionChanged, FitSettings, candidates
    from durablevs.solvers import RobustKernel

    cell = make_distorted_zoo_cell("ur5", 2, 3)
    P = zoo_true_model(cell).params()
    cell.distortion = cell.distortion.copy()
    cell.distortion[1, 0] += 0.1  # camera 1's lens changed: k1 by +0.1
    q = cell.sample_joints(12, np.random.default_rng(1))
    px = cell.render(q)
    cfg = FitSettings(0.4, RobustKernel("huber", 3.0), None, (0.05, 0.05))
    fit = DistortionChanged(1).fit(cfg, P, q, px, max_iter=20)
    assert abs(float(fit.P.dist[1, 0]) - cell.distortion[1, 0]) < 0.01
    assert fit.P.dist_models == P.dist_models
    # the lens hypothesis is offered only for cameras that have a lens model
    obs, anom = np.isfinite(px).all(-1), np.ones((2, 3), bool)
    kinds = [type(h.hyp) for h in candidates(obs, anom, 20, 30)]
    assert DistortionChanged not in kinds and CameraMoved in kinds
    assert DistortionChanged in [type(h.hyp) for h in candidates(obs, anom, 20, 30, ["radial", "none"])]


def test_lens_gate_score_test_keeps_the_choice_of_the_converged_refit(monkeypatch):
    """On an undistorted cell the one-step gate decides 'no lens' without the converged all-rational refit,
    and the converged refit (GATE_STEPS = 0) decides the same, with the same model."""
    cell = make_zoo_cell("ur5", 2, 0)
    tr = cell.dataset(40, 1, 0.4)
    fast = learn(tr)
    d = fast.model.meta["distortion"]
    assert d["models"] == ["none", "none"]
    assert "gate_gain" in d and d["fits"] == 1
    assert max(d["gate_gain"]) < dist_mod.GATE_MARGIN * min(
        len(dist_mod.DIST_MODELS["radial"]) * np.log(n) for n in d["observations"])
    monkeypatch.setattr(dist_mod, "GATE_STEPS", 0)
    slow = learn(tr)
    assert slow.model.meta["distortion"]["models"] == d["models"]
    assert "gate_gain" not in slow.model.meta["distortion"]
    assert np.allclose(slow.model.predict_np(tr.joints), fast.model.predict_np(tr.joints), atol=1e-9,
                       equal_nan=True)
