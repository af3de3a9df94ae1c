"""Gauss-Newton covariance (durablevs.core.covariance) against known answers: linear least squares, a gauge,
the Schur complement, a prior, and predicted pixel std."""

import numpy as np
import pytest

from durablevs.core.covariance import (
    normal_matrix,
    parameter_covariance,
    prediction_std,
    schur_covariance,
)


def test_linear_least_squares_covariance_is_sigma2_inverse_normal_matrix():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(5, 6, 3))  # 5 samples of 6 residuals, 3 parameters
    H = normal_matrix(J)
    np.testing.assert_allclose(H, J.reshape(-1, 3).T @ J.reshape(-1, 3))
    C = parameter_covariance(H, sigma=0.5)
    np.testing.assert_allclose(C, 0.25 * np.linalg.inv(H), rtol=1e-10)
    # Monte Carlo: the spread of least-squares estimates under noise 0.5 matches C
    A = J.reshape(-1, 3)
    est = np.array([np.linalg.lstsq(A, rng.normal(0, 0.5, 30), rcond=None)[0] for _ in range(4000)])
    np.testing.assert_allclose(np.cov(est, rowvar=False), C, atol=0.15 * np.abs(C).max())


def test_prior_fixed_parameters_and_gauge():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(20, 3))
    H = A.T @ A
    w = np.array([0.0, 2.0, 0.0])
    np.testing.assert_allclose(parameter_covariance(H, prior=w), np.linalg.inv(H + np.diag(w * w)))
    C = parameter_covariance(H, free=[True, False, True])
    assert (C[1] == 0).all() and (C[:, 1] == 0).all()
    np.testing.assert_allclose(C[np.ix_([0, 2], [0, 2])], np.linalg.inv(H[np.ix_([0, 2], [0, 2])]))
    # residuals that see only x0 - x1 (a translation gauge along (1, 1)): projecting it out gives the minimum-
    # norm covariance, the pseudo-inverse
    B = rng.normal(size=(10, 1)) @ np.array([[1.0, -1.0]])
    Hg = B.T @ B
    np.testing.assert_allclose(parameter_covariance(Hg, gauge=np.array([[1.0], [1.0]])), np.linalg.pinv(Hg),
                               rtol=1e-8)
    # without fixing it, the undetermined direction has a huge variance
    assert np.linalg.eigvalsh(parameter_covariance(Hg)).max() > 1e8


def test_schur_complement_equals_the_marginal_of_the_full_inverse():
    rng = np.random.default_rng(2)
    T, p, l = 4, 3, 2
    J = rng.normal(size=(T, 8, p + T * l)) * 0
    for t in range(T):  # sample t sees the globals and its own locals only
        J[t, :, :p] = rng.normal(size=(8, p))
        J[t, :, p + t * l:p + (t + 1) * l] = rng.normal(size=(8, l))
    H = normal_matrix(J)
    full = np.linalg.inv(H)[:p, :p]
    H_gl = np.stack([H[:p, p + t * l:p + (t + 1) * l] for t in range(T)])
    H_ll = np.stack([H[p + t * l:p + (t + 1) * l, p + t * l:p + (t + 1) * l] for t in range(T)])
    np.testing.assert_allclose(schur_covariance(H[:p, :p], H_gl, H_ll), full, rtol=1e-9)


def test_prediction_std_is_the_propagated_covariance():
    C = np.diag([4.0, 1.0])
    J = np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 2.0], [0.0, 0.0]]])  # (2 points, 2 coords, 2 params)
    np.testing.assert_allclose(prediction_std(J, C), [np.sqrt(2.5), np.sqrt(2.0)])
    with pytest.raises(Exception, match="shape"):
        normal_matrix(np.zeros((3, 4)))
