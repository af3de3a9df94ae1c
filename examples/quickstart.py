"""The README's Python API on a synthetic cell: learn, save / load, infer, track, servo, recalibrate online.

    python examples/quickstart.py [--out DIR]

Headless, seconds long (the learning step is most of it). The data come from ``durablevs.sim.synthetic`` (``dvs synth``
uses the independent zoo generator, ``durablevs.sim.zoo``): a UR5 with 3 markers (m = 12 features) seen by 2
cameras, 0.4 px pixel noise.
Index letters: T samples, n joints, m features, c cameras.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

import durablevs as dvs
from durablevs.control import DVSInference, ServoConfig
from durablevs.sim.servo_cell import SyntheticRobotCell
from durablevs.sim.synthetic import make_synthetic_cell
from durablevs.sim.walk import walk_dataset


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="folder for train.npz and model.json (default: a temporary one)")
    a = ap.parse_args(argv)
    out = a.out or tempfile.mkdtemp(prefix="dvs-quickstart-")
    cell = make_synthetic_cell("ur5", 2, 0)
    cell.dataset(50, 0, 0.4).save(os.path.join(out, "train.npz"))  # what `dvs synth` writes
    test = cell.dataset(20, 1, 0.4)

    ds = dvs.load_dataset(os.path.join(out, "train.npz"))  # joints (T, n), pixels (T, c, m, 2), NaN = unseen
    res = dvs.learn(ds)
    print(f"learned from {ds.joints.shape[0]} samples: train error {res.train_error['mean']:.3f} px")
    dvs.save_model(res.model, os.path.join(out, "model.json"))
    model = dvs.load_model(os.path.join(out, "model.json"))

    uv = test.pixels[:5]  # (5, c, m, 2) target pixels
    pose = dvs.infer_pose(model, uv)
    print(f"pose from image: T_world_ee {pose.T_world_ee.shape}, RMS {np.nanmedian(pose.rms_px):.3f} px")
    sol = dvs.infer_joints(model, uv, q0=test.joints[:5] + 0.05)
    print(f"joints from image: q {sol.q.shape}, RMS {np.nanmedian(sol.rms_px):.3f} px, explained {sol.explained}")
    sol = dvs.infer_joints_from_pose(model, pose.T_world_ee)
    print(f"joints from pose: q {sol.q.shape}")

    walk = walk_dataset(cell, 30, 5, 0.4, 0.002)  # a sequence with the commanded actions, no encoders needed
    trk = dvs.track_joints(model, walk.pixels, walk.actions)
    print(f"tracked {trk.joints.shape[0]} images on one IK branch")

    robot = SyntheticRobotCell(cell, cell.robot.home, noise=0.0, seed=0)  # a simulated dvs.Cell
    # the target is a held-out image with 0.4 px detection noise: no pose matches it closer than about 0.5 px
    result = dvs.servo(robot, uv[0], DVSInference(model, limits=cell.robot.limits), ServoConfig(tol_px=1.0))
    print(f"servo: {result.errors[0]:.1f} px -> {result.final_error:.3f} px in {result.steps} steps ({result.reason})")

    learner = dvs.OnlineLearner(model)
    events = [learner.observe(q, px) for q, px in zip(test.joints, test.pixels)]
    print(f"online: {sum(e is not None for e in events)} changes in {len(events)} samples of the unchanged cell")
    return 0


if __name__ == "__main__":
    sys.exit(main())
