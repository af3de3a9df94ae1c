"""Robust kernels applied per 2-D residual (one pixel observation), by iteratively reweighted least squares."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class RobustKernel:
    """``kind`` is "l2", "huber" or "cauchy"; ``scale`` in residual units (pixels).

    ``rho(e)`` is scaled so that rho(e) = e^2 for small e; ``weight(e) = rho'(e) / (2 e)``.
    """

    kind: str = "l2"
    scale: float = 1.0

    def rho(self, e: torch.Tensor) -> torch.Tensor:
        s = self.scale
        if self.kind == "l2":
            return e * e
        if self.kind == "huber":
            return torch.where(e <= s, e * e, 2 * s * e - s * s)
        if self.kind == "cauchy":
            return s * s * torch.log1p((e / s) ** 2)
        raise ValueError(f"unknown robust kernel {self.kind!r}; expected l2, huber or cauchy")

    def weight(self, e: torch.Tensor) -> torch.Tensor:
        s = self.scale
        if self.kind == "l2":
            return torch.ones_like(e)
        if self.kind == "huber":
            return torch.where(e <= s, torch.ones_like(e), s / e.clamp_min(1e-300))
        if self.kind == "cauchy":
            return 1.0 / (1.0 + (e / s) ** 2)
        raise ValueError(f"unknown robust kernel {self.kind!r}; expected l2, huber or cauchy")
