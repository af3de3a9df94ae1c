"""``docs/eye_in_hand.md``: eye-in-hand and mixed rigs (issue 20), the design in prose and every measured number
rendered from its committed JSON by the evaluation's own ``section()``.

Written by ``dvs reproduce results`` (with the results page; ``--parts ''`` re-renders both without running
anything) or ``python -m durablevs.experiments.eye_in_hand_doc [DOCS_DIR]``.
"""

from __future__ import annotations

import os
import sys

from durablevs.experiments import (
    hand_eval,
    hand_online_eval,
    hand_servo_eval,
    handeye_hand_eval,
    wrist_eval,
    zoo_hand_stats,
)
from durablevs.experiments.topics import topic_sections
from durablevs.io.atomic import atomic_write

PAGE = "eye_in_hand.md"

# (file in docs/, the title replacing the section's own heading, renderer)
EYE_IN_HAND_FILES = (
    ("eye_in_hand.json", "### Learning on synthetic cells (`dvs hand-eval`)", hand_eval.section),
    ("eye_in_hand_hzoo.json", "### The synthetic cells", zoo_hand_stats.section),
    ("handeye_hand.json", "### Hand-eye: our export against OpenCV's eye-in-hand calibration (a wrist camera)",
     handeye_hand_eval.section),
    ("handeye_mixed.json", "### Hand-eye: the wrist camera of a mixed rig (wrist + fixed camera)",
     handeye_hand_eval.section),
    ("eye_in_hand_servo.json", "### Joints from a wrist camera's view, and servoing back to it (seeds 0-4)",
     hand_servo_eval.section),
    ("eye_in_hand_servo_heldout.json", "### Servoing, seeds 100-104", hand_servo_eval.section),
    ("eye_in_hand_servo_mixed.json", "### Servoing, mixed rig", hand_servo_eval.section),
    ("eye_in_hand_pybullet.json", "### PyBullet wrist-camera cells (rendered images, ArUco detection)",
     wrist_eval.section),
    ("eye_in_hand_pybullet_mixed2.json", "### PyBullet: a wrist camera and two fixed cameras", wrist_eval.section),
    ("eye_in_hand_pybullet_mixed.json", "### PyBullet: a wrist camera and one fixed camera", wrist_eval.section),
    ("eye_in_hand_pybullet_demo.json", "### `dvs demo --hand-camera`", wrist_eval.demo_section),
    ("eye_in_hand_online.json", "### Online change detection, started from the true model", hand_online_eval.section),
    ("eye_in_hand_online_learned.json", "### Online change detection, started from a learned model",
     hand_online_eval.section),
)

INTRO = """# Eye-in-hand and mixed rigs

A camera on the wrist looking at markers on the table, a fixed camera looking at markers on the flange, or both:
durablevs learns, servos, watches and exports all of them with one model.

## The model

Each camera is fixed in the world or carried by the end effector, and each feature rides on the end effector or
is fixed in the world (`durablevs.core.mounts`). A dataset says which with two strings: `camera_mount`, one
letter per camera (`W` world, the default; `H` hand), and `feature_mount`, one letter per feature (`E` end
effector, the default; `W` world). The model file (version 4) records both.

The parameter arrays keep their shapes; the mount says which frame a row is in. Row j of `p_ee` is the feature in
the end-effector frame for `E` and in the world (= robot base) frame for `W`; row k of `T_cam_world` is
T_cam_world for `W` and T_cam_ee (the camera's fixed pose on the flange) for `H`. A wrist camera k then sees a
world feature j at K T_cam_ee inv(T_world_ee(q)) p_world. A fixed camera sees a world feature, and a wrist camera
an end-effector feature, at a constant pixel: valid data (a fixed camera that sees a world marker has a constant
reference that shows a bump of that camera at once). In the numpy kernels and the analytic Jacobians the motion of
a pair through the joints is (feature moves) - (camera moves): +1 for the classic pair, -1 for a wrist camera on a
world feature, 0 otherwise (`core.mounts.motion_sign`); tests check the torch model and the kernels against
`cv2.projectPoints` and finite differences, and the stage-c Jacobians of every parameter group against autodiff.

Gauge: world = robot base. With a wrist camera as camera 0 the unit is the distance from the base to the
centroid of the world-fixed features; otherwise camera 0's distance from the base, as before.

## Learning

A wrist camera looking at a board is stage a's problem with the roles swapped: per sample it sees rigid points
through one unknown transform, T_cam_ee inv(T_world_ee(q)), as a fixed camera sees flange markers through
T_cam_world T_world_ee(q). So stage a (with a start of its own for a planar board) gives the board and the
per-sample camera poses; their inverses have stage b's form (base pose, DH table, an end-effector offset that is
now T_ee_cam), which gives the kinematics and the hand-eye transform; stage c refines every parameter on all
pixels with the mounted model. In a mixed rig the fixed cameras give the kinematics, and the wrist camera's
T_ee_cam and the board follow in closed form (a Park-Martin style AX = XB rotation, then linear translation and
scale) before the joint stage c (`learning/mounted.py`). The fit verdict, the outlier rounds and the lens choice
work as for fixed cameras.

## Inference, servoing, online, export

- **Joints from a view**: the start is PnP of the world markers in the wrist camera (T_world_ee = inv(T_cam_world)
  T_cam_ee); fixed cameras of a mixed rig add their PnP of the flange markers; every start is refined on all
  cameras together (`inference/`). The baseline is calibrated eye-in-hand IBVS with datasheet kinematics and a
  hand-eye transform 5 mm / 0.5 deg off (`control.EyeInHandIBVS`).
- **Online**: `HandCameraMoved` (the camera moved on its mount) and `WorldMarkerMoved` are hypotheses of their
  own; `CameraMoved` is offered for fixed cameras only (`online/hypotheses.py`).
- **Export**: `dvs export` writes a wrist camera's optical frame in the `flange` frame (`extrinsics.yaml`
  parent_frame `flange`, `handeye_camera_<k>.yaml` with `eye_on_hand: true`, a fixed link under `flange` in
  `robot.urdf`) and world markers in `base_link`.
- **Data**: `dvs synth --rig hand|mixed` (synthetic, `sim.zoo_hand`), `dvs collect --env xarm6|panda --hand-camera`
  (PyBullet), `dvs collect --robot URL --camera SPEC --camera-mount H --world-markers IDS` (a real cell).

## Results

Every number below is rendered from the JSON named under it, written by the command its section names.
"""


def page(docs_dir: str) -> str:
    """The whole page from the JSON files found in ``docs_dir``."""
    return INTRO + topic_sections(docs_dir, EYE_IN_HAND_FILES)


def write_page(docs_dir: str) -> str:
    """Write ``docs_dir/eye_in_hand.md`` atomically; returns its path."""
    path = os.path.join(docs_dir, PAGE)
    text = page(docs_dir)
    atomic_write(path, lambda f: f.write(text), "w", ".md")
    return path


if __name__ == "__main__":
    print(write_page(sys.argv[1] if len(sys.argv) > 1 else "docs"))
