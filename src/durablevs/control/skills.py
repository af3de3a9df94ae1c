"""Task-level skills by servoing: grasp an object and insert a held one, from learned feature groups.

Index letters: n joints, m features, c cameras, g features of a group.

The model's features are split into named groups (``model.meta["groups"]``: name -> feature indices), e.g. the
flange's markers and an object's, all expressed in the end-effector frame: the object's were learned while the
gripper held it (``durablevs.online``, features-added). The paper's recipe (its "Demonstrations" section):

1. infer the joints at which the group's features would be where the cameras see the object now, using only
   that group (``joints_for_group``);
2. approach from above: the group's structure is shifted along the approach axis (``offset_group``), so that the
   inferred configuration puts the gripper ``d`` above the object; the offset shrinks in stages to zero;
3. at each stage, servo the flange's features to their predicted pixels at that configuration
   (``durablevs.control.loop.servo`` with the paper's inference law);
4. close the gripper, and move on (lift, or stop once inserted).

A manipulator here is anything with ``n_joints``, ``read_joints()``, ``move_joints(q)`` (a physical move: what
the gripper holds moves with it), ``observe() -> (c, m, 2)`` and ``set_gripper(closed)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from durablevs.control.laws import DVSInference
from durablevs.control.loop import ServoConfig, servo
from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.model import DVSModel
from durablevs.inference.joints import infer_joints
from durablevs.io.model_file import GROUPS_KEY
from durablevs.vision.markers import CORNERS_PER_MARKER


def groups_of(model) -> dict:
    """The model's named feature groups (name -> list of feature indices); DVSError when it has none."""
    g = getattr(model, "meta", {}).get(GROUPS_KEY)
    if not g:
        raise DVSError("the model has no feature groups (meta 'groups'): learn an object's markers first")
    return {k: [int(i) for i in v] for k, v in g.items()}


def metres_per_unit(model, flange: Sequence[int], marker_size: float) -> float:
    """Metres per model unit, from the known side of the markers in ``flange`` (4 corners each, in order)."""
    p = model.features.p_ee.detach().numpy()[list(flange)].reshape(-1, CORNERS_PER_MARKER, 3)
    side = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=-1).mean()
    return float(marker_size / side)


def marker_axes(p_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean "down" (TL -> BL) and outward normal directions (3,) of markers given as corners p_ee (4k, 3)."""
    p = np.asarray(p_ee, dtype=np.float64).reshape(-1, CORNERS_PER_MARKER, 3)
    down = (p[:, 3] - p[:, 0] + p[:, 2] - p[:, 1]).sum(0)
    right = (p[:, 1] - p[:, 0] + p[:, 2] - p[:, 3]).sum(0)
    normal = -np.cross(right, down)
    return down / np.linalg.norm(down), normal / np.linalg.norm(normal)


def offset_group(model: DVSModel, group: Sequence[int], offset_ee: np.ndarray) -> DVSModel:
    """A copy of the model whose features ``group`` are moved by offset_ee (3,) in the end-effector frame."""
    P = model.params().clone()
    idx = list(group)
    P.p_ee[idx] = P.p_ee[idx] + P.p_ee.new_tensor(np.asarray(offset_ee, dtype=np.float64))
    return DVSModel.from_params(P, gauge=model.gauge, image_size=model.image_size, meta=dict(model.meta))


def only(uv: np.ndarray, keep: Sequence[int]) -> np.ndarray:
    """uv (c, m, 2) with every feature not in ``keep`` set to NaN."""
    out = np.full_like(np.asarray(uv, dtype=np.float64), np.nan)
    out[:, list(keep)] = np.asarray(uv)[:, list(keep)]
    return out


def joints_for_group(model, uv_group: np.ndarray, q0: np.ndarray, limits=None) -> tuple[np.ndarray, float]:
    """Joints (n,) whose predicted pixels of the group match uv_group (c, m, 2) (NaN elsewhere), warm-started
    from q0 (n,) and re-solved multi-start if that leaves over 2 px; and the RMS residual (px)."""
    res = infer_joints(model, uv_group[None], q0[None], limits, fallback_px=2.0, n_starts=16)
    rms = res.rms_px if res.rms_px is not None else np.full(1, np.nan)
    return res.q[0], float(rms[0])


class FlangeView:
    """The manipulator seen through the flange's features only (the others NaN), moving physically."""

    def __init__(self, robot, flange: Sequence[int]):
        self.robot, self.flange = robot, list(flange)
        self.n_joints = robot.n_joints
        self.joint_limits = getattr(robot, "joint_limits", None)

    def read_joints(self):
        return self.robot.read_joints()

    def command_joints(self, q) -> None:
        self.robot.move_joints(q)

    def observe(self):
        return only(self.robot.observe(), self.flange)


@dataclass
class SkillResult:
    """One skill run: the joints commanded at each stage (stages (s, n)), each stage's final flange pixel error
    (px), the inference residuals (px), and why it stopped early ('' when it ran to the end)."""

    stages: list = field(default_factory=list)
    servo_errors: list = field(default_factory=list)
    residuals: list = field(default_factory=list)
    reason: str = ""
    frames: list = field(default_factory=list)
    search_tries: int = 0
    contacts: list = field(default_factory=list)


def approach(robot, model, group: str, up_ee: np.ndarray, offsets_m: Sequence[float], unit_m: float,
             config: ServoConfig | None = None, result: SkillResult | None = None, record=None,
             servo_down_to: float = 0.0, finish_on_joints: bool = False,
             spiral: np.ndarray | None = None) -> SkillResult:
    """Servo the gripper onto the object seen by ``group`` in stages: for each offset d (metres, last 0), infer
    the joints that put the group (shifted by d along up_ee (3,), in the ee frame) where the object is seen,
    and servo the flange features to their predicted pixels there (stages with d >= servo_down_to), or only
    move there (the stages below: short steps along the approach axis, e.g. into a hole, where a joint-space
    move over several centimetres would leave the straight line by millimetres). ``finish_on_joints``: after
    each servoed stage, also move to that stage's inferred joints (the joint readings close the last loop), and
    go to each later stage's inferred joints as such, not by their difference from the last stage. The flange's
    markers sit ~25 cm from a held peg's tip, so a servo that matches their pixels to 0.3 px can leave the tip
    millimetres off; the inferred joints come from the object's own features and put it within ~0.5 mm (see
    docs/tasks.md). The object is observed once, before. ``spiral``: the lateral search of the steps below
    servo_down_to (``step_in``; default ``spiral_offsets()``)."""
    groups = groups_of(model)
    flange, idx = groups["flange"], groups[group]
    res = result or SkillResult()
    cfg = config or ServoConfig(tol_px=0.3, max_steps=12, max_joint_step=0.3, patience=4)
    obs = robot.observe()
    uv_obj = only(obs, idx)
    if np.isfinite(uv_obj).all(-1).sum() < 4:
        res.reason = "object not seen"
        return res
    limits = getattr(robot, "joint_limits", None)
    q = robot.read_joints()
    A = kernels.prepare(model)
    view = FlangeView(robot, flange)
    up = np.asarray(up_ee, dtype=np.float64)
    stepped = [d for d in offsets_m if d < servo_down_to]
    for d in offsets_m:
        if d < servo_down_to and finish_on_joints:
            break
        shifted = offset_group(model, idx, -up * (d / unit_m)) if d else model
        if d >= servo_down_to or not res.stages:
            q = robot.read_joints()  # warm start where the robot is: the branch it is on
        q_prev = q
        q, r = joints_for_group(shifted, uv_obj, q, limits)
        res.stages.append(q.copy())
        res.residuals.append(r)
        if d >= servo_down_to:
            uv_t = only(kernels.predict(A, q[None])[0][0], flange)
            out = servo(view, uv_t, DVSInference(model, limits), cfg)
            res.servo_errors.append(out.final_error)
            if finish_on_joints:
                robot.move_joints(q, speed=0.2)
        else:  # the step between consecutive inferred stages (warm-started: the same branch), from where it is
            robot.move_joints(robot.read_joints() + (q - q_prev), speed=0.2)
        if record is not None:
            record(robot)
    if finish_on_joints and stepped:
        step_in(robot, model, idx, uv_obj, up, stepped, unit_m, limits, res, record, spiral=spiral)
    return res


SEARCH_TRIES = 12  # most lateral retries of the spiral search
SEARCH_STEP_M = 0.00025  # the spiral's radius after k tries: SEARCH_STEP_M * sqrt(k) (12 tries: 0.87 mm)
CONTACT_NM = 3.0  # a guarded step stops once any joint's torque departs from its start by more (N m): a contact


def spiral_offsets(tries: int = SEARCH_TRIES, step: float = SEARCH_STEP_M) -> np.ndarray:
    """(tries + 1, 2) lateral offsets (metres) of a spiral search: none first, then radius step * sqrt(k) at
    golden-angle turns (points spread evenly over the disc)."""
    k = np.arange(tries + 1, dtype=np.float64)
    a = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([np.cos(a), np.sin(a)], 1) * (step * np.sqrt(k))[:, None]


def step_in(robot, model, idx, uv_obj, up, offsets_m, unit_m, limits, res, record,
             spiral: np.ndarray | None = None) -> None:
    """The steps along the approach axis (offsets_m, metres, decreasing) to each stage's inferred joints. With a
    robot that reads its joint torques (``joint_torques() -> (n,)``) and moves guarded
    (``move_joints(q, speed, guard_nm=...) -> stopped``), each step stops where a joint's torque departs from
    its start by more than CONTACT_NM: a contact; then back to the first step, shift the group sideways by the
    next offset of a spiral (``spiral``, (k, 2) metres, none first; default ``spiral_offsets()``: at most
    SEARCH_TRIES, within 0.9 mm), and go down again."""
    p = model.features.p_ee.detach().numpy()[list(idx)]
    down, _ = marker_axes(p)
    e1 = down - up * (down @ up)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    guarded = getattr(robot, "joint_torques", None) is not None
    spiral = (spiral_offsets() if spiral is None else np.asarray(spiral, dtype=np.float64)) if guarded \
        else np.zeros((1, 2))
    res.search_tries = 0
    for k, (a, b) in enumerate(spiral):
        lateral = (e1 * a + e2 * b) / unit_m
        contact = False
        for d in offsets_m:
            shifted = offset_group(model, idx, -up * (d / unit_m) + lateral)
            q, r = joints_for_group(shifted, uv_obj, robot.read_joints(), limits)
            res.stages.append(q.copy())
            res.residuals.append(r)
            if guarded:
                contact = bool(robot.move_joints(q, speed=0.1, guard_nm=CONTACT_NM))
            else:
                robot.move_joints(q, speed=0.2)
            if record is not None and k == 0:
                record(robot)
            if contact:
                res.contacts.append((k, float(d)))
                break
        res.search_tries = k
        if not contact:
            if record is not None and k > 0:
                record(robot)
            return
        # back to the first step (above the hole), for the next try
        shifted = offset_group(model, idx, -up * (offsets_m[0] / unit_m) + lateral)
        q, _ = joints_for_group(shifted, uv_obj, robot.read_joints(), limits)
        robot.move_joints(q, speed=0.2)
    res.reason = "no way in found by the search"


def lift(robot, model, up_ee: np.ndarray, height_m: float, unit_m: float, limits=None) -> np.ndarray:
    """Joints (n,) that raise the end effector by height_m (metres) along up_ee (3,, the ee frame at the current
    joints, pointing up), by inference on the flange's predicted pixels; the robot is moved there."""
    flange = groups_of(model)["flange"]
    A = kernels.prepare(model)
    q = robot.read_joints()
    T = kernels.fk(A, q[None])[0]
    T_up = T.copy()
    T_up[:3, 3] += T[:3, :3] @ np.asarray(up_ee) * (height_m / unit_m)
    uv = only(kernels.pixels(A, T_up[None])[0][0], flange)
    q_up, _ = joints_for_group(model, uv, q, limits)
    robot.move_joints(q_up, speed=0.3)
    return q_up
