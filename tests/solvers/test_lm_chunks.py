"""The solver's fast path builds and reduces the per-sample Jacobians a chunk of samples at a time: the result
must not depend on the chunk size (one chunk is the old whole-batch arithmetic)."""

import dataclasses

import numpy as np
import pytest
import torch

import durablevs.core.covariance as covariance
import durablevs.learning.stages as stages
import durablevs.solvers.lm as lm
from durablevs.core.gauge import to_base_gauge
from durablevs.sim.zoo import make_zoo_cell
from durablevs.solvers import RobustKernel, levenberg_marquardt


@pytest.fixture(scope="module")
def cell_ds():
    cell = make_zoo_cell("ur5", 2, 0)
    return cell, cell.dataset(40, 1000, 0.4)


def _spy(monkeypatch, name: str) -> list:
    """Record the sample count of every call of stages.<name> (a Jacobian builder)."""
    sizes: list = []
    f = getattr(stages, name)

    def spy(first, *a, **k):
        sizes.append(first.shape[0])
        return f(first, *a, **k)

    monkeypatch.setattr(stages, name, spy)
    return sizes


def _close(a: dict, b: dict, rel: float = 1e-9) -> None:
    assert a.keys() == b.keys()
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert np.abs(x - y).max() <= rel * max(np.abs(x).max(), 1.0), k


def test_stage_c_same_result_in_chunks(cell_ds, monkeypatch):
    cell, ds = cell_ds
    P = to_base_gauge(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world, None)
    P0 = dataclasses.replace(P, dh=P.dh + 1e-3 * torch.as_tensor(np.random.default_rng(0).normal(size=P.dh.shape)),
                             K=P.K * 1.01)
    rk = RobustKernel("huber", 3.0)
    sizes = _spy(monkeypatch, "full_model_jacobians")
    whole, _ = stages.stage_c(ds.joints, ds, P0, levenberg_marquardt, rk, max_iter=15)
    assert max(sizes) == 40
    sizes.clear()
    monkeypatch.setattr(lm, "CHUNK_ELEMENTS", 48 * 100 * 7)  # ~7 samples a chunk
    chunked, _ = stages.stage_c(ds.joints, ds, P0, levenberg_marquardt, rk, max_iter=15)
    assert 1 < max(sizes) < 40 and sum(sizes) % 40 == 0
    assert chunked.iterations == whole.iterations and whole.cost < whole.initial_cost
    assert abs(chunked.cost - whole.cost) <= 1e-9 * whole.cost
    # the sums run in another order: rounding differences, grown along the weakly determined DH valley
    _close(whole.values, chunked.values, 1e-7)


def test_stage_a_blocks_same_result_in_chunks(cell_ds, monkeypatch):
    _, ds = cell_ds
    rk = RobustKernel("huber", 3.0)
    whole, _, _ = stages.stage_a(ds, levenberg_marquardt, rk, max_iter=10)
    sizes = _spy(monkeypatch, "stage_a_jacobians")
    monkeypatch.setattr(lm, "CHUNK_ELEMENTS", 48 * 60 * 5)
    chunked, _, _ = stages.stage_a(ds, levenberg_marquardt, rk, max_iter=10)
    assert 1 < max(sizes) < 40
    assert chunked.iterations == whole.iterations
    _close(whole.values, chunked.values)  # the per-sample poses T_world_ee included


def test_model_pixel_std_same_in_chunks(cell_ds, monkeypatch):
    cell, ds = cell_ds
    P = to_base_gauge(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world, None)
    obs = np.isfinite(ds.pixels).all(-1)
    q_pred = ds.joints[:13] + 0.01
    whole = [covariance.model_pixel_std(P, ds.joints, obs, 0.4, qp) for qp in (None, q_pred)]
    monkeypatch.setattr(covariance, "CHUNK_ELEMENTS", 48 * 90 * 3)
    chunked = [covariance.model_pixel_std(P, ds.joints, obs, 0.4, qp) for qp in (None, q_pred)]
    for w, c in zip(whole, chunked):
        assert w["overall"] > 0
        np.testing.assert_allclose(c["overall"], w["overall"], rtol=1e-9)
        np.testing.assert_allclose(c["cameras"], w["cameras"], rtol=1e-9)
        np.testing.assert_allclose(c["markers"], w["markers"], rtol=1e-9)
