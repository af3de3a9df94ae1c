"""infer_joints on arms with slides (metres): targets rendered by the zoo's true SCARA and gantry, no guess."""

import numpy as np
import pytest

from durablevs.core.model import DVSModel
from durablevs.inference.joints import infer_joints
from durablevs.sim.zoo import make_zoo_cell


@pytest.mark.parametrize("family", ["scara", "gantry"])
def test_infer_joints_of_prismatic_arms_without_a_guess(family):
    cell = make_zoo_cell(family, 2, 0)
    model = DVSModel.from_arrays(cell.T_world_base, cell.arm.dh, cell.p_flange, cell.K_true, cell.T_cam_world,
                                 joint_types=cell.joint_types)
    q = cell.sample_joints(4, np.random.default_rng(5))
    uv = cell.render(q)  # the independent renderer's pixels; the model with the true parameters matches them
    r = infer_joints(model, uv, limits=cell.arm.limits)
    assert r.explained.all() and r.rms_px.max() < 1e-3
    # the slides come back in metres (a SCARA's pose fixes every joint; a gantry's too, up to the wrist's
    # own symmetry, which the pixels pin)
    slide = np.array([t == "P" for t in cell.joint_types])
    np.testing.assert_allclose(r.q[:, slide], q[:, slide], atol=1e-4)
