"""``dvs collect --robot ... --camera-mount / --world-markers`` (issue 20): the mounts a real cell's dataset carries,
checked before anything connects."""

from argparse import Namespace

import pytest

from durablevs.cli.main import main
from durablevs.cli.robot import collect_mounts
from durablevs.core.errors import DVSError


def _a(**kw):
    base = dict(robot="ur://10.0.0.2", camera="opencv:0,opencv:2", camera_mount=None, world_markers=None,
                marker_ids="0-3", markers=4)
    return Namespace(**{**base, **kw})


def test_mount_letters_from_the_options():
    assert collect_mounts(_a()) == (None, None)
    assert collect_mounts(_a(camera_mount="hw", world_markers="2-3")) == ("HW", "E" * 8 + "W" * 8)
    assert collect_mounts(_a(marker_ids="10,3", world_markers="10")) == (None, "W" * 4 + "E" * 4)  # id order given


@pytest.mark.parametrize("kw, msg", [
    (dict(camera_mount="H"), "--camera-mount must have one letter per camera"),
    (dict(camera_mount="HX"), "--camera-mount must be a string of"),
    (dict(world_markers="7"), r"ids \[7\] are not in --marker-ids"),
    (dict(robot="franka-sim", camera="sim", camera_mount="H"), "renders fixed cameras only"),
])
def test_bad_mount_options_are_one_line_errors(kw, msg):
    with pytest.raises(DVSError, match=msg):
        collect_mounts(_a(**kw))


def test_mount_options_need_a_real_cell(tmp_path, capsys):
    assert main(["collect", "--env", "ur5", "--camera-mount", "H", "--out", str(tmp_path / "d.npz")]) == 2
    assert "go with --robot" in capsys.readouterr().err
