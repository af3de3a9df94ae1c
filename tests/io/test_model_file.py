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
