"""The curated top-level API: every name resolves, importing the package loads no torch, the solvers return
typed results, and the README's example (examples/quickstart.py) runs."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

import durablevs

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "examples", "quickstart.py")


@pytest.mark.parametrize("name", sorted(set(durablevs.__all__) - {"__version__"}))
def test_every_public_name_resolves_to_where_it_is_defined(name):
    obj = getattr(durablevs, name)
    assert obj.__module__.startswith("durablevs."), (name, obj.__module__)
    assert name in dir(durablevs)


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_thing"):
        durablevs.no_such_thing  # noqa: B018


def test_importing_the_package_loads_no_torch():
    code = "import sys, durablevs; print('torch' in sys.modules, 'numpy' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["False", "False"]


def test_the_query_results_are_dataclasses_that_say_whether_they_explain_the_data(ur5_cell, ur5_data):
    cell, (_, test) = ur5_cell, ur5_data
    model = cell.true_model()
    uv = test.pixels[:3]
    pose = durablevs.infer_pose(model, uv)
    sol = durablevs.infer_joints(model, uv, q0=test.joints[:3] + 0.02)
    for r in (pose, sol):
        assert dataclasses.is_dataclass(r)
        assert r.explained.shape == (3,) and r.explained.all(), r.reason
        assert r.rms_px.shape == (3,) and np.all(r.rms_px < 1.5)
    assert pose.T_world_ee.shape == (3, 4, 4) and sol.q.shape == (3, test.joints.shape[1])
    # a target the model cannot explain: every pixel moved by 40 px in camera 0
    bad = uv.copy()
    bad[:, 0] += 40.0
    r = durablevs.infer_joints(model, bad, q0=test.joints[:3])
    assert not r.explained.any() and r.reason


def test_readme_example_runs(tmp_path):
    """examples/quickstart.py is the README's Python API section, run headless on a synthetic cell."""
    r = subprocess.run([sys.executable, EXAMPLE, "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "(tolerance)" in r.stdout, r.stdout  # the servo step converged
    assert (tmp_path / "model.json").exists() and (tmp_path / "train.npz").exists()
