"""From command-line strings to hardware: ``franka://HOST``, ``ur://HOST``, ``xarm://HOST`` and ``opencv:0,opencv:2``.

``DRIVERS`` maps a URL scheme to a factory ``make(host, **options) -> Driver``; a program (or a test) may add
its own. The vendor SDKs are imported by the factories, when a robot is opened.
"""

from __future__ import annotations

from collections.abc import Callable

from durablevs.core.errors import DVSError
from durablevs.hardware.franka import FrankaDriver
from durablevs.hardware.interfaces import OpenCVCameraRig
from durablevs.hardware.ur import URDriver
from durablevs.hardware.xarm import XArmDriver

DRIVERS: dict[str, Callable] = {
    "franka": FrankaDriver,
    "ur": URDriver,
    "xarm": XArmDriver,
}
ROBOT_FORMS = "franka://HOST, ur://HOST or xarm://HOST"


def parse_robot_url(url: str) -> tuple[str, str]:
    """'scheme://host' -> (scheme, host); DVSError (one line) for anything else."""
    scheme, sep, host = str(url).partition("://")
    if not sep or not host or "/" in host:
        raise DVSError(f"--robot must be {ROBOT_FORMS}, found '{url}'")
    if scheme not in DRIVERS:
        raise DVSError(f"--robot scheme '{scheme}' is unknown; expected {ROBOT_FORMS}")
    return scheme, host


def open_driver(url: str, **options):
    """The vendor driver for ``url`` (see ``DRIVERS``); options go to its constructor."""
    scheme, host = parse_robot_url(url)
    return DRIVERS[scheme](host, **options)


def parse_camera_spec(spec: str) -> list:
    """'opencv:0,opencv:2' -> [0, 2]; a non-numeric device ('opencv:/dev/video4', a file, a URL) stays a string."""
    devices: list = []
    for part in str(spec).split(","):
        kind, sep, dev = part.strip().partition(":")
        if kind != "opencv" or not sep or not dev:
            raise DVSError(f"--camera must be opencv:DEVICE[,opencv:DEVICE...] (e.g. opencv:0,opencv:2), "
                           f"found '{spec}'")
        devices.append(int(dev) if dev.isdigit() else dev)
    return devices


def open_cameras(spec: str, marker_ids, flush: int = 2) -> OpenCVCameraRig:
    """The OpenCV camera rig of a ``--camera`` spec reporting ``marker_ids`` (flush: frames dropped per sample)."""
    return OpenCVCameraRig(parse_camera_spec(spec), marker_ids, flush=flush)
