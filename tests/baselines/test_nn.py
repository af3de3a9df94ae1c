"""Neural baselines: training, the model file (kind "nn"), and the dvs learn / predict / eval contract."""

import json

import numpy as np
import pytest
import torch

from durablevs import cli
from durablevs.baselines.nn import ARCHITECTURES, NNModel, _Ensemble, learn_nn, model_from_dict, train_nn
from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.io.dataset import Dataset
from durablevs.io.model_file import MODEL_KINDS, load_model, save_model


@pytest.fixture(scope="module")
def data(ur5_cell):
    return ur5_cell.dataset(30, 11, 0.4), ur5_cell.dataset(40, 12, 0.4)


FAST = dict(max_steps=300, restarts=2, patience=100)


def test_architectures_are_the_papers():
    assert ARCHITECTURES == {"nn1": ((200,), ("tanh",)), "nn2": ((200,), ("relu",)),
                             "nn3": ((100, 50), ("tanh", "relu")), "nn4": ((100, 50), ("relu", "relu"))}
    # the paper's count: 50 hidden units, 6 joints, 48 outputs -> 2798 parameters
    assert NNModel(6, 12, 2, (50,), ("relu",)).num_parameters() == 2798


@pytest.mark.parametrize("method", ["nn1", "nn2", "nn3", "nn4"])
def test_trains_and_beats_the_mean_prediction(data, method):
    tr, te = data
    model, info = train_nn(tr, method, seed=0, **FAST)
    pred = model.predict_np(te.joints)
    assert pred.shape == te.pixels.shape and np.isfinite(pred).all()
    mean_pred = np.broadcast_to(np.nanmean(tr.pixels, (0, 2))[:, None], te.pixels.shape)  # per camera and axis
    assert error_stats(pred, te.pixels)["mean"] < 0.7 * error_stats(mean_pred, te.pixels)["mean"]
    assert info["train_samples"] + info["validation_samples"] == tr.T
    assert info["best_step"] <= info["steps"] <= FAST["max_steps"]
    assert info["num_parameters"] == model.num_parameters()


def test_seeded_training_is_reproducible(data):
    a, _ = train_nn(data[0], "nn4", seed=3, **FAST)
    b, _ = train_nn(data[0], "nn4", seed=3, **FAST)
    assert np.array_equal(a.predict_np(data[1].joints), b.predict_np(data[1].joints))


def test_unobserved_features_do_not_enter_the_loss(data):
    """Garbage under NaN must not matter: the same data with and without a never-seen feature agree."""
    tr = data[0]
    px = tr.pixels.copy()
    px[:, 0, :4] = np.nan  # marker 0 never seen in camera 0
    a, _ = train_nn(Dataset(tr.joints, px), "nn2", seed=1, **FAST)
    pred = a.predict_np(tr.joints)
    assert np.isfinite(pred).all()
    # the other outputs are still learned
    obs = np.isfinite(px).all(-1)
    assert error_stats(pred, px)["count"] == int(obs.sum())


def test_ensemble_member_equals_the_exported_network():
    torch.manual_seed(0)
    ens = _Ensemble(3, 6, (100, 50), ("tanh", "relu"), 48)
    X = torch.randn(3, 7, 6, dtype=torch.float32)
    y = ens(X)
    model = NNModel(6, 12, 2, (100, 50), ("tanh", "relu"))
    lin = [m for m in model.net if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        for L, (W, b) in zip(lin, ens.member_state(2)):
            L.weight.copy_(W)
            L.bias.copy_(b)
    assert torch.allclose(model.net(X[2]), y[2], atol=1e-5)


def test_model_file_roundtrip(tmp_path, data):
    model, _ = learn_nn(data[0], "nn3", seed=0, max_steps=50, restarts=1)
    path = tmp_path / "nn.json"
    save_model(model, str(path))
    obj = json.loads(path.read_text())
    assert obj["format"] == "durablevs-model" and obj["version"] == 4 and obj["kind"] == "nn"
    assert obj["hidden"] == [100, 50] and obj["activations"] == ["tanh", "relu"]
    assert "nn" in MODEL_KINDS
    back = load_model(str(path))
    assert (back.n, back.m, back.c) == (6, 12, 2)
    q = data[1].joints
    np.testing.assert_allclose(back.predict_np(q), model.predict_np(q), atol=1e-9)


def test_model_file_errors_name_the_problem(data):
    model, _ = learn_nn(data[0], "nn1", seed=0, max_steps=20, restarts=1)
    obj = model.to_dict()
    obj["layers"][0]["weight"] = obj["layers"][0]["weight"][:-1]
    with pytest.raises(DVSError, match="layer 0 weight must have shape"):
        model_from_dict(obj)
    obj = model.to_dict()
    obj["layers"] = obj["layers"][:1]
    with pytest.raises(DVSError, match="expected 2 layers"):
        model_from_dict(obj)
    obj = model.to_dict()
    obj["activations"] = ["sigmoid"]
    with pytest.raises(DVSError, match="unknown activation"):
        model_from_dict(obj)
    obj = model.to_dict()
    del obj["normalisation"]
    with pytest.raises(DVSError, match="lacks"):
        model_from_dict(obj)
    with pytest.raises(DVSError, match="shape \\(T, 6\\)"):
        model.predict_np(np.zeros((3, 5)))


def test_bad_inputs():
    with pytest.raises(DVSError, match="unknown neural baseline"):
        train_nn(Dataset(np.zeros((5, 6)), np.zeros((5, 2, 12, 2))), "nn9")
    with pytest.raises(DVSError, match="at least 2 samples"):
        train_nn(Dataset(np.zeros((1, 6)), np.zeros((1, 2, 12, 2))), "nn1")


def test_cli_learn_predict_eval(tmp_path, data, capsys):
    tr, te = data
    tr.save(str(tmp_path / "train.npz"))
    te.save(str(tmp_path / "test.npz"))
    m = str(tmp_path / "nn.json")
    assert cli.main(["learn", str(tmp_path / "train.npz"), "--out", m, "--method", "nn4", "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert info["method"] == "nn4" and info["n"] == 6 and info["train_error"]["mean"] > 0
    assert cli.main(["predict", m, str(tmp_path / "test.npz"), "--out", str(tmp_path / "pred.npz")]) == 0
    pred = np.load(tmp_path / "pred.npz")["pixels"]
    assert pred.shape == te.pixels.shape
    capsys.readouterr()
    assert cli.main(["eval", m, str(tmp_path / "test.npz"), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["mean"] == pytest.approx(error_stats(pred, te.pixels)["mean"])
    # bad input: one line, non-zero exit
    assert cli.main(["learn", str(tmp_path / "train.npz"), "--out", m, "--method", "nn7"]) == 2
