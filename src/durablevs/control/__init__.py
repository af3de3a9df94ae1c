"""Closed-loop visual servoing on any ``durablevs.hardware.interfaces.Cell``.

``servo(cell, target_uv, controller, config) -> ServoResult`` (``durablevs.control.loop``) drives one of
``DVSInference`` / ``DVSGradient`` (the learned model's laws, ``durablevs.control.laws``) or ``CalibratedIBVS``
(the calibrated baseline, ``durablevs.control.ibvs``; for wrist cameras ``EyeInHandIBVS``,
``durablevs.control.ibvs_hand``). Simulated cells for it are in ``durablevs.sim.servo_cell``.
"""

from durablevs.control.ibvs import CalibratedIBVS
from durablevs.control.ibvs_hand import EyeInHandIBVS, MountedCalibration
from durablevs.control.laws import DVSGradient, DVSInference
from durablevs.control.loop import ServoConfig, ServoResult, servo

__all__ = ["servo", "ServoConfig", "ServoResult", "DVSInference", "DVSGradient", "CalibratedIBVS", "EyeInHandIBVS",
           "MountedCalibration"]
