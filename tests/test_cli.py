import json
import subprocess
import sys

import numpy as np


def _dvs(*args):
    r = subprocess.run([sys.executable, "-m", "durablevs.cli", *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


def test_synth_learn_eval_predict_end_to_end(tmp_path):
    tr, te, mod, true, pred = (str(tmp_path / f) for f in ("tr.npz", "te.npz", "m.json", "true.json", "p.npz"))
    _dvs("synth", "--robot", "xarm6", "--cameras", "2", "--samples", "30", "--seed", "4", "--noise", "0.4",
         "--out", tr, "--test-out", te, "--test-samples", "40", "--true-model-out", true)
    r = _dvs("learn", tr, "--out", mod, "--json")
    out = json.loads(r.stdout)  # --json: exactly one JSON object on stdout
    assert out["method"] == "dvs" and len(out["stages"]) == 3
    assert "stage a" in r.stderr and "stage c" in r.stderr  # one progress line per stage
    ours = json.loads(_dvs("eval", mod, te, "--json").stdout)
    floor = json.loads(_dvs("eval", true, te, "--json").stdout)
    assert set(ours) >= {"mean", "median", "p95"}
    assert ours["mean"] < 1.2 * floor["mean"]
    _dvs("predict", mod, te, "--out", pred)
    p = np.load(pred)["pixels"]
    d = np.load(te)
    assert p.shape == d["pixels"].shape
    obs = np.isfinite(d["pixels"]).all(-1)
    assert np.nanmean(np.linalg.norm(p - d["pixels"], axis=-1)[obs]) < 1.2 * floor["mean"]


def test_predict_needs_only_joints(tmp_path):
    tr, mod, q, pred = (str(tmp_path / f) for f in ("tr.npz", "m.json", "q.npz", "p.npz"))
    _dvs("synth", "--robot", "ur5", "--samples", "25", "--seed", "1", "--out", tr)
    _dvs("learn", tr, "--out", mod)
    np.savez(q, joints=np.load(tr)["joints"][:5])
    _dvs("predict", mod, q, "--out", pred)
    assert np.load(pred)["pixels"].shape == (5, 2, 12, 2)
