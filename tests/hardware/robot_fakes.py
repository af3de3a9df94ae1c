"""Stand-ins for vendor drivers and camera rigs (no hardware, no SDK)."""

import numpy as np


class FakeDriver:
    """A driver whose joints go exactly where commanded; records every move and call."""

    def __init__(self, n=3, q0=None, limits=None, fault=None):
        self.n_joints = n
        self.joint_limits = np.array(limits if limits is not None else [[-2.0, 2.0]] * n, dtype=float)
        self.q = np.zeros(n) if q0 is None else np.asarray(q0, dtype=float)
        self.moves, self.speeds, self.calls = [], [], []
        self.fault_reason = fault
        self.stopped = self.closed = 0

    def read_joints(self):
        return self.q.copy()

    def move_joints(self, q, speed_scale):
        self.moves.append(np.array(q, dtype=float))
        self.speeds.append(speed_scale)
        self.calls.append("move")
        self.q = np.array(q, dtype=float)

    def flange_position(self, q):  # a toy arm: the flange sits at (q0, q1, 0.5 + q2) metres
        return np.array([q[0], q[1], 0.5 + q[2]])

    def fault(self):
        return self.fault_reason

    def stop(self):
        self.stopped += 1

    def close(self):
        self.closed += 1


class FakeRig:
    """c cameras seeing m features at pixels that depend on the joints; records call order in ``log``."""

    def __init__(self, driver, c=2, m=4, log=None, blind=None):
        self.driver, self.c, self.m = driver, c, m
        self.log = log if log is not None else driver.calls
        self.blind = blind or (lambda q: False)
        self.last_timestamps = None
        self.t = 100.0

    def observe(self):
        self.log.append("observe")
        q = self.driver.read_joints()
        pix = np.full((self.c, self.m, 2), np.nan) if self.blind(q) else \
            np.tile(100 * q[:2], (self.c, self.m, 1)) + np.arange(self.m)[None, :, None]
        self.t += 1.0
        self.last_timestamps = [self.t + 0.1 * i for i in range(self.c)]
        return pix

    def close(self):
        pass
