"""durablevs: calibration-free visual servoing by learning a structured generative model (DURableVS).

joints q (T, n) -> Kinematics -> T_world_ee -> FeatureStructure -> p_world -> Cameras -> uv (T, c, m, 2)
"""

import durablevs.baselines  # noqa: F401  (registers the neural model kinds with io.model_file)
from durablevs.io.dataset import Dataset, load_dataset
from durablevs.core.errors import DVSError
from durablevs.core.model import Cameras, DVSModel, FeatureStructure, Kinematics

__version__ = "0.1.0"
__all__ = ["Dataset", "load_dataset", "DVSError", "DVSModel", "Kinematics", "FeatureStructure", "Cameras"]
