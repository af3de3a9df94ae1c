"""The servo-loop hook: :class:`OnlineController` runs an :class:`~durablevs.online.learner.OnlineLearner` inside
``durablevs.control.servo`` around any of its controllers.

Index letters: n joints, m features, c cameras. Targets are pixels (c, m, 2), NaN where not given.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from durablevs.inference.joints import infer_joints
from durablevs.online.events import ChangeEvent
from durablevs.online.learner import OnlineLearner

CAMERA_KINDS = ("camera-moved", "camera-changed", "hand-camera-moved", "hand-camera-changed")
FEATURE_KINDS = ("features-moved", "world-marker-moved", "tool-changed")


class OnlineController:
    """Runs an OnlineLearner inside ``durablevs.control.servo``: wraps any of its controllers.

    ::

        learner = OnlineLearner(model)
        ctrl = OnlineController(learner, lambda model: servo.DVSInference(model, limits=limits))
        result = servo.servo(cell, target_uv, ctrl)

    Every observation the loop makes goes to ``learner.observe`` with the joints it was taken at (the encoders,
    or on robots without encoders the last command). When the learner has changed the model, the inner
    controller is rebuilt on the new model and restarted before it computes the step. Target pixels given in
    a camera that has since moved (or of a marker that has since moved) no longer mean the same pose: they are
    re-mapped, the goal joints inferred from the original target with the model of the time it was given, then
    projected by the new model into the moved camera (``remap_target=False`` keeps them as given). A kinematic
    change leaves the target alone (it is where the features must appear). ``events`` lists the changes seen.
    Cameras added during a run are not used by it (the loop's target has the cameras it started with).
    """

    def __init__(self, learner: OnlineLearner, make_controller: Callable, remap_target: bool = True):
        self.learner = learner
        self.make_controller = make_controller
        self.remap_target = bool(remap_target)
        self.inner = make_controller(learner.model)
        self.version = learner.version
        self.events: list[ChangeEvent] = []
        self.target = None
        self._target0 = self._model0 = self._q_goal = None

    def _rebuild(self, q_meas, obs, q_base) -> None:
        model = self.learner.model
        if self.remap_target and self._target0 is not None:
            cams = sorted({k for e in self.events for k in e.cameras if e.kind in CAMERA_KINDS})
            feats = sorted({j for e in self.events for j in e.features if e.kind in FEATURE_KINDS})
            cams = [k for k in cams if k < self._target0.shape[0]]
            feats = [j for j in feats if j < self._target0.shape[1]]
            if cams or feats:
                if self._q_goal is None:
                    g = q_meas if q_meas is not None else q_base
                    sol = infer_joints(self._model0, self._target0[None],
                                       None if g is None else np.asarray(g, float)[None], fallback_px=2.0)
                    self._q_goal = sol.q[0]
                pred = model.predict_np(self._q_goal[None])[0]
                tgt = self._target0.copy()
                c0, m0 = tgt.shape[:2]
                sel = np.zeros((c0, m0), bool)
                sel[cams] = True
                sel[:, feats] = True
                sel &= np.isfinite(tgt).all(-1)
                tgt[sel] = pred[:c0, :m0][sel]
                self.target = tgt
        self.inner, self.version = self.make_controller(model), self.learner.version
        self.inner.start(self.target, q_meas, obs, q_base)

    @property
    def name(self) -> str:
        return "online-" + str(getattr(self.inner, "name", "controller"))

    @property
    def last(self) -> dict:
        return getattr(self.inner, "last", {})

    def _observe(self, obs, q_meas, q_base) -> None:
        q = q_meas if q_meas is not None else q_base
        if q is None:
            return
        c, m = self.learner.c, self.learner.m
        if obs.shape[0] >= c and obs.shape[1] >= m:
            ev = self.learner.observe(q, obs)
            if ev is not None:
                self.events.append(ev)

    def start(self, target, q_meas, obs, q_base=None):
        self.target = np.asarray(target, dtype=np.float64).copy()
        self._target0, self._model0, self._q_goal = self.target.copy(), self.learner.model, None
        self._observe(obs, q_meas, q_base)
        if self.learner.version != self.version:
            self._rebuild(q_meas, obs, q_base)
            return None
        return self.inner.start(self.target, q_meas, obs, q_base)

    def step(self, obs, q_meas, q_base):
        self._observe(obs, q_meas, q_base)
        if self.learner.version != self.version:
            self._rebuild(q_meas, obs, q_base)
        return self.inner.step(obs, q_meas, q_base)
