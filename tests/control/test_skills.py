"""Task skills' model operations (feature groups, approach offsets, metric scale) and the groups in model files."""

import json

import numpy as np
import pytest

from durablevs.control.skills import (
    CONTACT_NM,
    SEARCH_TRIES,
    SkillResult,
    groups_of,
    marker_axes,
    metres_per_unit,
    offset_group,
    only,
    spiral_offsets,
    step_in,
)
from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.model import DVSModel
from durablevs.io.model_file import load_model, save_model


def _square(centre, right, down, side):
    r, d = np.asarray(right, float), np.asarray(down, float)
    c = np.asarray(centre, float)
    h = side / 2.0
    return np.stack([c - h * r - h * d, c + h * r - h * d, c + h * r + h * d, c - h * r + h * d])


def _model(p_ee):
    dh = np.array([[0.0, 0.3, 0.0, np.pi / 2], [0.0, 0.0, 0.4, 0.0], [0.0, 0.0, 0.3, 0.0]])
    K = np.array([[600.0, 600.0, 320.0, 240.0]] * 2)
    T = np.stack([np.eye(4), np.eye(4)])
    T[0, :3, 3] = [0.0, -0.3, 1.5]
    T[1, :3, 3] = [0.2, -0.3, 1.6]
    return DVSModel.from_arrays(np.eye(4), dh, p_ee, K, T)


def test_offset_group_moves_only_the_group_by_the_offset_in_the_ee_frame():
    p_ee = np.concatenate([_square([0, 0, 0.1], [1, 0, 0], [0, 1, 0], 0.05),
                           _square([0.1, 0, 0.2], [0, 1, 0], [0, 0, 1], 0.05)])
    m = _model(p_ee)
    d = np.array([0.01, -0.02, 0.03])
    moved = offset_group(m, range(4, 8), d)
    q = np.array([[0.1, -0.4, 0.7]])
    A0, A1 = kernels.prepare(m), kernels.prepare(moved)
    T = kernels.fk(A0, q)[0]
    uv1 = kernels.predict(A1, q)[0][0]
    # the known answer: the shifted points projected with the model's cameras
    p_shift = p_ee.copy()
    p_shift[4:] += d
    uv_known = kernels.pixels(kernels.ModelArrays.from_model(_model(p_shift)), T[None])[0][0]
    assert np.allclose(uv1, uv_known)
    uv0 = kernels.predict(A0, q)[0][0]
    assert np.allclose(uv1[:, :4], uv0[:, :4]) and not np.allclose(uv1[:, 4:], uv0[:, 4:])
    assert np.allclose(m.features.p_ee.detach().numpy(), p_ee)  # the original is untouched


def test_marker_axes_and_metric_scale_of_known_squares():
    sq = _square([0, 0, 0], [0, 1, 0], [0, 0, 1], 0.03 / 2.5)  # a 3 cm marker in a world of 2.5 m per unit
    down, normal = marker_axes(sq)
    assert np.allclose(down, [0, 0, 1]) and np.allclose(normal, [-1, 0, 0])
    m = _model(np.concatenate([sq, sq + 0.1]))
    assert metres_per_unit(m, range(4), 0.03) == pytest.approx(2.5)
    uv = np.arange(2 * 8 * 2, dtype=float).reshape(2, 8, 2)
    o = only(uv, [1, 5])
    assert np.isfinite(o).all(-1).sum() == 4 and np.array_equal(o[:, 5], uv[:, 5])


def test_groups_are_kept_in_the_model_file_and_older_files_load(tmp_path):
    m = _model(np.zeros((8, 3)) + np.arange(8)[:, None] * 0.01)
    with pytest.raises(DVSError):
        groups_of(m)
    m.meta["groups"] = {"flange": [0, 1, 2, 3], "object": [4, 5, 6, 7]}
    path = tmp_path / "m.json"
    save_model(m, str(path))
    obj = json.loads(path.read_text())
    assert obj["groups"] == {"flange": [0, 1, 2, 3], "object": [4, 5, 6, 7]} and "groups" not in obj["meta"]
    assert groups_of(load_model(str(path))) == m.meta["groups"]
    del obj["groups"]  # a file written before groups existed
    path.write_text(json.dumps(obj))
    assert "groups" not in load_model(str(path)).meta
    obj["groups"] = {"flange": [0, 1], "object": [1, 9]}  # overlapping and out of range
    path.write_text(json.dumps(obj))
    with pytest.raises(DVSError, match="groups"):
        load_model(str(path))


def test_spiral_offsets_start_in_place_and_spread_over_a_bounded_disc():
    s = spiral_offsets(12, 0.00025)
    assert s.shape == (13, 2) and np.allclose(s[0], 0.0)
    r = np.linalg.norm(s, axis=1)
    assert np.all(np.diff(r) > 0) and r[-1] == pytest.approx(0.00025 * np.sqrt(12)) and r[-1] < 0.0009
    d = np.linalg.norm(s[:, None] - s[None], axis=-1) + np.eye(13)
    assert d.min() > 0.0001  # no two tries at the same place


class _Arm:
    """A 3-joint arm that reports a contact on its first ``blocked`` guarded moves (None: it cannot sense)."""

    def __init__(self, blocked):
        self.q = np.array([0.1, -0.4, 0.7])
        self.blocked, self.moves = blocked, []
        if blocked is None:
            self.joint_torques = None  # type: ignore[method-assign]

    def joint_torques(self):
        return np.zeros(3)

    def read_joints(self):
        return self.q.copy()

    def move_joints(self, q, speed=0.2, guard_nm=None):
        self.q = np.asarray(q, dtype=np.float64).copy()
        self.moves.append(guard_nm)
        if guard_nm is not None and self.blocked:
            self.blocked -= 1
            return True
        return False


def _search(blocked):
    p_ee = np.concatenate([_square([0, 0, 0.1], [1, 0, 0], [0, 1, 0], 0.05),
                           _square([0.1, 0, 0.2], [1, 0, 0], [0, 1, 0], 0.05)])
    m = _model(p_ee)
    uv = only(kernels.predict(kernels.prepare(m), np.array([[0.12, -0.38, 0.72]]))[0][0], range(4, 8))
    arm = _Arm(blocked)
    res = SkillResult()
    step_in(arm, m, list(range(4, 8)), uv, np.array([0.0, 0.0, -1.0]), [0.02, 0.01, 0.0], 1.0, None, res, None)
    return arm, res


def test_step_in_searches_sideways_after_a_contact_and_gives_up_after_its_tries():
    arm, res = _search(3)  # blocked three times: the fourth try goes all the way
    assert res.search_tries == 3 and res.reason == "" and [k for k, _ in res.contacts] == [0, 1, 2]
    assert all(g == CONTACT_NM for g in arm.moves if g is not None)
    arm, res = _search(10 ** 6)
    assert res.search_tries == SEARCH_TRIES and res.reason == "no way in found by the search"
    arm, res = _search(None)  # no torque sensing: the steps only, unguarded, no search
    assert res.search_tries == 0 and arm.moves == [None, None, None] and not res.contacts
