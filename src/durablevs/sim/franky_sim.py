"""franky-sim (a MuJoCo Franka FR3 speaking the libfranka network protocol) as a child process on loopback.

``FrankySim`` starts ``franky_sim.run_server`` in its own process group, reads the loopback address it bound
(a 127.x.y.z address it picks, ports 1337/1338 as on a real arm) from its output, and stops it on ``close``
(SIGINT, then SIGTERM, then SIGKILL), on leaving a ``with`` block for any reason (an error, Ctrl-C), and, on
Linux, when the parent process dies (PR_SET_PDEATHSIG). ``gone`` tells whether the process has exited and
been reaped.
"""

from __future__ import annotations

import importlib.util
import os
import re
import signal
import subprocess
import sys
import threading
import time

from durablevs.core.errors import DVSError

ADDRESS_LINE = re.compile(r"using '([0-9.]+)' as the robot IP address")


def die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # not Linux: the with-block teardown still applies
        pass


class FrankySim:
    """A franky-sim server process. ``host`` is its loopback address once started.

    hostname: bind this loopback address instead of the first free one. timeout: seconds to wait for the
    address line. simulator: franky-sim's backend ("mujoco").
    """

    def __init__(self, hostname: str | None = None, timeout: float = 60.0, simulator: str = "mujoco"):
        self.hostname = hostname
        self.timeout = float(timeout)
        self.simulator = simulator
        self.proc: subprocess.Popen | None = None
        self.host: str | None = None
        self.lines: list[str] = []
        self._reader: threading.Thread | None = None
        self._found = threading.Event()

    def start(self) -> FrankySim:
        if importlib.util.find_spec("franky_sim") is None:  # the server runs in a child process: no import here
            raise DVSError("the Franka simulator needs franky-sim: pip install 'durablevs[dev]' (or franky-sim)")
        cmd = [sys.executable, "-u", "-c", "from franky_sim.run_server import main; main()", "-s", self.simulator]
        if self.hostname:
            cmd += ["--hostname", self.hostname]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True, preexec_fn=die_with_parent)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        t_end = time.monotonic() + self.timeout
        while not self._found.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > t_end:
                tail = " | ".join(self.lines[-3:]) or "no output"
                self.close()
                raise DVSError(f"franky-sim did not start (within {self.timeout:.0f} s): {tail}")
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip()
            self.lines = (self.lines + [line])[-50:]
            m = ADDRESS_LINE.search(line)
            if m and self.host is None:
                self.host = m.group(1)
                self._found.set()

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def gone(self) -> bool:
        """True once the server process has exited and been reaped (or never started)."""
        if self.proc is None:
            return True
        if self.proc.poll() is None:
            return False
        try:
            os.kill(self.proc.pid, 0)
        except ProcessLookupError:
            return True
        return False

    def close(self) -> None:
        """Stop the server (its whole process group) and wait for it."""
        p = self.proc
        if p is None:
            return
        for sig, wait in ((signal.SIGINT, 10.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if p.poll() is not None:
                break
            try:
                os.killpg(p.pid, sig)
            except ProcessLookupError:
                break
            try:
                p.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        if p.poll() is None:
            p.wait()
        if self._reader is not None:
            self._reader.join(2.0)
        if p.stdout is not None:
            p.stdout.close()

    def __enter__(self) -> FrankySim:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


class TwinRig:
    """Cameras for a simulated arm: a PyBullet cell posed at the joints the robot reports, rendered, detected.

    robot: anything with ``read_joints()`` (a ``SafeRobot`` over franky). pb: a ``PyBulletCell`` with the same
    joints (the PyBullet Panda for franky-sim's FR3). A ``CameraRig``; ``last_timestamps`` (c,) as a real rig, and
    ``last_joints`` (n,): the joints the images were rendered at (the collector stores these, since the
    simulated arm keeps creeping by a fraction of a milliradian after a motion).
    """

    def __init__(self, robot, pb):
        self.robot = robot
        self.pb = pb
        self.last_timestamps: list | None = None
        self.last_joints = None

    def observe(self):
        self.last_joints = self.robot.read_joints()
        self.pb.command_joints(self.last_joints)
        pix = self.pb.observe()
        self.last_timestamps = [time.time()] * int(pix.shape[0])
        return pix

    @property
    def last_images(self):
        return self.pb.last_images

    def close(self) -> None:
        self.pb.close()
