"""online.screen: wrong detections in new samples are excluded before the change test; real changes are not."""

import numpy as np

from durablevs.online import OnlineLearner
from durablevs.online.screen import Z_OUT, DetectionScreen
from durablevs.sim.corrupt import corrupt

NOISE = 0.4


def _z(rng, c=2, m=12):
    return rng.chisquare(2, (c, m))


def test_sparse_outliers_are_excluded_a_moved_camera_is_not():
    rng = np.random.default_rng(0)
    s = DetectionScreen()
    z = _z(rng)
    z[0, 3] = 10 * Z_OUT
    z[1, 4:8] = 50.0  # a wrong marker in camera 1
    out = s(z)
    assert out[0, 3] and out[1, 4:8].all() and out.sum() == 5
    z = _z(rng) + 30.0  # every feature of camera 0 off: the camera moved
    z[1] = _z(rng)[1]
    assert not s(z).any()


def test_a_marker_wrong_in_both_cameras_or_twice_running_is_a_change():
    rng = np.random.default_rng(1)
    s = DetectionScreen()
    z = _z(rng)
    z[:, 8:12] = 80.0
    assert not s(z).any()  # the same marker off in both cameras: it moved
    z = _z(rng)
    z[0, 0:4] = 80.0
    z[1, 0:4] = np.nan  # camera 1 does not see marker 0
    assert s(z)[0, 0:4].all()
    z[0, 4:] = _z(rng)[0, 4:]
    assert not s(z).any()  # again in the next sample: persistent, a change
    z[1, 0:4] = 1.0
    assert s(z)[0, 0:4].all()  # ... unless another camera sees it where it was


def test_wrong_detections_raise_fewer_alarms_and_no_relearning(cell, model):
    # (a bumped camera with the screen on: test_online.py's camera-moved tests, the screen is on by default)
    stream = corrupt(cell.dataset(25, 5, NOISE), 2)
    screened, plain = OnlineLearner(model), OnlineLearner(model, screen=False)
    for t in range(stream.dataset.T):
        for lr in (screened, plain):
            assert lr.observe(stream.dataset.joints[t], stream.dataset.pixels[t]) is None or lr is plain
    assert screened.events == []  # no false re-learning
    assert len(plain.alarms) > 1.5 * len(screened.alarms)  # measured: 9 against 22
    assert screened.screen is not None and screened.screen.excluded >= 0.5 * stream.wrong.sum()  # 34 of 56 seen


def test_a_camera_with_half_its_features_wrong_still_fits():
    # two markers seen, one misread (all 4 corners off): the lower median is a good feature, so the wrong marker
    # is excluded; a camera with more than half of its features off is a change and keeps everything
    rng = np.random.default_rng(2)
    z = _z(rng)
    z[0, 8:12] = np.nan  # camera 0 sees markers 0 and 1
    z[0, 0:4] = 900.0
    z[1] = np.nan  # no other camera to vouch for marker 0
    assert DetectionScreen()(z)[0, 0:4].all()
    z[0, 4] = 900.0  # 5 of 8 off
    assert not DetectionScreen()(z).any()
