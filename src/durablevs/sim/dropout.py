"""Camera dropout for servo evaluations (issue 16, item 4): a cell wrapper whose camera returns no image.

Index letters: n joints, m features, c cameras.
"""

from __future__ import annotations

import numpy as np

from durablevs.core.errors import DVSError


class DarkCamera:
    """Wraps a cell (``n_joints``, ``read_joints``, ``command_joints``, ``observe``; ``joint_limits`` and
    ``true_pixels`` passed through): ``observe()`` returns NaN for camera ``camera`` (all its features) at the
    observations ``start`` .. ``start + steps - 1`` (counted from 0, the loop's first observation), as a camera
    that delivered no frame, or a marker set that left its view, would."""

    def __init__(self, cell, camera: int, start: int, steps: int):
        if steps < 0 or start < 0:
            raise DVSError(f"DarkCamera: start and steps must be >= 0, found {start}, {steps}")
        self.cell = cell
        self.camera = int(camera)
        self.start = int(start)
        self.steps = int(steps)
        self.observations = 0
        self.n_joints = cell.n_joints
        if hasattr(cell, "joint_limits"):
            self.joint_limits = cell.joint_limits

    def read_joints(self):
        return self.cell.read_joints()

    def command_joints(self, q) -> None:
        self.cell.command_joints(q)

    def observe(self) -> np.ndarray:
        """(c, m, 2) pixels; camera ``camera`` all NaN while dark."""
        obs = np.array(self.cell.observe(), dtype=np.float64)
        k = self.observations
        self.observations += 1
        if self.start <= k < self.start + self.steps:
            if not 0 <= self.camera < obs.shape[0]:
                raise DVSError(f"DarkCamera: camera {self.camera} not in 0..{obs.shape[0] - 1}")
            obs[self.camera] = np.nan
        return obs

    def true_pixels(self, *args, **kwargs) -> np.ndarray:
        return self.cell.true_pixels(*args, **kwargs)
