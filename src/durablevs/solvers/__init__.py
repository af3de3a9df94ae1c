"""Least-squares machinery shared by learning, inference, servoing and online recalibration."""

from durablevs.solvers.lm import LMResult, Var, levenberg_marquardt
from durablevs.solvers.robust import RobustKernel

__all__ = ["LMResult", "Var", "levenberg_marquardt", "RobustKernel"]
from durablevs.solvers.lbfgs import lbfgs_minimize  # noqa: E402
from durablevs.solvers.numpy_lm import levenberg_marquardt_np, levenberg_marquardt_single  # noqa: E402

__all__ += ["lbfgs_minimize", "levenberg_marquardt_np", "levenberg_marquardt_single"]
