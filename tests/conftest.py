import contextlib
import io
import json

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


@pytest.fixture(scope="session")
def synthetic_cells():
    """A 6-DoF and a 7-DoF synthetic cell (2 cameras, 3 markers), for the kernel and inference tests."""
    from durablevs.sim.synthetic import make_synthetic_cell

    return {r: make_synthetic_cell(r, 2, 0) for r in ("ur5", "iiwa7")}


def draw_targets(cell, T, seed):
    """T joint configurations (T, n) that show >= 8 features, and their exact pixels (T, c, m, 2)."""
    q = cell.sample_joints(T, np.random.default_rng(seed), min_features=8)
    return q, cell.render(q)


@pytest.fixture(scope="session")
def targets():
    """``draw_targets`` as a fixture: targets(cell, T, seed) -> (q (T, n), uv (T, c, m, 2))."""
    return draw_targets


@pytest.fixture(scope="session")
def bench_json():
    """``dvs bench --json`` with 2 repeats and no learning rows (once per session: several tests read it)."""
    from durablevs import cli

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["bench", "--json", "--repeats", "2", "--skip", "learn"])
    assert rc == 0
    return json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def cell():
    """A synthetic UR5 cell (2 cameras, 3 markers), fresh for each test module (the servo and online tests)."""
    from durablevs.sim.synthetic import make_synthetic_cell

    return make_synthetic_cell("ur5", 2, 0)


@pytest.fixture(scope="module")
def servo_targets(cell):
    """Three servo targets in ``cell``: joints (3, n) and their exact pixels (3, c, m, 2)."""
    q = cell.sample_joints(3, np.random.default_rng(5), min_features=8)
    return q, cell.render(q)


def true_model_in_learned_gauge(cell, sigma=0.4):
    """A synthetic cell's true model re-expressed in the gauge learning uses (d_1 -> base, d_n -> the marker
    layout, |camera 0| = 1), with the pixel noise sigma it records."""
    from durablevs.core.gauge import to_base_gauge
    from durablevs.core.model import GAUGE, DVSModel

    dh = cell.robot.dh.copy()
    Tb = np.eye(4)
    Tb[2, 3] = dh[0, 1]
    dh[0, 1] = 0.0
    p = cell.p_ee.copy()
    p[:, 2] += dh[-1, 1]
    dh[-1, 1] = 0.0
    P = to_base_gauge(Tb, dh, p, cell.K, cell.T_cam_world)
    return DVSModel.from_params(P, gauge=GAUGE, image_size=cell.image_size, meta={"noise_sigma_px": sigma})


@pytest.fixture(scope="session")
def gauge_model():
    """``true_model_in_learned_gauge`` as a fixture: gauge_model(cell, sigma=0.4) -> DVSModel."""
    return true_model_in_learned_gauge


@pytest.fixture(scope="module")
def model(cell):
    """``cell``'s true model in the learned gauge, fresh for each test module (the online tests start from it)."""
    return true_model_in_learned_gauge(cell)


@pytest.fixture
def joint_jacobians_match_differences():
    """A check: the kernel's image, point and geometric joint Jacobians of ModelArrays ``A`` at joints ``q`` (T, n)
    against central differences of its own pixels / points / fk (step 1e-6)."""
    from durablevs.core.kernels import fk, geometric_jacobian, image_jacobian, points_and_jacobian

    def check(A, q, h: float = 1e-6) -> None:
        _, J, _ = image_jacobian(A, q)
        _, Jp = points_and_jacobian(A, q)
        T, Jg = geometric_jacobian(A, q)
        for i in range(A.n):
            d = np.zeros(A.n)
            d[i] = h
            num = (image_jacobian(A, q + d)[0] - image_jacobian(A, q - d)[0]) / (2 * h)
            np.testing.assert_allclose(J[..., i], num, atol=2e-6 * np.abs(J).max())
            nump = (points_and_jacobian(A, q + d)[0] - points_and_jacobian(A, q - d)[0]) / (2 * h)
            np.testing.assert_allclose(Jp[..., i], nump, atol=1e-8)
            Tp, Tm = fk(A, q + d), fk(A, q - d)
            np.testing.assert_allclose(Jg[:, :3, i], (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h), atol=1e-8)
            W = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h) @ np.swapaxes(T[:, :3, :3], -1, -2)  # [omega]x
            np.testing.assert_allclose(Jg[:, 3:, i], np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), atol=1e-8)

    return check
