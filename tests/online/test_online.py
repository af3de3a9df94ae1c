"""Online recalibration (durablevs.online): detection, attribution, module re-learning, the buffer, dvs update.

Most tests start from the exact model of a synthetic cell put into the learned gauge (fast, no learning);
one uses the session's learned model, whose own prediction error the residual test must tolerate.
"""

import json

import numpy as np
import pytest

from durablevs.core.errors import DVSError
from durablevs.core.metrics import error_stats
from durablevs.core.model import GAUGE, DVSModel
from durablevs.experiments.online_eval import change_cell
from durablevs.io.model_file import save_model
from durablevs.online import OnlineLearner
from durablevs.online.detector import SampleBuffer, trimmed_chi2_sf

NOISE = 0.4


def _feed(learner, ds, upto=None):
    events = []
    for t in range(ds.T if upto is None else upto):
        ev = learner.observe(ds.joints[t], ds.pixels[t])
        if ev is not None:
            events.append(ev)
    return events


def _ratio(model, cell, test, cams=None, feats=None):
    pred = model.predict_np(test.joints)
    px = test.pixels[:, :pred.shape[1], :pred.shape[2]]
    tru = cell.true_model().predict_np(test.joints)
    sl = (slice(None), slice(None) if cams is None else cams, slice(None) if feats is None else feats)
    return error_stats(pred[sl], px[sl])["mean"] / error_stats(tru[sl], test.pixels[sl])["mean"]


def test_gauge_model_is_exact(cell, model):
    q = cell.sample_joints(5, np.random.default_rng(0))
    assert np.allclose(np.nan_to_num(model.predict_np(q)), np.nan_to_num(cell.true_model().predict_np(q)), atol=1e-8)


@pytest.mark.parametrize("N", [2, 5, 24])
def test_trimmed_statistic_tail_matches_monte_carlo(N):
    z = np.random.default_rng(N).chisquare(2, (200_000, N))
    S = z.sum(1) - z.max(1)
    for a in (0.1, 0.01, 0.001):
        x = np.quantile(S, 1 - a)
        assert 0.8 < trimmed_chi2_sf(x, N) / a < 1.25
    assert trimmed_chi2_sf(0.0, N) == 1.0 and trimmed_chi2_sf(1e9, N) == 0.0


def test_unchanged_cell_never_relearns_even_with_wrong_detections(cell, model):
    ds = cell.dataset(300, 5, NOISE)
    px = ds.pixels.copy()
    rng = np.random.default_rng(1)
    # every 25th sample one whole marker detection in one camera is wrong (placed 40 px off)
    for t in range(0, ds.T, 25):
        seen = np.flatnonzero(np.isfinite(px[t]).all(-1).reshape(-1, 4).all(-1))
        if seen.size:
            cm = rng.choice(seen)
            i, g = divmod(int(cm), px.shape[2] // 4)
            px[t, i, 4 * g:4 * g + 4] += 40.0
    learner = OnlineLearner(model)
    for t in range(ds.T):
        assert learner.observe(ds.joints[t], px[t]) is None
    assert learner.events == [] and learner.version == 0
    assert len(learner.alarms) >= 5  # the wrong detections did alarm, and were dismissed
    assert learner.state == "normal"


def test_learned_model_unchanged_cell_no_change(ur5_cell, ur5_learned):
    ds = ur5_cell.dataset(200, 11, NOISE)
    learner = OnlineLearner(ur5_learned.model)
    assert learner.sigma > ur5_learned.model.meta["noise_sigma_px"]  # inflated by the model's own error
    assert _feed(learner, ds) == []
    assert len(learner.alarms) <= 2


def test_camera_moved_is_detected_attributed_and_relearned(cell, model):
    rng = np.random.default_rng(3)
    changed, truth = change_cell(cell, "camera-moved", rng, move_deg=3.0, move_cm=5.0)
    k = truth["cameras"][0]
    hist = cell.dataset(20, 1, NOISE)
    learner = OnlineLearner(model, history=hist)
    stream, test = changed.dataset(8, 2, NOISE), changed.dataset(60, 4, NOISE)
    assert _ratio(learner.model, changed, test) > 3
    events = _feed(learner, stream, 3)
    assert len(events) == 1
    ev = events[0]
    assert ev.kind == "camera-moved" and ev.module == "camera" and ev.cameras == [k]
    assert ev.residual_after_px < 2 * NOISE < ev.residual_before_px
    _feed_rest = [learner.observe(stream.joints[t], stream.pixels[t]) for t in range(3, stream.T)]
    assert all(e is None for e in _feed_rest)
    assert _ratio(learner.model, changed, test) < 1.5
    # the old samples keep the other camera's observations and lose the moved camera's
    old = [e for e in learner.buffer.entries if e.t < 0]
    assert old and all(np.isnan(e.px[k]).all() for e in old)
    assert any(np.isfinite(e.px[1 - k]).any() for e in old)
    # the gauge is kept: world = base, |camera 0 centre| = 1
    P = learner.model.params()
    assert np.allclose(P.T_world_base.numpy(), np.eye(4))
    Tc = P.T_cam_world[0].numpy()
    assert abs(np.linalg.norm(Tc[:3, :3].T @ Tc[:3, 3]) - 1.0) < 1e-9


def test_small_camera_move_is_detected_within_three_samples(cell, model):
    changed, truth = change_cell(cell, "camera-moved", np.random.default_rng(8), move_deg=0.5, move_cm=1.0)
    learner = OnlineLearner(model)
    events = _feed(learner, changed.dataset(3, 9, NOISE))
    assert learner.alarms and learner.alarms[0] <= 2
    assert events and events[0].cameras == truth["cameras"]


def test_camera_added_joins_by_pnp_and_is_refined(cell, model):
    changed, _ = change_cell(cell, "camera-added", np.random.default_rng(5))
    stream, test = changed.dataset(6, 6, NOISE), changed.dataset(60, 7, NOISE)
    learner = OnlineLearner(model, nominal_intrinsics=stream.intrinsics, image_size=stream.image_size)
    events = _feed(learner, stream)
    assert [e.kind for e in events] == ["camera-added"] and events[0].cameras == [2]
    assert learner.model.c == 3 and learner.model.image_size.shape == (3, 2)
    assert _ratio(learner.model, changed, test, cams=slice(2, 3)) < 1.5


def test_camera_added_without_nominal_intrinsics_uses_dlt(cell, model):
    changed, _ = change_cell(cell, "camera-added", np.random.default_rng(5))
    stream, test = changed.dataset(8, 6, NOISE), changed.dataset(60, 7, NOISE)
    learner = OnlineLearner(model)
    events = _feed(learner, stream)
    assert [e.kind for e in events] == ["camera-added"]
    assert _ratio(learner.model, changed, test, cams=slice(2, 3)) < 2.0


def test_new_marker_is_triangulated_and_refined(cell, model):
    changed, truth = change_cell(cell, "new-marker", np.random.default_rng(2))
    stream, test = changed.dataset(6, 3, NOISE), changed.dataset(60, 4, NOISE)
    learner = OnlineLearner(model)
    events = _feed(learner, stream)
    assert [e.kind for e in events] == ["features-added"] and events[0].features == truth["features"]
    assert learner.model.m == cell.m + 4
    assert _ratio(learner.model, changed, test, feats=slice(cell.m, None)) < 1.5
    assert _ratio(learner.model, changed, test) < 1.2


def test_links_changed_relearns_the_kinematics(cell, model):
    changed, _ = change_cell(cell, "links-changed", np.random.default_rng(4), link_sigma_cm=1.0)
    stream, test = changed.dataset(10, 5, NOISE), changed.dataset(60, 6, NOISE)
    learner = OnlineLearner(model, history=cell.dataset(10, 1, NOISE))
    events = _feed(learner, stream)
    assert events and events[0].module == "kinematics" and events[0].kind == "kinematics-changed"
    assert len(events) == 1
    assert _ratio(learner.model, changed, test) < 1.5
    assert all(e.t >= 0 for e in learner.buffer.entries)  # nothing from before a kinematic change stays valid
    P = learner.model.params()
    assert np.allclose(P.T_world_base.numpy(), np.eye(4)) and np.all(P.dh.numpy()[-1] == 0)


def test_buffer_is_bounded_and_invalidates(cell, model):
    learner = OnlineLearner(model, capacity=10)
    ds = cell.dataset(25, 3, NOISE)
    _feed(learner, ds)
    assert len(learner.buffer) == 10
    assert [e.t for e in learner.buffer.entries] == list(range(15, 25))
    b = SampleBuffer(3)
    for t in range(5):
        b.append(t, np.zeros(6), np.ones((2, 8, 2)))
    assert len(b) == 3
    b.invalidate_before(4, cameras=[0])
    assert np.isnan(b.entries[0].px[0]).all() and np.isfinite(b.entries[0].px[1]).all()
    assert np.isfinite(b.entries[2].px).all()
    b.invalidate_before(4)
    assert [e.t for e in b.entries] == [4]
    _, px = SampleBuffer.stack(list(b.entries), 3, 10)
    assert px.shape == (1, 3, 10, 2) and np.isnan(px[0, 2]).all() and np.isnan(px[0, :, 8:]).all()
    with pytest.raises(DVSError):
        SampleBuffer(0)


def test_bad_input_is_a_one_line_error(cell, model):
    learner = OnlineLearner(model)
    q = cell.robot.home
    with pytest.raises(DVSError, match="pixels must have shape"):
        learner.observe(q, np.zeros((1, cell.m, 2)))
    with pytest.raises(DVSError, match="joints"):
        learner.observe(q[:3], np.zeros((2, cell.m, 2)))
    bare = DVSModel.from_params(model.params(), gauge=GAUGE)
    with pytest.raises(DVSError, match="noise"):
        OnlineLearner(bare)
    with pytest.raises(DVSError, match="alpha"):
        OnlineLearner(model, alpha=0)


def test_dvs_update_cli(tmp_path, cell, model, capsys):
    from durablevs.cli.main import main

    mpath, npath, out = tmp_path / "m.json", tmp_path / "new.npz", tmp_path / "m2.json"
    save_model(model, str(mpath))
    changed, truth = change_cell(cell, "camera-moved", np.random.default_rng(3))
    changed.dataset(6, 2, NOISE).save(str(npath))
    assert main(["update", str(mpath), str(npath), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["changed"] and res["modules"] == ["camera"] and res["events"][0]["cameras"] == truth["cameras"]
    assert res["residual_after"]["mean"] < 1.0 < res["residual_before"]["mean"]
    from durablevs.io.model_file import load_model

    m2 = load_model(str(out))
    assert m2.meta["online_events"][0]["kind"] == "camera-moved"
    # no change: the model is written back unchanged
    cell.dataset(6, 2, NOISE).save(str(npath))
    assert main(["update", str(mpath), str(npath), "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["changed"] is False
    # bad input: fewer cameras than the model
    bad = changed.dataset(3, 2, NOISE)
    np.savez(str(npath), joints=bad.joints, pixels=bad.pixels[:, :1])
    assert main(["update", str(mpath), str(npath), "--out", str(out)]) == 2
    assert "at least the model's 2 cameras" in capsys.readouterr().err
    assert main(["online-eval", "--scenario", "nonsense"]) == 2
