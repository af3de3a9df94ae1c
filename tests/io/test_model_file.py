"""Model files: the kind registry (io.model_file.register_model_kind)."""

import json
import subprocess
import sys

import pytest

import durablevs  # noqa: F401  (the package registers the neural model kinds)
from durablevs.core.errors import DVSError
from durablevs.io.model_file import FORMAT, MODEL_KINDS, VERSION, load_model, register_model_kind


def test_a_registered_kind_loads_through_its_from_dict(tmp_path, monkeypatch):
    monkeypatch.setattr("durablevs.io.model_file.MODEL_KINDS", dict(MODEL_KINDS))
    from durablevs.io import model_file

    seen = []
    register_model_kind("toy", lambda obj, path: seen.append((obj["w"], path)) or "model")
    p = tmp_path / "toy.json"
    p.write_text(json.dumps({"format": FORMAT, "version": VERSION, "kind": "toy", "w": 3}))
    assert load_model(str(p)) == "model" and seen == [(3, str(p))]
    assert "toy" in model_file.MODEL_KINDS
    with pytest.raises(DVSError, match="built in"):
        register_model_kind("dvs", lambda obj, path: None)


def test_an_nn_file_loads_in_a_process_that_never_imported_the_baselines(tmp_path):
    """io knows no model class but DVSModel: the "nn" kind's package is imported when such a file is read."""
    from durablevs.baselines.nn import NNModel
    from durablevs.io.model_file import save_model

    path = str(tmp_path / "nn.json")
    save_model(NNModel(6, 12, 2, (8,), ("tanh",), method="nn1"), path)
    code = (
        "import sys; from durablevs.io.model_file import load_model; "
        "assert 'durablevs.baselines' not in sys.modules; m = load_model(sys.argv[1]); print(type(m).__name__)"
    )
    r = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "NNModel"


def test_unknown_kind(tmp_path):
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"format": FORMAT, "version": VERSION, "kind": "nope"}))
    with pytest.raises(DVSError, match="unknown model kind 'nope'"):
        load_model(str(p))


def _prismatic_model():
    import numpy as np

    from durablevs.core.geometry import look_at
    from durablevs.core.model import DVSModel

    dh = np.array([[0.0, 0.0, 0.3, 0.0], [0.4, 0.1, 0.2, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    return DVSModel.from_arrays(np.eye(4), dh, np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.1], [0.0, 0.05, 0.1]]),
                                np.array([[600.0, 600.0, 320.0, 240.0]]), look_at([1.5, 0.0, 1.0], [0, 0, 0])[None],
                                joint_types="RRPR")


def test_version_2_keeps_joint_types_and_version_1_loads_as_revolute(tmp_path):
    import numpy as np

    from durablevs.io.model_file import save_model

    model = _prismatic_model()
    path = tmp_path / "m.json"
    save_model(model, str(path))
    obj = json.loads(path.read_text())
    assert obj["version"] == VERSION == 4 and obj["joint_types"] == "RRPR"  # 3: + distortion, 4: + mounts
    back = load_model(str(path))
    q = np.array([[0.1, -0.2, 0.15, 0.3]])
    assert back.joint_types == "RRPR"
    np.testing.assert_allclose(back.predict_np(q), model.predict_np(q), atol=1e-12)
    # a version-1 file (written before joint types existed) is an all-revolute arm
    obj1 = {k: v for k, v in obj.items() if k != "joint_types"}
    obj1["version"] = 1
    path.write_text(json.dumps(obj1))
    old = load_model(str(path))
    assert old.joint_types is None and old.kinematics.types == "RRRR"
    assert np.abs(old.predict_np(q) - model.predict_np(q)).max() > 1.0
    # unknown optional keys are left alone (room for additions); bad joint types and versions are named
    obj["a_future_key"] = {"anything": 1}
    path.write_text(json.dumps(obj))
    assert load_model(str(path)).joint_types == "RRPR"
    path.write_text(json.dumps({**obj, "joint_types": "RRP"}))
    with pytest.raises(DVSError, match="joint_types"):
        load_model(str(path))
    path.write_text(json.dumps({**obj, "version": 5}))
    with pytest.raises(DVSError, match="reads versions 1, 2, 3, 4"):
        load_model(str(path))
