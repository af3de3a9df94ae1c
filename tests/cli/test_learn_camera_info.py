"""dvs learn --camera-info: a checkerboard calibration's camera_info is the intrinsics prior's centre, with the
sigmas of --camera-info-sigma; bad input is one line."""

import json

import numpy as np
import pytest

from durablevs.cli.main import main
from durablevs.sim.zoo import make_zoo_cell

YAML = """image_width: {w:g}
image_height: {h:g}
camera_name: cam{k}
camera_matrix:
  rows: 3
  cols: 3
  data: [{fx!r}, 0, {cx!r}, 0, {fy!r}, {cy!r}, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0, 0, 0, 0, 0]
"""


@pytest.fixture(scope="module")
def cell_files(tmp_path_factory):
    """A small ur5 cell (2 cameras, 30 samples) and a camera_info per camera whose focal lengths are 1.5 % above
    the truth (far outside the 0.3 % prior, so the data and the prior disagree): (dataset, yamls, centre (c, 4))."""
    d = tmp_path_factory.mktemp("camera_info")
    cell = make_zoo_cell("ur5", 2, 1)
    ds = cell.dataset(30, 1, 0.4)
    train = str(d / "train.npz")
    ds.save(train)
    centre = cell.K_true * np.array([1.015, 1.015, 1.0, 1.0])
    yamls = []
    for k, (fx, fy, cx, cy) in enumerate(centre):
        p = d / f"cam{k}.yaml"
        w, h = ds.image_size[k]
        p.write_text(YAML.format(w=w, h=h, k=k, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy)))
        yamls.append(str(p))
    return train, yamls, centre


def _learned_K(path) -> np.ndarray:
    return np.array(json.loads(open(path).read())["parameters"]["intrinsics"])


def test_camera_info_is_the_prior_centre(cell_files, tmp_path, capsys):
    train, yamls, centre = cell_files
    plain, prior = tmp_path / "plain.json", tmp_path / "prior.json"
    assert main(["learn", train, "--out", str(plain)]) == 0
    assert main(["learn", train, "--out", str(prior), "--camera-info", ",".join(yamls), "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["intrinsics_prior"] == {"source": "camera_info", "files": yamls, "sigma_focal": 0.003,
                                       "sigma_centre": 0.003}
    assert json.loads(prior.read_text())["meta"]["intrinsics_prior"]["files"] == yamls
    f_plain = np.abs(_learned_K(plain)[:, :2] / centre[:, :2] - 1)
    f_prior = np.abs(_learned_K(prior)[:, :2] / centre[:, :2] - 1)
    # the 0.3 % prior holds the focal lengths near its centre; without it they stay near the data's (the truth)
    assert f_prior.max() < 0.003 and f_plain.min() > 0.005 and (f_prior < f_plain).all()
    # a looser sigma lets the data pull them further away from the centre
    loose = tmp_path / "loose.json"
    assert main(["learn", train, "--out", str(loose), "--camera-info", ",".join(yamls),
                 "--camera-info-sigma", "0.03", "0.03"]) == 0
    assert (np.abs(_learned_K(loose)[:, :2] / centre[:, :2] - 1) > f_prior).all()


def test_bad_camera_info_is_one_line_and_no_model(cell_files, tmp_path, capsys):
    train, yamls, _ = cell_files
    broken = tmp_path / "broken.yaml"
    broken.write_text("image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  data: [1, 2, x]\n")
    small = tmp_path / "small.yaml"
    small.write_text(open(yamls[0]).read().replace("image_width: 640", "image_width: 320"))
    cases = [
        (["--camera-info", yamls[0]], "1 file(s) for 2 camera(s)"),
        (["--camera-info", f"{yamls[0]},{tmp_path / 'missing.yaml'}"], "could not be read"),
        (["--camera-info", f"{yamls[0]},{broken}"], "'camera_matrix' data must be numbers"),
        (["--camera-info", f"{small},{yamls[1]}"], "camera_info image 320x480 but the dataset's camera 0 is 640x480"),
        (["--camera-info", f"{yamls[0]},"], "an empty file name"),
        (["--camera-info", ",".join(yamls), "--camera-info-sigma", "0", "0.003"], "--camera-info-sigma must be"),
        (["--camera-info-sigma", "0.003", "0.003"], "--camera-info-sigma needs --camera-info"),
        (["--camera-info", ",".join(yamls), "--method", "nn1"], "applies to the structured learner"),
    ]
    for args, msg in cases:
        out = tmp_path / "m.json"
        assert main(["learn", train, "--out", str(out), *args]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (args, err)
        assert not out.exists()


def test_learning_from_actions_takes_the_priors_and_refuses_a_lens(cell_files, tmp_path, capsys, monkeypatch):
    """A dataset with actions and no joints: --intrinsics-prior and --marker-prior reach learn_from_actions
    (they were dropped before), and a lens model it cannot fit is one line, not silently the pinhole."""
    from dataclasses import replace

    import durablevs.learning.learn as learn_mod
    from durablevs.io.dataset import load_dataset

    train, _, _ = cell_files
    ds = load_dataset(train)
    assert ds.actions is not None
    actions_only = str(tmp_path / "actions.npz")
    replace(ds, joints=None).save(actions_only)
    seen = {}

    def fake(d, **kw):
        seen.update(kw)
        raise learn_mod.DVSError("stop here")

    monkeypatch.setattr(learn_mod, "learn_from_actions", fake)
    out = tmp_path / "m.json"
    assert main(["learn", actions_only, "--out", str(out), "--intrinsics-prior", "0.01", "0.004",
                 "--marker-prior", "50"]) == 2
    assert seen["intrinsics_prior"] == (0.01, 0.004) and seen["marker_prior"] == 50
    capsys.readouterr()
    assert main(["learn", actions_only, "--out", str(out), "--distortion", "radial"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fits the pinhole model only" in err[0] and not out.exists()
