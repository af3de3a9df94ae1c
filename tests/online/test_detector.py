"""The change test's residuals (durablevs.online.detector.normalised_residuals) come from the numpy kernel; they
equal the torch model's, with features behind a camera (BIG_Z) and unobserved ones (NaN)."""

import numpy as np
import torch

from durablevs.core.kernels import ModelArrays
from durablevs.core.model import Params, fk, predict, structure
from durablevs.experiments.online_eval import change_cell
from durablevs.online import OnlineLearner
from durablevs.online.detector import BIG_Z, normalised_residuals

SIGMA = 0.4


def camera_among_the_features(P, q):
    """P with camera 0 moved to the features' centroid at q[0] (as tests/core/test_kernels.py): some features
    are behind it."""
    with torch.no_grad():
        X = structure(fk(torch.as_tensor(q[:1]), P.T_world_base, P.dh), P.p_ee)[0]
    Tc = P.T_cam_world.clone()
    Tc[0, :3, 3] = -Tc[0, :3, :3] @ X.mean(0)
    return Params(P.T_world_base, P.dh, P.p_ee, P.K, Tc)


def torch_residuals(P, q, px, sigma):
    """The torch model's normalised squared residuals (the detector's former implementation)."""
    with torch.no_grad():
        uv, front, _ = predict(torch.as_tensor(q), *P.astuple())
    z = ((uv.numpy() - px) ** 2).sum(-1) / sigma ** 2
    z = np.where(front.numpy(), z, BIG_Z)
    z[~np.isfinite(px).all(-1)] = np.nan
    return z


def test_residuals_equal_the_torch_models_behind_the_camera_and_unobserved(ur5_cell):
    rng = np.random.default_rng(3)
    q = ur5_cell.sample_joints(6, rng)
    P = camera_among_the_features(ur5_cell.true_model().params(), q)
    px = ur5_cell.render(q)
    px = px + rng.normal(0, SIGMA, px.shape)
    px[1, 1, :3] = np.nan  # unobserved (in front)
    with torch.no_grad():
        front = predict(torch.as_tensor(q), *P.astuple())[1].numpy()
    obs = np.isfinite(px).all(-1)
    assert (obs & ~front).any() and (~obs & ~front).any() and (obs & front).any() and (~obs & front).any()
    ref = torch_residuals(P, q, px, SIGMA)
    for A in (P, ModelArrays.from_params(P)):
        z = normalised_residuals(A, q, px, SIGMA)
        np.testing.assert_array_equal(np.isnan(z), ~obs)
        np.testing.assert_array_equal(z == BIG_Z, obs & ~front)
        fin = obs & front
        # features just in front of camera 0 (at the features) project far out of the image: relative there
        np.testing.assert_allclose(z[fin], ref[fin], rtol=1e-12, atol=1e-8)
        # camera 1 (the cell's): the pixel residuals to 1e-9 px
        uv = predict(torch.as_tensor(q), *P.astuple())[0].numpy()
        f1 = fin[:, 1]
        np.testing.assert_allclose(np.sqrt(z[:, 1][f1]) * SIGMA, np.linalg.norm(uv - px, axis=-1)[:, 1][f1],
                                   rtol=0, atol=1e-9)


def test_learner_residuals_follow_the_adopted_model(ur5_cell, gauge_model):
    """The learner's prepared arrays are those of its current model: after a change is adopted (a new Params)
    its residuals equal the torch model's of the new parameters."""
    model = gauge_model(ur5_cell)
    changed, _ = change_cell(ur5_cell, "camera-moved", np.random.default_rng(2))
    ds = changed.dataset(20, 4, SIGMA)
    L = OnlineLearner(model)
    P0 = L.P
    assert L._prepared(P0) is L._prepared(P0)
    for t in range(ds.T):
        L.observe(ds.joints[t], ds.pixels[t])
    assert L.version > 0 and L.P is not P0
    z = L._z(L.P, ds.joints, ds.pixels)
    ref = torch_residuals(L.P, ds.joints, ds.pixels, L.sigma)
    fin = np.isfinite(ref) & (ref < BIG_Z)
    np.testing.assert_array_equal(np.isfinite(z), np.isfinite(ref))
    np.testing.assert_allclose(z[fin], ref[fin], rtol=0, atol=1e-8)
