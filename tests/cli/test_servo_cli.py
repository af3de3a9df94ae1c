"""``dvs infer`` and ``dvs servo-eval`` (``durablevs.cli.servo``)."""

import json

import numpy as np

from durablevs.cli.main import main
from durablevs.io.dataset import save_npz
from durablevs.io.model_file import save_model
from durablevs.sim.synthetic import make_synthetic_cell


def test_dvs_infer_cli(tmp_path, cell, servo_targets, capsys):
    q_t, uv = servo_targets
    mf = tmp_path / "model.json"
    save_model(cell.true_model(), str(mf))
    tf = tmp_path / "targets.npz"
    save_npz(str(tf), pixels=uv, joints=q_t + 0.05)
    out = tmp_path / "joints.npz"
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    z = np.load(out)
    np.testing.assert_allclose(z["joints"], q_t, atol=1e-5)
    assert z["residual"].shape == (3,) and info["residual_px"]["max"] < 1e-3 and info["warm_start"]
    save_npz(str(tf), pixels=uv[:, :1])
    assert main(["infer", str(mf), str(tf), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "pixels" in err and "(T, 2, 12, 2)" in err and err.count("\n") == 1


def test_dvs_infer_cli_tracks_a_sequence_with_actions(tmp_path, capsys):
    """No encoders: with 'actions' in TARGETS the sequence is tracked and stays on the true IK branch, where
    solving each image alone (--per-image) picks whichever of the 8 branches fits best."""
    from durablevs.sim.walk import walk_dataset

    cell = make_synthetic_cell("ur5", 2, 1)
    ds = walk_dataset(cell, 12, 11, 0.4, 0.002)
    q_true = ds.extra["true_joints"]
    mf, tf, out = tmp_path / "model.json", tmp_path / "seq.npz", tmp_path / "joints.npz"
    save_model(cell.true_model(), str(mf))
    save_npz(str(tf), pixels=ds.pixels, actions=ds.actions)
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    z = np.load(out)
    assert info["mode"] == "tracked" and z["joints"].shape == (12, 6)
    assert np.abs(z["joints"] - q_true).max() < 0.05 and info["residual_px"]["max"] < 2.0
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--per-image", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["mode"] == "per-image"
    wrapped = (np.load(out)["joints"] - q_true + np.pi) % (2 * np.pi) - np.pi
    assert (np.abs(wrapped).max(1) > 0.05).any()  # some image is explained by another branch
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--action-noise", "0"]) == 2
    assert "action_noise must be > 0" in capsys.readouterr().err
    save_npz(str(tf), pixels=ds.pixels, actions=ds.actions[:, :5])
    assert main(["infer", str(mf), str(tf), "--out", str(out)]) == 2
    assert "actions" in capsys.readouterr().err


def test_servo_eval_cli(tmp_path, cell, capsys):
    mf = tmp_path / "model.json"
    save_model(cell.true_model(), str(mf))
    out = tmp_path / "eval"
    assert main(["servo-eval", "--env", "synth-ur5", "--targets", "2", "--model", str(mf), "--out", str(out),
                 "--json", "--quiet"]) == 0
    res = json.loads(capsys.readouterr().out)
    for m in ("dvs", "dvs-gradient", "ibvs"):
        assert res["methods"][m]["converged_count"] == 2
        assert res["methods"][m]["final_error_px"]["max"] <= 0.05
    assert (out / "servo_error.png").stat().st_size > 1000 and (out / "results.json").exists()
    assert res["inference"]["warm"]["reprojection_px"]["median"] < 1e-3
    assert main(["servo-eval", "--env", "synth-abb", "--targets", "2"]) == 2
    assert "--env must be one of" in capsys.readouterr().err



def test_paired_comparison_against_the_baseline():
    from durablevs.experiments.servo_eval import paired_comparison

    base = [0.2, 0.3, 0.4, 0.5, float("nan")]
    better = [0.1, 0.2, 0.3, 0.4, 0.1]  # 0.1 below on every target both finished
    methods = {"ibvs": {"per_target": {"final_true_error_px": base, "final_error_px": base}},
               "dvs": {"per_target": {"final_true_error_px": better, "final_error_px": better}}}
    pc = paired_comparison(methods)["dvs"]
    assert pc["targets"] == 4 and pc["error"] == "final_true_error_px"
    assert abs(pc["median_difference_px"] + 0.1) < 1e-12
    assert pc["at_or_below_baseline"] == 1.0
    lo, hi = pc["median_difference_ci95_px"]
    assert abs(lo + 0.1) < 1e-12 and abs(hi + 0.1) < 1e-12
    assert paired_comparison({"dvs": methods["dvs"]}) == {}


def test_dvs_infer_reports_extrapolated_per_target(tmp_path, cell, servo_targets, capsys):
    from durablevs.core.support import JointSupport

    q_t, uv = servo_targets
    model = cell.true_model()
    mf = tmp_path / "model.json"
    save_model(model, str(mf))
    tf = tmp_path / "targets.npz"
    save_npz(str(tf), pixels=uv)
    out = tmp_path / "joints.npz"
    assert main(["infer", str(mf), str(tf), "--out", str(out), "--json"]) == 0  # no support: a note, all False
    info = json.loads(capsys.readouterr().out)
    assert info["extrapolated"] == [False] * 3 and "no training-joint support" in info["note"]
    # a support centred far from the targets (joint 0 shifted by 2 rad): every answer is outside it
    q_train = q_t[[0, 1, 2, 0, 1, 2]] + np.random.default_rng(0).normal(0, 0.05, (6, q_t.shape[1]))
    q_train[:, 0] += 2.0
    model.meta["joint_support"] = JointSupport.from_joints(q_train).to_dict()
    save_model(model, str(mf))
    assert main(["infer", str(mf), str(tf), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 extrapolated" in text
    assert np.load(out)["extrapolated"].all()
