"""Confidence of structural updates from the Gauss-Newton covariance (durablevs.online.confidence): a camera
added from one view is not determined (``confident`` False) until more views arrive."""

import numpy as np

from durablevs.experiments.online_eval import change_cell
from durablevs.online import OnlineLearner
from durablevs.online.confidence import module_pixel_std

NOISE = 0.4


def _new_camera_stream(cell):
    changed, _ = change_cell(cell, "camera-added", np.random.default_rng(5))
    stream = changed.dataset(40, 6, NOISE)
    seen = np.isfinite(stream.pixels[:, 2]).all(-1).sum(-1)
    one_view, unseen = int(np.flatnonzero(seen == 12)[0]), int(np.flatnonzero(seen == 0)[0])
    rest = [i for i in range(stream.T) if seen[i] > 0 and i != one_view]
    return changed, stream, [one_view, unseen] + rest


def test_camera_added_from_one_view_is_not_confident_until_more_views(cell, model):
    changed, stream, order = _new_camera_stream(cell)
    learner = OnlineLearner(model, nominal_intrinsics=stream.intrinsics, image_size=stream.image_size)
    for t in order[:2]:  # the case: one view of the markers, the other new sample did not see it
        learner.observe(stream.joints[t], stream.pixels[t])
    (ev,) = learner.events
    assert ev.kind == "camera-added" and ev.confident is False and ev.pixel_std_px > NOISE
    assert learner.model.meta["online_events"][0]["confident"] is False
    for t in order[2:12]:
        learner.observe(stream.joints[t], stream.pixels[t])
    assert ev.confident is True and ev.confident_at > 1 and ev.pixel_std_px <= NOISE * 1.01
    assert learner.model.meta["online_events"][0]["confident"] is True


def test_module_pixel_std_falls_with_more_views(cell, model):
    changed, stream, order = _new_camera_stream(cell)
    learner = OnlineLearner(model, nominal_intrinsics=stream.intrinsics, image_size=stream.image_size)
    for t in order[:12]:
        learner.observe(stream.joints[t], stream.pixels[t])
    P = learner.model.params()
    q_pred = stream.joints[order[12:]]
    w = 1.0 / (0.03 * stream.intrinsics[2, :2])
    K_w = np.concatenate([w, 1.0 / (0.02 * stream.image_size[2])])
    one = module_pixel_std(P, stream.joints[order[:1]], stream.pixels[order[:1]], q_pred, NOISE, camera=2,
                           K_weights=K_w)
    many = module_pixel_std(P, stream.joints[order[:12]], stream.pixels[order[:12]], q_pred, NOISE, camera=2,
                            K_weights=K_w)
    assert one > 2 * many and many < NOISE


def test_dvs_update_says_not_confident_for_one_view_of_a_new_camera(tmp_path, cell, model, capsys):
    import json

    from durablevs.cli.main import main
    from durablevs.io.dataset import save_npz
    from durablevs.io.model_file import save_model

    changed, stream, order = _new_camera_stream(cell)
    mf, nf = tmp_path / "m.json", tmp_path / "new.npz"
    save_model(model, str(mf))
    save_npz(str(nf), joints=stream.joints[order[:2]], pixels=stream.pixels[order[:2]],
             intrinsics=stream.intrinsics, image_size=stream.image_size)
    assert main(["update", str(mf), str(nf), "--out", str(tmp_path / "m2.json"), "--json"]) == 0
    (ev,) = json.loads(capsys.readouterr().out)["events"]
    assert ev["kind"] == "camera-added" and ev["confident"] is False and ev["pixel_std_px"] > NOISE
    assert main(["update", str(mf), str(nf), "--out", str(tmp_path / "m2.json")]) == 0
    assert "NOT confident" in capsys.readouterr().out
