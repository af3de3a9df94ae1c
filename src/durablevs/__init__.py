"""durablevs: calibration-free visual servoing by learning a structured generative model (DURableVS).

joints q (T, n) -> Kinematics -> T_world_ee -> FeatureStructure -> p_world -> Cameras -> uv (T, c, m, 2)

The names below load on first use (PEP 562), so that ``import durablevs.cli`` (the ``dvs`` command's parser)
imports neither numpy nor torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

_EXPORTS = {  # public name -> the module that defines it
    "Dataset": "durablevs.io.dataset",
    "load_dataset": "durablevs.io.dataset",
    "DVSError": "durablevs.core.errors",
    "DVSModel": "durablevs.core.model",
    "Kinematics": "durablevs.core.model",
    "FeatureStructure": "durablevs.core.model",
    "Cameras": "durablevs.core.model",
}
__all__ = ["Dataset", "load_dataset", "DVSError", "DVSModel", "Kinematics", "FeatureStructure", "Cameras"]
assert set(__all__) == set(_EXPORTS)

if TYPE_CHECKING:
    from durablevs.core.errors import DVSError
    from durablevs.core.model import Cameras, DVSModel, FeatureStructure, Kinematics
    from durablevs.io.dataset import Dataset, load_dataset


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'durablevs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
