"""Markers that are bodies of their own in the PyBullet world (a board on the table, a block, a fixture) rather
than faces of the end-effector cube: the marker geometry a ``PyBulletCell`` subclass reports for them.

A subclass mixes ``WorldMarkers`` in before ``PyBulletCell`` and provides ``T_world_marker() -> (K, 4, 4)`` (each
marker's frame, z out of its face), ``_corners_local`` (4, 3) (the printed corners in that frame, ArUco order) and
``_quad_half`` (half the side of the quad that carries the texture).
"""

from __future__ import annotations

import numpy as np


class WorldMarkers:
    """The marker-geometry queries of a cell whose markers are world bodies (``T_world_marker`` (K, 4, 4))."""

    _corners_local: np.ndarray
    _quad_half: float

    def T_world_marker(self) -> np.ndarray:  # pragma: no cover - provided by the cell
        raise NotImplementedError

    def marker_corners_world(self, q=None) -> np.ndarray:
        """(K * 4, 3) corners in the world; with joints q the end-effector cube's (the base cell's)."""
        if q is not None:
            return super().marker_corners_world(q)  # type: ignore[misc]  # the PyBulletCell after this mixin
        T = self.T_world_marker()
        return (np.einsum("kij,lj->kli", T[:, :3, :3], self._corners_local) + T[:, None, :3, 3]).reshape(-1, 3)

    def marker_normals_world(self) -> np.ndarray:
        """(K, 3) outward normals (the marker frames' -z)."""
        return -self.T_world_marker()[:, :3, 2]

    def _marker_quads_world(self) -> np.ndarray:
        h = self._quad_half
        local = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        T = self.T_world_marker()
        return (np.einsum("kij,lj->kli", T[:, :3, :3], local) + T[:, None, :3, 3]).reshape(-1, 3)
