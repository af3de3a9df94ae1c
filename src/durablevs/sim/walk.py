"""Random-walk data from a synthetic cell, with an imperfect joint controller: for learning from joint deltas.

Index letters: T samples, n joints, c cameras, m features.

The robot is commanded by joint deltas (actions). The controller only knows what it commanded, so its
belief of the joints is the integral of the actions, ``q_cmd(t) = q(0) + sum_{s<t} a(s)``; the robot executes
each action with a Gaussian error, ``q(t+1) = q(t) + a(t) + N(0, action_noise^2)`` per joint, so the actual
joints drift from the belief like a random walk. Actions are random steps (``step`` x the robot's joint
spread, per joint) with a weak pull back towards home, kept inside the spread box around home; an action
whose executed configuration would show fewer than ``min_features`` features in every camera is drawn again
(the cell "keeps the markers in view").
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.dataset import Dataset
from durablevs.sim.synthetic import SyntheticCell


def random_walk_joints(cell: SyntheticCell, T: int, rng, action_noise: float = 0.002, step: float = 0.7,
                       pull: float = 0.15, min_features: int = 4, q0: np.ndarray | None = None):
    """Returns (q (T, n) actual joints, actions (T-1, n) commanded deltas)."""
    spec = cell.robot
    lo, hi = spec.home - spec.spread, spec.home + spec.spread
    q = np.empty((T, cell.n))
    q[0] = cell.sample_joints(1, rng)[0] if q0 is None else np.asarray(q0, float)
    belief = q[0].copy()
    actions = np.empty((T - 1, cell.n))

    def visible(qq):
        return np.isfinite(cell.render(qq[None])[0]).all(-1).sum(-1).max() >= min_features

    for t in range(T - 1):
        for _try in range(200):
            a = rng.normal(0.0, step, cell.n) * spec.spread + pull * (spec.home - belief)
            target = np.clip(belief + a, lo, hi)
            a = target - belief
            q_next = q[t] + a + rng.normal(0.0, action_noise, cell.n)
            if visible(q_next):
                break
        else:
            raise DVSError(f"random walk of {spec.name}: no action keeps the markers in view after 200 draws "
                           f"at step {t}")
        actions[t] = a
        q[t + 1] = q_next
        belief = belief + a
    return q, actions


def walk_dataset(cell: SyntheticCell, T: int, seed: int, noise: float = 0.4, action_noise: float = 0.002,
                 step: float = 0.7, keep_joints: bool = False) -> Dataset:
    """A dataset with ``actions`` (T-1, n) and pixels; the actual joints are kept in ``extra['true_joints']``
    (and as ``joints`` only if ``keep_joints``), so that learning has to infer them."""
    rng = np.random.default_rng(seed)
    q, actions = random_walk_joints(cell, T, rng, action_noise, step)
    px = cell.render(q, rng, noise)
    extra = {"true_joints": q, "true_pixels": cell.render(q), "noise_sigma": np.array(noise),
             "action_noise": np.array(action_noise)}
    return Dataset(q if keep_joints else None, px, cell.image_size.copy(), cell.K_nominal.copy(), actions, extra)
