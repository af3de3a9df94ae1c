"""Learning arms with prismatic joints on cells of the independent generator (``durablevs.sim.zoo``): declared
and detected joint types, held-out error near the noise floor, the DH gauge of prismatic rows, the POE slide fit
and its exact conversion to DH."""

import numpy as np
import pytest
import torch

from durablevs.core.gauge import dh_free_mask
from durablevs.core.metrics import error_stats
from durablevs.core.model import fk
from durablevs.io.dataset import Dataset
from durablevs.learning.learn import learn
from durablevs.learning.poe import axes_to_dh, fit_poe_typed
from durablevs.sim.zoo import chain_fk, make_zoo_cell


def _without_types(ds: Dataset) -> Dataset:
    return Dataset(ds.joints, ds.pixels, ds.image_size, ds.intrinsics, None, {}, None)


@pytest.mark.parametrize("family,seed,declared", [("scara", 1, False), ("gantry", 1, False), ("gantry", 0, True)])
def test_learn_prismatic_cells_near_the_noise_floor(family, seed, declared):
    cell = make_zoo_cell(family, 2, seed)
    tr = cell.dataset(50, seed, 0.4)
    te = cell.dataset(80, 500 + seed, 0.4)
    assert tr.joint_types == cell.joint_types and "P" in cell.joint_types
    res = learn(tr if declared else _without_types(tr))
    model = res.model
    assert model.joint_types == cell.joint_types
    assert model.meta["joint_types_source"] == ("dataset" if declared else "detected")
    floor = error_stats(te.extra["true_pixels"], te.pixels)["mean"]
    assert error_stats(model.predict_np(te.joints), te.pixels)["mean"] < 1.05 * floor
    # metric: the slides move the features by their metres (the learned model's world is in metres)
    q0 = te.joints[:1].copy()
    q1 = q0.copy()
    j = cell.joint_types.index("P")
    q1[0, j] += 0.05
    P = model.params()
    T0, T1 = (fk(torch.as_tensor(q), P.T_world_base, P.dh, model.joint_types)[0].numpy() for q in (q0, q1))
    assert abs(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) - 0.05) < 1e-3


def test_a_revolute_arm_is_not_taken_for_prismatic():
    cell = make_zoo_cell("random5", 2, 3)
    res = learn(cell.dataset(50, 3, 0.4))
    assert res.model.joint_types is None and res.model.meta["joint_types"] == "RRRRR"


@pytest.mark.parametrize("family,seed", [("scara", 2), ("gantry", 2)])
def test_poe_slides_and_their_dh_reproduce_the_chain(family, seed):
    """Noise-free flange poses of the zoo chain: the POE fit with detection finds the types, its slides are unit
    (metres) after the scale, and the DH conversion reproduces every pose exactly."""
    cell = make_zoo_cell(family, 2, seed)
    rng = np.random.default_rng(seed)
    q = cell.arm.home + rng.uniform(-1, 1, (30, cell.n)) * cell.arm.spread
    T_scale = 1.7  # the stage-a world has an arbitrary scale
    T_obs = cell.fk(q)
    T_obs[:, :3, 3] *= T_scale
    pts = np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]) * T_scale
    fit = fit_poe_typed(q, T_obs, pts)
    assert fit.joint_types == cell.joint_types
    assert abs(fit.scale - T_scale) < 1e-6 * T_scale and fit.rms < 1e-8
    M = fit.M.copy()
    M[:3, 3] /= fit.scale
    T_base, dh, T_n_ref = axes_to_dh(fit.w, fit.p / fit.scale, fit.q_ref, M[:3, 3], fit.joint_types)
    G = np.linalg.inv(T_n_ref) @ M
    T_dh = fk(torch.as_tensor(q), torch.as_tensor(T_base), torch.as_tensor(dh), fit.joint_types).numpy() @ G
    want = chain_fk(cell.arm.dh, cell.joint_types, q)
    np.testing.assert_allclose(T_dh, want, atol=1e-7)
    # the construction obeys the gauge: every fixed DH entry is zero or was set by the parallel-slide rule
    fixed = ~dh_free_mask(cell.n, fit.joint_types, dh).numpy()
    fixed[:, 0] = False  # theta entries may be held at a non-zero value (parallel slides)
    np.testing.assert_allclose(dh[fixed], 0.0, atol=1e-9)


def test_dh_gauge_of_prismatic_rows():
    free = dh_free_mask(4, "PPPR").numpy()
    # theta_0, d_0 (revolute gauge); d, a of rows 0-2 (slides through the previous origin, world on axis 3);
    # the last row
    want = np.array([[0, 0, 0, 1], [1, 0, 0, 1], [1, 0, 0, 1], [0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(free, want)
    dh = np.zeros((4, 4))
    dh[1, 3] = np.pi  # the SCARA quill is parallel to the elbow axis: its constant theta trades with theta_1
    free = dh_free_mask(4, "RRPR", dh).numpy()
    want = np.array([[0, 0, 1, 1], [1, 0, 0, 1], [0, 1, 1, 1], [0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(free, want)
    np.testing.assert_array_equal(dh_free_mask(4).numpy(), dh_free_mask(4, "RRRR").numpy())
