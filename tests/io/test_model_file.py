"""Model files: the kind registry (io.model_file.register_model_kind)."""

import json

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


def test_unknown_kind_and_the_nn_kind_of_the_baselines(tmp_path):
    assert "nn" in MODEL_KINDS
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"format": FORMAT, "version": VERSION, "kind": "nope"}))
    with pytest.raises(DVSError, match="unknown model kind 'nope'"):
        load_model(str(p))
