"""The training joints' support (durablevs.core.support): moments, distance, the extrapolation flag, pooling,
and the model file's optional ``joint_support`` key."""

import numpy as np
import pytest
from scipy import stats

from durablevs.core.errors import DVSError
from durablevs.core.support import CHI2_QUANTILE, REG_VAR, JointSupport, model_support
from durablevs.io.model_file import load_model, model_from_dict, model_to_dict, save_model


def _joints(T=200, n=3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal([0.5, -1.0, 2.0][:n], [0.1, 0.3, 0.2][:n], (T, n))


def test_moments_distance_and_flag_match_their_definitions():
    q = _joints()
    s = JointSupport.from_joints(q)
    np.testing.assert_allclose(s.mean, q.mean(0))
    np.testing.assert_allclose(s.cov, np.cov(q, rowvar=False) + REG_VAR * np.eye(3))
    np.testing.assert_array_equal(s.lo, q.min(0))
    assert s.count == 200
    e = np.array([0.1, 0.0, 0.0])
    assert s.distance2(s.mean) == pytest.approx(0.0)
    assert s.distance2(s.mean + e) == pytest.approx(e @ np.linalg.inv(s.cov) @ e)
    assert s.chi2_limit == pytest.approx(stats.chi2.ppf(CHI2_QUANTILE, 3))
    # the training joints themselves are inside; 8 sigma along one joint (inside its box) or a joint far outside
    # its range is not
    assert s.extrapolated(q).mean() < 0.01
    far = s.mean + np.array([0.0, 0.0, 8 * 0.2])
    assert s.distance2(far) > s.chi2_limit and s.extrapolated(far)
    box = s.mean.copy()
    box[0] = s.hi[0] + 0.5
    assert s.extrapolated(box)


def test_pooled_support_equals_the_support_of_all_joints():
    q = _joints(60)
    pooled = JointSupport.from_joints(q[:40]).merged(q[40:])
    full = JointSupport.from_joints(q)
    np.testing.assert_allclose(pooled.mean, full.mean, atol=1e-12)
    np.testing.assert_allclose(pooled.cov, full.cov, atol=1e-12)
    np.testing.assert_array_equal(pooled.hi, full.hi)
    assert pooled.count == 60


def test_bad_support_is_a_one_line_error():
    with pytest.raises(DVSError, match="at least 2"):
        JointSupport.from_joints(np.zeros((1, 3)))
    d = JointSupport.from_joints(_joints()).to_dict()
    with pytest.raises(DVSError, match="'cov' must be a finite array of shape \\(3, 3\\)"):
        JointSupport.from_dict({**d, "cov": [[1.0]]}, 3)
    with pytest.raises(DVSError, match="'mean' is missing"):
        JointSupport.from_dict({k: v for k, v in d.items() if k != "mean"}, 3)


def test_model_file_keeps_the_support_and_reads_files_without_it(tmp_path, ur5_cell):
    model = ur5_cell.true_model()
    assert model_support(model) is None
    q = ur5_cell.sample_joints(30, np.random.default_rng(0))
    model.meta["joint_support"] = JointSupport.from_joints(q).to_dict()
    obj = model_to_dict(model)
    assert "joint_support" in obj and "joint_support" not in obj["meta"]
    save_model(model, tmp_path / "m.json")
    back = load_model(tmp_path / "m.json")
    np.testing.assert_allclose(model_support(back).cov, JointSupport.from_joints(q).cov)
    old = {k: v for k, v in obj.items() if k != "joint_support"}
    assert model_support(model_from_dict(old)) is None
    with pytest.raises(DVSError, match="joint_support: 'min'"):
        model_from_dict({**obj, "joint_support": {**obj["joint_support"], "min": [0.0]}})
