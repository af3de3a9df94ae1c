"""se3_log_np (vectorised) against the per-sample loop it replaced."""

import numpy as np
from scipy.spatial.transform import Rotation

from durablevs.learning.poe import se3_log_np


def _se3_log_loop(T):
    R = T[..., :3, :3].reshape(-1, 3, 3)
    t = T[..., :3, 3].reshape(-1, 3)
    w = Rotation.from_matrix(R).as_rotvec()
    out = np.zeros((len(R), 6))
    for k in range(len(R)):
        th = np.linalg.norm(w[k])
        W = np.array([[0, -w[k, 2], w[k, 1]], [w[k, 2], 0, -w[k, 0]], [-w[k, 1], w[k, 0], 0]])
        if th < 1e-8:
            Vinv = np.eye(3) - 0.5 * W
        else:
            a = th / 2 / np.tan(th / 2)
            Vinv = np.eye(3) - 0.5 * W + (1 - a) / th**2 * (W @ W)
        out[k, :3] = Vinv @ t[k]
        out[k, 3:] = w[k]
    return out.reshape(T.shape[:-2] + (6,))


def test_se3_log_matches_the_loop_on_random_near_identity_and_near_half_turn_rotations():
    rng = np.random.default_rng(0)
    Rs = [Rotation.random(64, random_state=1).as_matrix()]
    for th in (0.0, 1e-12, 1e-9, 2e-8, 1e-6, np.pi - 1e-4, np.pi - 1e-7, np.pi):
        ax = rng.normal(size=(6, 3))
        ax /= np.linalg.norm(ax, axis=1, keepdims=True)
        Rs.append(Rotation.from_rotvec(ax * th).as_matrix())
    R = np.concatenate(Rs)
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(size=(len(R), 3))
    assert np.abs(se3_log_np(T) - _se3_log_loop(T)).max() < 1e-12
    assert np.abs(se3_log_np(T[3]) - _se3_log_loop(T[3])).max() < 1e-12  # a single (4, 4)
    Tb = T[:8 * 14].reshape(8, 14, 4, 4)
    assert se3_log_np(Tb).shape == (8, 14, 6)
    assert np.abs(se3_log_np(Tb) - _se3_log_loop(Tb)).max() < 1e-12
