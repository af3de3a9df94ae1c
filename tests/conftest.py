import numpy as np
import pytest
import torch

torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def ur5_cell():
    from durablevs.sim.synthetic import make_synthetic_cell

    return make_synthetic_cell("ur5", 2, 0)


@pytest.fixture(scope="session")
def ur5_data(ur5_cell):
    return ur5_cell.dataset(40, 1, 0.4), ur5_cell.dataset(60, 2, 0.4)


@pytest.fixture(scope="session")
def ur5_learned(ur5_data):
    from durablevs.learning.learn import learn

    return learn(ur5_data[0])


def rng(seed=0):
    return np.random.default_rng(seed)
