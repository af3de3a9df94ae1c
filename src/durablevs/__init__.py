"""durablevs: calibration-free visual servoing by learning a structured generative model (DURableVS).

Data flows one way through the model::

    joints q (T, n) -> kinematics -> T_world_ee (T, 4, 4) -> feature structure -> p_world (T, m, 3)
                    -> cameras (pinhole) -> uv (T, c, m, 2)

Index letters used throughout: T samples (or targets), n joints, m features (4 per marker), c cameras.

The curated API (each solver returns a typed result that says whether it explains the data)::

    import durablevs as dvs
    ds = dvs.load_dataset("train.npz")           # Dataset
    res = dvs.learn(ds)                          # LearnResult (.model)
    dvs.save_model(res.model, "model.json")
    model = dvs.load_model("model.json")         # DVSModel
    pose = dvs.infer_pose(model, uv)             # PoseResult
    sol = dvs.infer_joints(model, uv, q0=q)      # JointsResult
    trk = dvs.track_joints(model, pixels, actions)  # TrackResult
    out = dvs.servo(cell, target_uv, controller, config)  # ServoResult
    learner = dvs.OnlineLearner(model)

Names are resolved on first use (PEP 562), so ``import durablevs`` (and the ``dvs`` command's argument parsing)
does not import torch until a name that needs it is touched.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# public name -> the module that defines it
_API = {
    "DVSError": "durablevs.core.errors",
    "DVSModel": "durablevs.core.model",
    "Dataset": "durablevs.io.dataset",
    "load_dataset": "durablevs.io.dataset",
    "load_model": "durablevs.io.model_file",
    "save_model": "durablevs.io.model_file",
    "learn": "durablevs.learning.learn",
    "LearnResult": "durablevs.learning.learn",
    "infer_pose": "durablevs.inference.pose",
    "PoseResult": "durablevs.inference.pose",
    "infer_joints": "durablevs.inference.joints",
    "infer_joints_from_pose": "durablevs.inference.joints",
    "JointsResult": "durablevs.inference.joints",
    "track_joints": "durablevs.inference.tracking",
    "TrackResult": "durablevs.inference.tracking",
    "servo": "durablevs.control.loop",
    "ServoConfig": "durablevs.control.loop",
    "ServoResult": "durablevs.control.loop",
    "OnlineLearner": "durablevs.online",
    "ChangeEvent": "durablevs.online",
    "Robot": "durablevs.hardware.interfaces",
    "CameraRig": "durablevs.hardware.interfaces",
    "Cell": "durablevs.hardware.interfaces",
}

__all__ = [
    "CameraRig",
    "Cell",
    "ChangeEvent",
    "DVSError",
    "DVSModel",
    "Dataset",
    "JointsResult",
    "LearnResult",
    "OnlineLearner",
    "PoseResult",
    "Robot",
    "ServoConfig",
    "ServoResult",
    "TrackResult",
    "infer_joints",
    "infer_joints_from_pose",
    "infer_pose",
    "learn",
    "load_dataset",
    "load_model",
    "save_model",
    "servo",
    "track_joints",
    "__version__",
]


def __getattr__(name: str):
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
        globals()[name] = value  # resolved once
        return value
    raise AttributeError(f"module 'durablevs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from durablevs.control.loop import ServoConfig, ServoResult, servo
    from durablevs.core.errors import DVSError
    from durablevs.core.model import DVSModel
    from durablevs.hardware.interfaces import CameraRig, Cell, Robot
    from durablevs.inference.joints import JointsResult, infer_joints, infer_joints_from_pose
    from durablevs.inference.pose import PoseResult, infer_pose
    from durablevs.inference.tracking import TrackResult, track_joints
    from durablevs.io.dataset import Dataset, load_dataset
    from durablevs.io.model_file import load_model, save_model
    from durablevs.learning.learn import LearnResult, learn
    from durablevs.online import ChangeEvent, OnlineLearner
