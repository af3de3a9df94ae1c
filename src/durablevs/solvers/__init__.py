"""Least-squares machinery shared by learning, inference, servoing and online recalibration."""

from .lm import LMResult, Var, levenberg_marquardt
from .robust import RobustKernel

__all__ = ["LMResult", "Var", "levenberg_marquardt", "RobustKernel"]
from .lbfgs import lbfgs_minimize  # noqa: E402

__all__ += ["lbfgs_minimize"]
