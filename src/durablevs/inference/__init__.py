"""Inference under a learned model: pose from image (``pose``), joints from pose / image (``joints``; the torch
reference paths in ``reference``), tracking over a sequence (``tracking``), typed results (``results``)."""

from durablevs.inference.joints import infer_joints, infer_joints_from_pose
from durablevs.inference.pose import infer_pose
from durablevs.inference.results import JointsResult, PoseResult
from durablevs.inference.tracking import TrackResult, track_joints

__all__ = ["infer_pose", "infer_joints", "infer_joints_from_pose", "track_joints", "PoseResult", "JointsResult",
           "TrackResult"]
