import numpy as np
import pytest

from durablevs.sim.synthetic import make_synthetic_cell


@pytest.fixture(scope="module")
def cell():
    return make_synthetic_cell("ur5", 2, 0)


@pytest.fixture(scope="module")
def targets(cell):
    q = cell.sample_joints(3, np.random.default_rng(5), min_features=8)
    return q, cell.render(q)
