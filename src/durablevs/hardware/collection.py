"""Data collection by random joint actions around a home configuration, for any ``durablevs.hardware.interfaces.Cell``.

Index letters: T samples, n joints, c cameras, m features.

Each sample draws joints uniformly in ``home +- spread`` (clipped to the joint limits), moves there,
observes, and keeps the sample unless it fails ``accept`` (default: at least one feature seen by some
camera; "markers lost in all cameras" samples are redrawn). The joint *actions* are the differences of
consecutive samples, which is what a perfect position controller executes. The same random numbers are
drawn for the same seed, so a deterministic cell gives the same dataset.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from durablevs.core.errors import DVSError


@dataclass
class Collected:
    """Result of ``collect``: ``joints`` (T, n), ``pixels`` (T, c, m, 2), ``actions`` (T-1, n), ``rejected``."""

    joints: np.ndarray
    pixels: np.ndarray
    actions: np.ndarray
    rejected: int


def any_feature_seen(q: np.ndarray, pixels: np.ndarray) -> bool:
    """Default acceptance: some feature is observed in some camera."""
    return bool(np.isfinite(pixels).all(-1).any())


def collect(cell, samples: int, *, home=None, spread=0.3, seed: int = 0, accept: Callable | None = None,
            on_sample: Callable | None = None, max_tries: int = 200, progress: Callable | None = None) -> Collected:
    """Collect ``samples`` observations by random joint actions.

    cell: a ``durablevs.hardware.interfaces.Cell`` (``n_joints``, ``command_joints``, ``read_joints``, ``observe``,
        optional ``joint_limits`` (n, 2)).
    home: (n,) centre of the actions (default ``cell.home`` if the cell has one, else its current joints).
    spread: scalar or (n,) half-width of the uniform joint distribution, radians.
    accept: ``accept(q, pixels) -> bool``; rejected draws are replaced (at most ``max_tries`` draws per sample).
    on_sample: ``on_sample(t, q, pixels)`` called for every kept sample (to save images, true geometry ...).
    progress: ``progress(done, total, rejected)``, e.g. ``progress_printer("collect")``.
    """
    T = int(samples)
    if T < 1:
        raise DVSError(f"samples must be >= 1, found {samples}")
    n = int(cell.n_joints)
    if home is None:
        home = getattr(cell, "home", None)
    if home is None:
        home = cell.read_joints()
    if home is None:
        raise DVSError("no home configuration: pass home=(n,) joints (the robot has no encoders to read it from)")
    home = np.asarray(home, dtype=np.float64).reshape(-1)
    if home.shape != (n,):
        raise DVSError(f"home must have shape ({n},), found {home.shape}")
    spread = np.broadcast_to(np.asarray(spread, dtype=np.float64), (n,))
    lim = getattr(cell, "joint_limits", None)
    if lim is None:
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    else:
        lo, hi = np.asarray(lim)[:, 0], np.asarray(lim)[:, 1]
    accept = accept or any_feature_seen
    rng = np.random.default_rng(int(seed))

    joints, pixels = [], []
    rejected = 0
    if progress:
        progress(0, T, 0)
    for t in range(T):
        for _ in range(int(max_tries)):
            q = np.clip(home + rng.uniform(-1.0, 1.0, n) * spread, lo, hi)
            cell.command_joints(q)
            pix = np.asarray(cell.observe(), dtype=np.float64)
            if accept(q, pix):
                break
            rejected += 1
        else:
            raise DVSError(f"sample {t}: {max_tries} random actions in a row lost every marker in every camera; "
                           "reduce the spread or move the cameras")
        q_read = cell.read_joints()
        q_kept = q if q_read is None else np.asarray(q_read, dtype=np.float64).reshape(n)
        joints.append(q_kept)
        pixels.append(pix)
        if on_sample:
            on_sample(t, q_kept, pix)
        if progress:
            progress(t + 1, T, rejected)
    J = np.stack(joints)
    return Collected(J, np.stack(pixels), np.diff(J, axis=0), rejected)


def progress_printer(label: str, stream=None) -> Callable:
    """A ``progress(done, total, rejected)`` callback keeping one line up to date on stderr.

    On a terminal the line is redrawn in place; in a log (not a tty) it is printed at 0, 25, 50, 75, 100%.
    """
    stream = stream or sys.stderr
    tty = bool(getattr(stream, "isatty", lambda: False)())
    last = [-1]

    def update(done: int, total: int, rejected: int = 0) -> None:
        width = 24
        filled = int(width * done / max(total, 1))
        line = f"{label}: [{'#' * filled}{'.' * (width - filled)}] {done}/{total} samples, {rejected} redrawn"
        if tty:
            stream.write("\r" + line + ("\n" if done >= total else ""))
        else:
            quarter = 4 * done // max(total, 1)
            if quarter <= last[0]:
                return
            last[0] = quarter
            stream.write(line + "\n")
        stream.flush()

    return update
