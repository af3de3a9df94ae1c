"""Online recalibration of mounted rigs (issue 20 item 4): a wrist camera moved on its mount, a world marker
moved, a fixed camera bumped in a mixed rig, and nothing changed. Known answers from ``sim.zoo_hand`` cells
(numpy DH + cv2.projectPoints), the learner started from the cell's true model."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from durablevs.core.geometry import matrix_from_rotvec
from durablevs.core.model import DVSModel, fk, predict
from durablevs.experiments.hand_online_eval import change_hand_cell, section, summarise, true_model
from durablevs.io.model_file import load_model, save_model
from durablevs.online import OnlineLearner
from durablevs.online.confidence import module_columns
from durablevs.online.hypotheses import (
    CameraMoved,
    FeaturesMoved,
    FitSettings,
    HandCameraMoved,
    ToolChanged,
    WorldMarkerMoved,
    candidates,
    gauge_length,
    mounted_cameras,
    mounts,
)
from durablevs.online.learner import mounted_base_gauge
from durablevs.sim.zoo_hand import make_hand_cell
from durablevs.solvers import RobustKernel

NOISE = 0.4


@pytest.fixture(scope="module")
def hand_cell():
    return make_hand_cell("ur5", 0, rig="hand")


@pytest.fixture(scope="module")
def mixed_cell():
    return make_hand_cell("ur5", 0, rig="mixed")


def _run(cell, changed, samples, seed=3, history=20):
    model = true_model(cell, NOISE)
    learner = OnlineLearner(model, history=cell.dataset(history, seed + 1, NOISE))
    stream = changed.dataset(samples, seed + 2, NOISE)
    events = []
    for t in range(samples):
        ev = learner.observe(stream.joints[t], stream.pixels[t])
        if ev is not None:
            events.append(ev)
    return learner, events


def _true_error(model, cell, seed=11, T=40):
    """Mean distance of the model's predictions to the cell's noise-free pixels over T fresh samples."""
    ds = cell.dataset(T, seed, 0.0)
    d = np.linalg.norm(model.predict_np(ds.joints) - ds.pixels, axis=-1)
    return float(np.nanmean(d))


def test_true_model_in_the_gauge_reproduces_the_cell(hand_cell, mixed_cell):
    for cell in (hand_cell, mixed_cell):
        model = true_model(cell, NOISE)
        assert _true_error(model, cell) < 1e-6
        assert gauge_length(model.params()) == pytest.approx(1.0)
        # the online fits' projection is the model's
        P = model.params()
        q = torch.as_tensor(cell.dataset(5, 2, 0.0).joints)
        uv = predict(q, *P.astuple(), P.joint_types, P.dist, P.camera_mount, P.feature_mount)[0]
        uv2 = mounted_cameras(fk(q, P.T_world_base, P.dh, P.joint_types), P.p_ee, P.K, P.T_cam_world, None,
                              *mounts(P))[0]
        assert torch.allclose(uv, uv2, atol=1e-9)


def test_regauge_keeps_predictions(mixed_cell):
    P = true_model(mixed_cell, NOISE).params()
    # move the base and the scale: back in the gauge, the pixels are the same
    Tb = torch.eye(4, dtype=torch.float64)
    Tb[:3, 3] = torch.tensor([0.1, -0.2, 0.05])
    hand, world = mounts(P)
    Tc = P.T_cam_world.clone()
    Tc[~torch.as_tensor(hand)] = Tc[~torch.as_tensor(hand)] @ torch.linalg.inv(Tb)
    p = P.p_ee.clone()
    p[torch.as_tensor(world)] = p[torch.as_tensor(world)] + Tb[:3, 3]
    moved = dataclasses.replace(P, T_world_base=Tb, T_cam_world=Tc, p_ee=p)
    back = mounted_base_gauge(moved)
    q = torch.as_tensor(mixed_cell.dataset(5, 4, 0.0).joints)
    a = predict(q, *moved.astuple(), None, None, P.camera_mount, P.feature_mount)[0]
    b = predict(q, *back.astuple(), None, None, P.camera_mount, P.feature_mount)[0]
    assert torch.allclose(a, b, atol=1e-8) and torch.allclose(back.T_world_base, torch.eye(4, dtype=torch.float64))


def test_candidates_follow_the_mounts():
    T, c, m = 3, 2, 8
    obs = np.ones((T, c, m), bool)
    anom = np.ones((c, 2), bool)
    names = [h.hyp.name for h in candidates(obs, anom, T, 3, camera_mount="HW", feature_mount="EEEEWWWW")]
    assert names == ["hand camera 0 mount", "hand camera 0 mount+intrinsics", "camera 1 pose",
                     "camera 1 pose+intrinsics", "marker 0", "world marker 1", "tool", "kinematics"]
    hyps = [h.hyp for h in candidates(obs[:, :1], anom[:1], T, 3, camera_mount="H", feature_mount="W" * m)[:1]]
    assert isinstance(hyps[0], HandCameraMoved) and HandCameraMoved(0) != CameraMoved(0)
    # every feature in the world: no tool to change
    names = [h.hyp.name for h in candidates(obs[:, :1], anom[:1], T, 3, camera_mount="H", feature_mount="W" * m)]
    assert "tool" not in names and names[-1] == "kinematics"
    assert WorldMarkerMoved((4, 5, 6, 7), 1) != FeaturesMoved((4, 5, 6, 7), 1)


def test_mounted_module_columns_match_finite_differences(mixed_cell):
    P = true_model(mixed_cell, NOISE).params()
    ds = mixed_cell.dataset(3, 6, 0.0)
    obs = np.isfinite(ds.pixels).all(-1)
    hand, world = mounts(P)
    q = torch.as_tensor(ds.joints)
    T_ee = fk(q, P.T_world_base, P.dh, P.joint_types)
    J, _ = module_columns(P, ds.joints, obs, None, False, [8, 9])
    w = torch.as_tensor(obs.astype(float))[..., None]
    h = 1e-6
    for col in range(6):
        d = torch.zeros(2, 3, dtype=torch.float64)
        d.view(-1)[col] = h
        idx = torch.tensor([8, 9])
        up = mounted_cameras(T_ee, P.p_ee.index_add(0, idx, d), P.K, P.T_cam_world, None, hand, world)[0] * w
        dn = mounted_cameras(T_ee, P.p_ee.index_add(0, idx, -d), P.K, P.T_cam_world, None, hand, world)[0] * w
        fd = ((up - dn) / (2 * h)).reshape(3, -1).numpy()
        assert np.allclose(J[..., col], fd, atol=1e-5)


def test_hand_camera_moved_on_its_mount_is_found_and_relearned(hand_cell):
    changed, truth = change_hand_cell(hand_cell, "hand-camera-moved", np.random.default_rng(1), 3.0, 5.0)
    assert _true_error(true_model(hand_cell, NOISE), changed) > 5.0  # the move is visible
    learner, events = _run(hand_cell, changed, 4)
    assert events and events[0].module == "camera" and events[0].cameras == [0]
    assert events[0].kind in ("hand-camera-moved", "hand-camera-changed") and events[0].t <= 2
    assert [e.module for e in learner.events] == ["camera"]
    assert _true_error(learner.model, changed) < 0.3  # close to the truth (noise 0.4 px)


def test_world_marker_moved_is_found_and_relearned(hand_cell):
    changed, truth = change_hand_cell(hand_cell, "world-marker-moved", np.random.default_rng(2), 3.0, 5.0)
    learner, events = _run(hand_cell, changed, 6)
    assert events and events[0].kind == "world-marker-moved" and events[0].module == "features"
    assert events[0].features == truth["features"]
    assert _true_error(learner.model, changed) < 0.3


def test_fixed_camera_bumped_in_a_mixed_rig_shows_in_one_sample(mixed_cell):
    changed, truth = change_hand_cell(mixed_cell, "fixed-camera-bumped", np.random.default_rng(4), 3.0, 5.0)
    learner, events = _run(mixed_cell, changed, 3)
    assert learner.alarms[0] == 0  # the first sample of the bumped cell
    assert events and events[0].t == 0 and events[0].kind in ("camera-moved", "camera-changed")
    assert events[0].cameras == [1]
    assert _true_error(learner.model, changed) < 0.5


def test_unchanged_mounted_cells_raise_no_alarm(hand_cell, mixed_cell):
    for cell in (hand_cell, mixed_cell):
        learner, events = _run(cell, cell, 60, seed=9)
        assert events == [] and len(learner.alarms) == 0 and learner.version == 0


def test_section_renders_a_summary(hand_cell):
    trial = {"robot": "ur5", "cell": 0, "rig": "hand", "scenario": "hand-camera-moved", "truth": {}, "samples": 4,
             "ratios": [9.0, 9.0, 1.2, 1.1, 1.0], "first_event": {"kind": "hand-camera-moved"}, "floor": 0.5,
             "detection_delay": 1, "event_delay": 2, "correct": True, "repaired_within_3": True, "events": [{}],
             "alarms": [0], "seconds": 1.0}
    s = summarise([trial])
    assert s["detected_in_1"] == 1 and s["repaired_within_3"] == 1 and s["ratio_median"]["3"] == 1.1
    md = section({"config": {"robots": ["ur5"], "cells": 1, "samples": 4, "noise": 0.4, "history": 20,
                             "move_deg": 3.0, "move_mm": 5.0, "test_samples": 10}, "summary": [s], "seconds": 60})
    assert "| ur5 | hand-camera-moved | hand | 1/1 |" in md


def test_dvs_update_on_a_mounted_model(tmp_path, hand_cell, capsys):
    from durablevs.cli.main import main

    mpath, npath, out = tmp_path / "m.json", tmp_path / "new.npz", tmp_path / "m2.json"
    save_model(true_model(hand_cell, NOISE), str(mpath))
    assert load_model(str(mpath)).camera_mount == "H"
    changed, _ = change_hand_cell(hand_cell, "hand-camera-moved", np.random.default_rng(1), 3.0, 5.0)
    changed.dataset(5, 2, NOISE).save(str(npath))
    assert main(["update", str(mpath), str(npath), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["changed"] and res["modules"] == ["camera"] and res["events"][0]["kind"].startswith("hand-camera")
    m2 = load_model(str(out))
    assert m2.camera_mount == "H" and m2.feature_mount == hand_cell.feature_mount
    assert res["residual_after_since_change"]["mean"] < 1.0 < res["residual_before"]["mean"]
    # NEW whose mounts contradict the model's: one line, exit 2
    bad = changed.dataset(3, 2, NOISE)
    bad.feature_mount = "E" + "W" * (bad.m - 1)
    bad.save(str(npath))
    assert main(["update", str(mpath), str(npath), "--out", str(out)]) == 2
    assert "feature_mount" in capsys.readouterr().err


def test_tool_change_moves_only_the_end_effector_features(mixed_cell):
    # the flange markers turned 10 deg and shifted 2 cm as one body; the board stays: ToolChanged recovers it
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotvec(np.radians(10.0) * np.array([0.6, 0.0, 0.8]))
    T[:3, 3] = [0.02, 0.0, 0.0]
    changed = dataclasses.replace(mixed_cell, p_flange=mixed_cell.p_flange @ T[:3, :3].T + T[:3, 3])
    model = true_model(mixed_cell, NOISE)
    ds = changed.dataset(4, 8, NOISE)
    cfg = FitSettings(NOISE, RobustKernel("huber", 3 * NOISE), None, (0.02, 0.02))
    fit = ToolChanged().fit(cfg, model.params(), ds.joints, ds.pixels)
    world = mounts(fit.P)[1]
    assert torch.equal(fit.P.p_ee[torch.as_tensor(world)], model.params().p_ee[torch.as_tensor(world)])
    new = DVSModel.from_params(fit.P, gauge=model.gauge)
    assert _true_error(new, changed) < 0.3 < 1.0 < _true_error(model, changed)
