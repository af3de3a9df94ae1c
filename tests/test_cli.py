import json
import os
import subprocess
import sys

import numpy as np
import pytest


def _dvs(*args):
    r = subprocess.run([sys.executable, "-m", "durablevs.cli", *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return r


def test_synth_learn_eval_predict_end_to_end(tmp_path):
    tr, te, mod, true, pred = (str(tmp_path / f) for f in ("tr.npz", "te.npz", "m.json", "true.json", "p.npz"))
    _dvs(
        "synth",
        "--robot",
        "xarm6",
        "--cameras",
        "2",
        "--samples",
        "30",
        "--seed",
        "4",
        "--noise",
        "0.4",
        "--out",
        tr,
        "--test-out",
        te,
        "--test-samples",
        "40",
        "--true-model-out",
        true,
    )
    r = _dvs("learn", tr, "--out", mod, "--json")
    out = json.loads(r.stdout)  # --json: exactly one JSON object on stdout
    assert out["method"] == "dvs" and [s["stage"][0] for s in out["stages"][:3]] == ["a", "b", "c"]
    assert all(s["stage"].startswith("c (distortion ") for s in out["stages"][3:])  # the lens choice's fits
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


# ---------------------------------------------------------------------------------------------------
# parsing loads nothing heavy: --help and argument errors answer at once


def _imported(*args):
    """Top-level modules a ``python -X importtime -m durablevs.cli ARGS`` run imported (its exit status too)."""
    r = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "durablevs.cli", *args], capture_output=True, text=True
    )
    mods = {ln.split("|")[-1].strip().split(".")[0] for ln in r.stderr.splitlines() if ln.startswith("import time:")}
    return r.returncode, mods, [ln for ln in r.stderr.splitlines() if not ln.startswith("import time:")]


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["learn", "--help"],
        ["servo-eval", "--help"],
        ["markers", "--help"],
        ["reproduce", "table1", "--help"],
        ["learn"],
        ["synth", "--samples", "x"],
    ],
)
def test_parsing_imports_no_numpy_torch_or_cv2(args):
    rc, mods, err = _imported(*args)
    assert rc == (0 if "--help" in args else 2)
    assert not mods & {"numpy", "torch", "cv2", "scipy", "matplotlib"}, sorted(mods & {"numpy", "torch", "cv2"})
    if rc == 2:
        assert len(err) == 1 and err[0].startswith("dvs: error: ")  # one line


# ---------------------------------------------------------------------------------------------------
# dvs markers


def test_markers_png_true_size_and_detected(tmp_path):
    import cv2

    from durablevs.vision.markers import detect_markers

    out = tmp_path / "m.png"
    r = _dvs("markers", "--ids", "0-3,7", "--size", "0.03", "--dpi", "200", "--out", str(out), "--json")
    info = json.loads(r.stdout)
    assert info["out"] == [str(out)] and info["ids"] == [0, 1, 2, 3, 7] and info["pages"] == 1
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(0.297 / 0.0254 * 200), round(0.210 / 0.0254 * 200))  # A4 at 200 dpi
    uv = detect_markers(img, [0, 1, 2, 3, 7]).reshape(5, 4, 2)
    assert np.isfinite(uv).all()  # every requested id is found
    side = np.linalg.norm(uv - np.roll(uv, -1, axis=1), axis=-1)  # the four sides of each black square
    assert np.abs(side - 0.03 * 200 / 0.0254).max() <= 1.0
    # the detector itself, not only our wrapper
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, found, _ = det.detectMarkers(img)
    assert sorted(np.asarray(found).ravel().tolist()) == [0, 1, 2, 3, 7]


def test_markers_several_pages_and_pdf(tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "m.pdf"
    info = json.loads(_dvs("markers", "--ids", "0-11", "--size", "0.05", "--out", str(out), "--json").stdout)
    assert info["pages"] == 2 and out.read_bytes().startswith(b"%PDF")
    png = tmp_path / "p.png"
    info = json.loads(
        _dvs("markers", "--ids", "0-11", "--size", "0.05", "--dpi", "60", "--out", str(png), "--json").stdout
    )
    assert info["out"] == [str(tmp_path / "p-1.png"), str(tmp_path / "p-2.png")]
    assert all(os.path.exists(p) for p in info["out"])


@pytest.mark.parametrize(
    "args",
    [
        ["--ids", "0-3x", "--size", "0.04"],
        ["--ids", "3-1", "--size", "0.04"],
        ["--ids", "1,1", "--size", "0.04"],
        ["--ids", "48-52", "--size", "0.04"],
        ["--ids", "0-3", "--size", "0"],
        ["--ids", "0-3", "--size", "-0.04"],
        ["--ids", "0-3", "--size", "0.5"],
        ["--ids", "0-3", "--size", "abc"],
    ],
)
def test_markers_bad_input_is_one_line_and_no_file(tmp_path, args):
    out = tmp_path / "m.png"
    r = subprocess.run(
        [sys.executable, "-m", "durablevs.cli", "markers", *args, "--out", str(out)], capture_output=True, text=True
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("dvs: error: ")
    assert list(tmp_path.iterdir()) == []


def test_markers_pdf_without_matplotlib_says_so(tmp_path, monkeypatch, capsys):
    from durablevs.cli.main import main

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    assert main(["markers", "--ids", "0", "--size", "0.04", "--out", str(tmp_path / "m.pdf")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "matplotlib" in err
    assert list(tmp_path.iterdir()) == []


def test_learn_a_scara_cell_with_its_prismatic_axis(tmp_path):
    tr, te, mod, true = (str(tmp_path / f) for f in ("tr.npz", "te.npz", "m.json", "true.json"))
    _dvs("synth", "--robot", "scara", "--samples", "50", "--seed", "0", "--noise", "0.4", "--out", tr,
         "--test-out", te, "--test-samples", "60", "--true-model-out", true)
    out = json.loads(_dvs("learn", tr, "--out", mod, "--json").stdout)
    assert out["joint_types"] == "RRPR" and out["joint_types_source"] == "dataset"
    assert json.loads(open(mod).read())["joint_types"] == "RRPR"
    ours = json.loads(_dvs("eval", mod, te, "--json").stdout)
    floor = json.loads(_dvs("eval", true, te, "--json").stdout)
    assert ours["mean"] < 1.1 * floor["mean"]
    for bad in ("RRXR", "RRP"):
        r = subprocess.run([sys.executable, "-m", "durablevs.cli", "learn", tr, "--out", mod, "--joint-types", bad],
                           capture_output=True, text=True)
        assert r.returncode != 0 and "--joint-types" in r.stderr and len(r.stderr.strip().splitlines()) == 1
