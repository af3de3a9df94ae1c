"""How robots and cameras plug into durablevs: simulated cells, PyBullet cells and real hardware alike.

Index letters: n joints, c cameras, m features (4 per ArUco marker, ordered by marker id then corner).

Everything that collects data or servos talks to a ``Cell``: something with the ``Robot`` methods (move,
and read back the joints if it has encoders) and the ``CameraRig`` method ``observe`` (pixels of every
feature in every camera, NaN where not seen). ``durablevs.sim.pybullet.cell.PyBulletCell`` is one; for real
hardware, wrap your arm's driver in a few lines and use ``OpenCVCameraRig`` for the cameras::

    import numpy as np
    from durablevs.hardware.interfaces import Cell, OpenCVCameraRig

    class MyArm:                                  # satisfies durablevs.hardware.interfaces.Robot
        n_joints = 6
        joint_limits = np.array([[-3.1, 3.1]] * 6)

        def __init__(self, driver):
            self.driver = driver                  # e.g. an RTDE / ROS / vendor-SDK client

        def read_joints(self):                    # None if the arm has no encoders
            return np.asarray(self.driver.get_joint_positions(), dtype=float)

        def command_joints(self, q):              # block until the arm has settled
            self.driver.move_joints(list(q), wait=True)

    cell = Cell(MyArm(driver), OpenCVCameraRig([0, 1], marker_ids=[0, 1, 2]))
    pixels = cell.observe()                       # (2, 12, 2)

``examples/real_robot.py`` runs this end to end with an in-file fake arm and fake cameras (no hardware).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from durablevs.core.errors import DVSError
from durablevs.io.camera_info import read_camera_info
from durablevs.vision.markers import DEFAULT_DICTIONARY, detect_markers, make_detector


@runtime_checkable
class Robot(Protocol):
    """A position-controlled arm.

    ``joint_limits`` (n, 2) [lower, upper] is optional (``getattr(robot, "joint_limits", None)``).
    """

    n_joints: int

    def read_joints(self) -> np.ndarray | None:
        """(n,) measured joint positions in radians, or None when the robot has no encoders."""
        ...

    def command_joints(self, q: np.ndarray) -> None:
        """Move to joint positions q (n,) and return once the arm is still (images are taken after)."""
        ...


@runtime_checkable
class CameraRig(Protocol):
    """c cameras watching m features."""

    def observe(self) -> np.ndarray:
        """(c, m, 2) float64 pixel coordinates (OpenCV convention), NaN (both coordinates) where not seen."""
        ...


class Cell:
    """A robot and a camera rig used together: the object data collection and servoing talk to."""

    def __init__(self, robot: Robot, cameras: CameraRig):
        for name in ("n_joints", "read_joints", "command_joints"):
            if not hasattr(robot, name):
                raise DVSError(f"robot {type(robot).__name__} has no '{name}'; see durablevs.hardware.interfaces.Robot")
        if not hasattr(cameras, "observe"):
            raise DVSError(f"camera rig {type(cameras).__name__} has no 'observe'; "
                           "see durablevs.hardware.interfaces.CameraRig")
        self.robot = robot
        self.cameras = cameras

    @property
    def n_joints(self) -> int:
        return int(self.robot.n_joints)

    @property
    def joint_limits(self):
        return getattr(self.robot, "joint_limits", None)

    def read_joints(self):
        return self.robot.read_joints()

    def command_joints(self, q) -> None:
        self.robot.command_joints(np.asarray(q, dtype=np.float64))

    def observe(self) -> np.ndarray:
        return np.asarray(self.cameras.observe(), dtype=np.float64)

    def close(self) -> None:
        for part in (self.cameras, self.robot):
            close = getattr(part, "close", None)
            if callable(close):
                close()


class OpenCVCameraRig:
    """Real cameras read with ``cv2.VideoCapture``, markers found with the shared detector.

    camera_info: optional, one ROS camera_info YAML path (or None) per camera: its intrinsics and distortion
        become the nominal ``intrinsics`` (c, 4), ``distortion`` (c, 8) and ``image_size`` (c, 2) attributes
        (None where no camera has one; a camera without a file gets NaN intrinsics and zero distortion), which
        a dataset records as its prior (keys ``intrinsics``, ``distortion``, ``image_size``). The images are
        never undistorted: the learned model holds each camera's distortion and the detections are of the raw
        image, as the model predicts them.

    devices: one entry per camera: a device index (0, 1, ...), a file / URL / GStreamer string for
        ``cv2.VideoCapture``, or an already opened object with ``read() -> (ok, image)`` (used as is).
    marker_ids: the K marker ids to report, in feature order (m = 4K).
    dictionary: the ArUco dictionary the markers were printed from.
    flush: frames grabbed and dropped before each observation, so that the image is taken after the robot
        stopped rather than read from a driver's buffer.
    """

    def __init__(self, devices: Sequence, marker_ids: Sequence[int], dictionary: str = DEFAULT_DICTIONARY,
                 flush: int = 0, camera_info: Sequence | None = None):
        import cv2

        if len(devices) < 1:
            raise DVSError("OpenCVCameraRig needs at least one camera device")
        self.intrinsics = self.distortion = self.image_size = None
        if camera_info is not None:
            if len(camera_info) != len(devices):
                raise DVSError(f"camera_info must have one path (or None) per camera: {len(devices)}, found "
                               f"{len(camera_info)}")
            infos = [None if p is None else read_camera_info(p) for p in camera_info]
            if any(i is not None for i in infos):
                self.intrinsics = np.array([i["intrinsics"] if i else np.full(4, np.nan) for i in infos])
                self.distortion = np.array([np.r_[i["distortion"], np.zeros(8 - i["distortion"].size)] if i
                                            else np.zeros(8) for i in infos])
                sizes = [None if i is None else i["image_size"] for i in infos]
                if all(sz is not None for sz in sizes):
                    self.image_size = np.array(sizes)
        if len(marker_ids) < 1:
            raise DVSError("OpenCVCameraRig needs at least one marker id")
        self.marker_ids = [int(i) for i in marker_ids]
        self._detector = make_detector(dictionary)
        self.flush = int(flush)
        self._captures, self._owned = [], []
        for dev in devices:
            if hasattr(dev, "read"):
                self._captures.append(dev)
                continue
            cap = cv2.VideoCapture(dev)
            if not cap.isOpened():
                self.close()
                raise DVSError(f"camera '{dev}' could not be opened by cv2.VideoCapture (check the index or path)")
            self._captures.append(cap)
            self._owned.append(cap)
        self.last_images: list | None = None
        self.last_timestamps: list | None = None

    @property
    def n_cameras(self) -> int:
        return len(self._captures)

    def read_images(self) -> list:
        """One image per camera (grabbed one after the other). Raises DVSError if a camera gives no frame."""
        images, stamps = [], []
        for i, cap in enumerate(self._captures):
            for _ in range(self.flush):
                cap.read()
            ok, img = cap.read()
            stamps.append(time.time())
            if not ok or img is None:
                raise DVSError(f"camera {i} returned no frame")
            images.append(img)
        self.last_images = images
        self.last_timestamps = stamps  # (c,) seconds (time.time()) at which each image was read
        return images

    def detect(self, images) -> np.ndarray:
        """Images (one per camera) -> (c, m, 2) detected corners, NaN where not found."""
        return np.stack([detect_markers(im, self.marker_ids, self._detector) for im in images])

    def observe(self) -> np.ndarray:
        return self.detect(self.read_images())

    def close(self) -> None:
        for cap in self._owned:
            cap.release()
        self._owned = []
