"""dvs export: the URDF against the model (PyBullet, pinocchio, our reader), camera_info, extrinsics, the
datasheet flange and base, bad input and all-or-nothing output.

PyBullet's pip build stores and returns float32 (link positions come back as float32 values: checked below),
so it reproduces the chain to float32 precision (~1e-7 relative); the 1e-9 check is made with double-precision
URDF readers (pinocchio when installed, and ``io.export.read_urdf_chain``)."""

import contextlib
import io
import json
import os

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from durablevs.core.errors import DVSError
from durablevs.core.gauge import to_base_gauge
from durablevs.core.model import GAUGE, DVSModel, fk, structure
from durablevs.io.camera_info import read_camera_info
from durablevs.io.export import (
    export_model,
    marker_edge,
    metric_calibration,
    read_urdf_chain,
    write_dir_atomic,
)
from durablevs.io.model_file import save_model
from durablevs.sim.zoo import chain_fk, make_zoo_cell

EDGE = 0.04


def zoo_model(robot="ur5", seed=0):
    """A zoo cell and its true model in the learned gauge (d_1 into the base, the last row into the markers,
    |camera 0| = 1): its theta offsets are zero (UR5, iiwa7 datasheets)."""
    cell = make_zoo_cell(robot, 2, seed, marker_size=EDGE)
    dh = cell.arm.dh.copy()
    assert np.allclose(dh[:, 0], 0.0) and dh[-1, 2] == 0 and dh[-1, 3] == 0
    Tb = cell.T_world_base.copy()
    Tb = Tb @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, dh[0, 1]], [0, 0, 0, 1.0]])
    dh[0, 1] = 0.0
    p = cell.p_flange.copy()
    p[:, 2] += dh[-1, 1]
    dh[-1, 1] = 0.0
    P = to_base_gauge(Tb, dh, p, cell.K_true, cell.T_cam_world)
    return cell, DVSModel.from_params(P, gauge=GAUGE, image_size=cell.image_size)


def prismatic_model(seed=0):
    """A random R R P R model (metric: the slide moves q model units), with 2 markers."""
    r = np.random.default_rng(seed)
    dh = np.array([[0, 0, 0.3, 0], [0.2, 0.1, 0.25, np.pi], [0.1, 0, 0, 0.3], [0, 0, 0, 0]])
    p = r.normal(0, 0.05, (8, 3))
    Tc = np.stack([np.eye(4), np.eye(4)])
    Tc[:, :3, 3] = [[0.1, 0, 2.0], [-0.2, 0.1, 2.5]]
    return DVSModel.from_arrays(np.eye(4), dh, p, [[800, 800, 320, 240]] * 2, Tc, "RRPR",
                                image_size=[[640, 480]] * 2)


def model_points(model, q, scale):
    """The model's own flange poses (T, 4, 4) and feature positions (T, m, 3), times scale (torch FK)."""
    P = model.params()
    T = fk(torch.as_tensor(q), P.T_world_base, P.dh, P.joint_types)
    p = structure(T, P.p_ee).numpy() * scale
    T = T.numpy().copy()
    T[:, :3, 3] *= scale
    return T, p


def random_q(model, k=100, seed=0):
    return np.random.default_rng(seed).uniform(-np.pi, np.pi, (k, model.n)) * 0.9


def test_marker_edge_known_squares_and_an_outlier():
    r = np.random.default_rng(1)
    sq = np.array([[-1, 1, 0], [1, 1, 0], [1, -1, 0], [-1, -1, 0]]) * 0.5
    corners = []
    for k, s in enumerate([0.7, 0.7, 0.7, 1.4]):  # the last marker is wrong (twice the size)
        R = Rotation.random(random_state=k).as_matrix()
        corners.append(s * sq @ R.T + r.normal(0, 1, 3))
    edge, edges = marker_edge(np.concatenate(corners))
    assert edge == pytest.approx(0.7, rel=1e-12)
    assert edges[-1] == pytest.approx(1.4, rel=1e-12)
    with pytest.raises(DVSError, match="4 corners per marker"):
        marker_edge(np.zeros((6, 3)))


def test_scale_from_markers_is_metres():
    cell, model = zoo_model()
    cal = metric_calibration(model, EDGE)
    # the model's camera 0 is at distance 1: in metres it is the true camera's distance from dvs_base
    true_cam0 = np.linalg.inv(cell.T_cam_world[0])[:3, 3]
    o = cell.T_world_base[:3, 3] + cell.T_world_base[:3, 2] * cell.arm.dh[0, 1]
    assert cal.scale == pytest.approx(np.linalg.norm(true_cam0 - o), rel=1e-12)
    assert np.linalg.norm(cal.T_base_cam[0, :3, 3]) == pytest.approx(cal.scale, rel=1e-12)


def load_pybullet(path):
    pb = pytest.importorskip("pybullet")
    cid = pb.connect(pb.DIRECT)
    rid = pb.loadURDF(path, useFixedBase=True, physicsClientId=cid)
    info = [pb.getJointInfo(rid, j, physicsClientId=cid) for j in range(pb.getNumJoints(rid, physicsClientId=cid))]
    names = {i[12].decode(): i[0] for i in info}
    movable = [i[0] for i in info if i[2] != pb.JOINT_FIXED]
    return pb, cid, rid, names, movable


@pytest.mark.parametrize("kind", ["revolute", "prismatic"])
def test_urdf_in_pybullet_reproduces_the_model(tmp_path, kind):
    if kind == "revolute":
        model, scale = zoo_model()[1], None
        cal = export_model(model, str(tmp_path / "out"), EDGE)
        scale = cal.scale
    else:
        model = prismatic_model()
        cal = export_model(model, str(tmp_path / "out"))
        scale = 1.0
    q = random_q(model)
    if kind == "prismatic":
        q[:, 2] = np.random.default_rng(2).uniform(-0.5, 0.5, 100)
    T_ref, p_ref = model_points(model, q, scale)
    pb, cid, rid, names, movable = load_pybullet(str(tmp_path / "out" / "robot.urdf"))
    try:
        assert len(movable) == model.n
        err_T, err_p, reach, f32 = 0.0, 0.0, 0.0, True
        for t in range(len(q)):
            for i, j in enumerate(movable):
                pb.resetJointState(rid, j, q[t, i], physicsClientId=cid)
            st = pb.getLinkState(rid, names["flange"], computeForwardKinematics=1, physicsClientId=cid)
            R = Rotation.from_quat(st[5]).as_matrix()
            err_T = max(err_T, np.abs(np.array(st[4]) - T_ref[t, :3, 3]).max(), np.abs(R - T_ref[t, :3, :3]).max())
            f32 &= all(float(np.float32(v)) == v for v in st[4])
            for k in range(model.m):
                s2 = pb.getLinkState(rid, names[f"marker_{k // 4}_corner_{k % 4}"], computeForwardKinematics=1,
                                     physicsClientId=cid)
                err_p = max(err_p, np.abs(np.array(s2[4]) - p_ref[t, k]).max())
            reach = max(reach, np.abs(p_ref[t]).max())
    finally:
        pb.disconnect(cid)
    assert f32, "PyBullet returned double-precision positions: tighten the tolerance below to 1e-9"
    tol = 64 * np.finfo(np.float32).eps * max(reach, 1.0)  # float32 chain of ~20 transforms
    assert err_T < tol and err_p < tol, (err_T, err_p, tol)


def test_urdf_in_pinocchio_within_1e9(tmp_path):
    pin = pytest.importorskip("pinocchio", reason="pinocchio (comes with franky-sim) is not installed")
    for model, ms in ((zoo_model("iiwa7", 1)[1], EDGE), (prismatic_model(), None)):
        cal = export_model(model, str(tmp_path / "out"), ms)
        pm = pin.buildModelFromUrdf(str(tmp_path / "out" / "robot.urdf"))
        data = pm.createData()
        assert pm.nq == model.n + sum(cal.joint_types[i] == "R" and cal.limits is None for i in range(model.n))
        q = random_q(model, 100, 3)
        T_ref, p_ref = model_points(model, q, cal.scale)
        fl = pm.getFrameId("flange")
        corners = [pm.getFrameId(f"marker_{k // 4}_corner_{k % 4}") for k in range(model.m)]
        err = 0.0
        for t in range(len(q)):
            qp = []
            for j, typ in zip(q[t], cal.joint_types):  # continuous joints are (cos, sin) in pinocchio
                qp += [j] if typ == "P" else [np.cos(j), np.sin(j)]
            pin.framesForwardKinematics(pm, data, np.array(qp))
            err = max(err, np.abs(data.oMf[fl].homogeneous - T_ref[t]).max())
            err = max(err, max(np.abs(data.oMf[c].translation - p_ref[t, k]).max() for k, c in enumerate(corners)))
        assert err < 1e-9, err


def test_urdf_read_back_within_1e9(tmp_path):
    model = zoo_model("ur5", 2)[1]
    cal = export_model(model, str(tmp_path / "out"), EDGE)
    chain = read_urdf_chain(str(tmp_path / "out" / "robot.urdf"))
    assert chain.root == "base_link" and chain.tip.startswith("marker_")
    assert [j.kind for j in chain.joints] == ["continuous"] * 6
    q = random_q(model, 20)
    T_ref, p_ref = model_points(model, q, cal.scale)
    for t in range(len(q)):
        _, T_tip = chain.frames(q[t])  # the tip is a corner frame: rotation = the flange's
        k = int(chain.tip.split("_")[1]) * 4 + int(chain.tip.split("_")[3])
        assert np.abs(T_tip[:3, 3] - p_ref[t, k]).max() < 1e-9
        assert np.abs(T_tip[:3, :3] - T_ref[t, :3, :3]).max() < 1e-9
        assert np.abs(cal.fk(q[t : t + 1])[0] - T_ref[t]).max() < 1e-12


def test_camera_info_round_trip_and_extrinsics_project_like_the_model(tmp_path):
    cell, model = zoo_model("ur5", 3)
    cal = export_model(model, str(tmp_path / "out"), EDGE)
    for k in range(model.c):
        ci = read_camera_info(str(tmp_path / "out" / f"camera_{k}.yaml"))
        fx, fy, cx, cy = model.cameras.K[k].detach().numpy()
        assert ci["camera_name"] == f"camera_{k}" and ci["model"] == "plumb_bob"
        assert tuple(ci["image_size"]) == tuple(float(v) for v in cell.image_size[k])
        assert np.array_equal(ci["camera_matrix"], [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        assert np.array_equal(ci["projection_matrix"], [[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]])
        assert np.array_equal(ci["rectification_matrix"], np.eye(3))
        assert np.array_equal(ci["distortion"], np.zeros(5)) and ci["model"] == "plumb_bob"
    # the extrinsics file alone (parsed as text) + camera_info + the URDF's corners give the model's pixels
    text = open(tmp_path / "out" / "extrinsics.yaml").read().splitlines()
    tr = [json.loads(s.split(":", 1)[1]) for s in text if s.strip().startswith("translation")]
    rot = [json.loads(s.split(":", 1)[1]) for s in text if s.strip().startswith("rotation")]
    q = random_q(model, 10, 4)
    uv_model = model.predict_np(q)
    p_base = cal.corners_base(q)
    for k in range(model.c):
        R = Rotation.from_quat(rot[k]).as_matrix()
        p_cam = (p_base - np.array(tr[k])) @ R  # R^T (p - t)
        K = model.cameras.K[k].detach().numpy()
        uv = np.stack([K[0] * p_cam[..., 0] / p_cam[..., 2] + K[2], K[1] * p_cam[..., 1] / p_cam[..., 2] + K[3]], -1)
        ok = np.isfinite(uv_model[:, k, :, 0])
        assert np.abs(uv[ok] - uv_model[:, k][ok]).max() < 1e-6
    he = open(tmp_path / "out" / "handeye_camera_0.yaml").read()
    assert "eye_on_hand: false" in he and "robot_base_frame: base_link" in he


def datasheet_urdf(cell, path, tool_roll=0.3):
    """A URDF written straight from the zoo arm's DH rows (joint i's origin = Tx(a_{i-1}) Rx(alpha_{i-1}) Tz(d_i),
    axis z) with a tool0 rolled by ``tool_roll`` about the last axis: independent of io.export."""
    dh = cell.arm.dh
    L = ['<?xml version="1.0"?>', '<robot name="ds">', '<link name="base"/>']
    prev, a0, al0 = "base", 0.0, 0.0
    for i, (_, d, a, al) in enumerate(dh):
        xyz = f"{float(a0)!r} {float(-np.sin(al0) * d)!r} {float(np.cos(al0) * d)!r}"
        L += [f'<link name="l{i}"/>', f'<joint name="j{i}" type="revolute"><parent link="{prev}"/>'
              f'<child link="l{i}"/><origin xyz="{xyz}" rpy="{float(al0)!r} 0 0"/><axis xyz="0 0 1"/>'
              f'<limit lower="{-2.0 - i!r}" upper="{2.0 + i!r}" effort="1" velocity="1"/></joint>']
        prev, a0, al0 = f"l{i}", a, al
    L += ['<link name="tool0"/>', f'<joint name="t" type="fixed"><parent link="{prev}"/><child link="tool0"/>'
          f'<origin xyz="{float(a0)!r} 0 0" rpy="{float(al0)!r} 0 {tool_roll!r}"/></joint>', "</robot>"]
    path.write_text("\n".join(L))
    return str(path)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_datasheet_base_and_flange_give_the_true_chain(tmp_path, robot):
    cell, model = zoo_model(robot, 4)
    urdf = datasheet_urdf(cell, tmp_path / "ds.urdf")
    cal = metric_calibration(model, EDGE, base_height=float(cell.arm.dh[0, 1]), flange_urdf=urdf)
    q = cell.sample_joints(30, np.random.default_rng(0))
    roll = np.eye(4)
    roll[:3, :3] = Rotation.from_euler("z", 0.3).as_matrix()
    T_true = chain_fk(cell.arm.dh, cell.arm.types, q) @ roll
    assert np.abs(cal.fk(q) - T_true).max() < 1e-9
    # the corners in the (rolled) flange frame, and the cameras in the datasheet base frame
    assert np.abs(roll[:3, :3] @ cal.p_flange.T - cell.p_flange.T).max() < 1e-9
    T_base_cam_true = np.linalg.inv(cell.T_world_base) @ np.linalg.inv(cell.T_cam_world)
    assert np.abs(cal.T_base_cam - T_base_cam_true).max() < 1e-9
    assert cal.limits is not None and cal.limits[1, 1] == 3.0


def test_bad_input_one_line_errors(tmp_path):
    model = zoo_model()[1]
    with pytest.raises(DVSError, match="--marker-size METRES is needed"):
        metric_calibration(model)
    with pytest.raises(DVSError, match="positive length"):
        metric_calibration(model, -0.04)
    bad = DVSModel.from_arrays(np.eye(4), model.kinematics.dh.detach().numpy(), np.zeros((5, 3)),
                               [[800, 800, 320, 240]], np.eye(4)[None])
    with pytest.raises(DVSError, match="4 corners per marker"):
        metric_calibration(bad, 0.04)
    with pytest.raises(DVSError, match="no such file"):
        metric_calibration(model, 0.04, flange_urdf=str(tmp_path / "none.urdf"))
    (tmp_path / "x.urdf").write_text("<robot><joint name='j' type='floating'><parent link='a'/>"
                                     "<child link='b'/></joint></robot>")
    with pytest.raises(DVSError, match="floating"):
        metric_calibration(model, 0.04, flange_urdf=str(tmp_path / "x.urdf"))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(DVSError, match="not a dvs export"):
        export_model(model, str(other), EDGE)
    assert os.listdir(other) == ["notes.txt"]


def test_no_partial_output_on_failure(tmp_path):
    files = {"a.yaml": "x\n", "b.yaml": None}  # writing None fails after a.yaml is written
    with pytest.raises(TypeError):
        write_dir_atomic(str(tmp_path / "out"), files)  # type: ignore[arg-type]
    assert os.listdir(tmp_path) == []
    write_dir_atomic(str(tmp_path / "out"), {"a.yaml": "1\n"})
    with pytest.raises(TypeError):
        write_dir_atomic(str(tmp_path / "out"), {"c.yaml": "2\n", "d.yaml": None})  # type: ignore[dict-item]
    assert sorted(os.listdir(tmp_path)) == ["out"]  # the earlier export is kept whole
    assert sorted(os.listdir(tmp_path / "out")) == [".dvs-export", "a.yaml"]
    write_dir_atomic(str(tmp_path / "out"), {"c.yaml": "2\n"})  # an earlier export is replaced as a whole
    assert sorted(os.listdir(tmp_path / "out")) == [".dvs-export", "c.yaml"]


def run_dvs(argv):
    from durablevs.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_cli_export(tmp_path):
    model = zoo_model()[1]
    save_model(model, str(tmp_path / "m.json"))
    rc, out, _ = run_dvs(["export", str(tmp_path / "m.json"), "--marker-size", "0.04", "--out",
                          str(tmp_path / "cal"), "--json"])
    assert rc == 0
    r = json.loads(out)
    assert r["files"] == ["camera_0.yaml", "camera_1.yaml", "extrinsics.yaml", "handeye_camera_0.yaml",
                          "handeye_camera_1.yaml", "markers.yaml", "robot.urdf"]
    assert r["metres_per_model_unit"] == pytest.approx(metric_calibration(model, 0.04).scale, rel=1e-12)
    rc, _, err = run_dvs(["export", str(tmp_path / "m.json"), "--out", str(tmp_path / "cal2")])
    assert rc == 2 and err.count("\n") == 1 and "--marker-size" in err
    assert not (tmp_path / "cal2").exists()


def test_cli_help_is_light_and_handeye_eval_bad_input(tmp_path):
    import subprocess
    import sys

    code = ("import sys; from durablevs.cli.main import main\n"
            "try:\n    main(['export', '--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted({'numpy', 'torch', 'cv2', 'scipy'} & set(sys.modules)))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"
    rc, _, err = run_dvs(["handeye-eval", "--cells", "0"])
    assert rc == 2 and err.count("\n") == 1
    rc, _, err = run_dvs(["handeye-eval", "--render", str(tmp_path / "none.json"), "--md", str(tmp_path / "x.md")])
    assert rc == 2 and "not a handeye-eval results file" in err and not (tmp_path / "x.md").exists()
