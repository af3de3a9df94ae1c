"""The eye-in-hand / mixed zoo generator (sim/zoo_hand.py): independence, shapes, visibility, sampling rules,
viewpoint diversity, mounts and the truth in the mount convention."""

from __future__ import annotations

import ast
import pathlib

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from durablevs.core import kernels
from durablevs.core.errors import DVSError
from durablevs.core.model import DVSModel, predict
from durablevs.io.dataset import load_dataset
from durablevs.sim import zoo_hand
from durablevs.sim.zoo import chain_fk
from durablevs.sim.zoo_hand import HandCell, inv_T, make_hand_cell

ALLOWED = {"durablevs.io.dataset", "durablevs.core.errors", "durablevs.sim.zoo"}


def test_zoo_hand_imports_nothing_of_the_model():
    tree = ast.parse(pathlib.Path(zoo_hand.__file__).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add(node.module or "")
    ours = {m for m in found if m.split(".")[0] == "durablevs"}
    assert ours and ours <= ALLOWED, ours - ALLOWED


@pytest.mark.parametrize("robot,rig", [("ur5", "hand"), ("iiwa7", "mixed"), ("random6", "hand"),
                                       ("random6", "mixed")])
def test_shapes_mounts_and_every_sample_sees_two_board_markers(robot, rig):
    cell = make_hand_cell(robot, seed=1, rig=rig)
    ds = cell.dataset(20, seed=3, noise=0.4)
    c = 1 if rig == "hand" else 2
    assert ds.pixels.shape == (20, c, cell.m, 2) and ds.joints.shape == (20, cell.n)
    assert ds.intrinsics.shape == (c, 4) and ds.image_size.shape == (c, 2)
    assert (ds.camera_mount, ds.feature_mount) == (cell.camera_mount, cell.feature_mount)
    assert (ds.camera_mounts, ds.feature_mounts) == (cell.camera_mount, cell.feature_mount)
    assert cell.camera_mount == ("H" if rig == "hand" else "HW")
    nb = cell.info["board_markers"]
    assert 4 <= nb <= 8
    assert cell.feature_mount == ("E" * cell.k + "W" * 4 * nb) and (cell.k > 0) == (rig == "mixed")
    seen = ds.extra["true_pixels"][..., 0]
    markers_seen = np.isfinite(seen[:, 0, cell.k:]).reshape(20, nb, 4).all(-1).sum(-1)
    assert (markers_seen >= 2).all()
    # features come in whole markers
    fin = np.isfinite(seen).reshape(20, c, -1, 4)
    assert (fin.all(-1) == fin.any(-1)).all()
    if rig == "mixed":  # the fixed camera sees a flange marker in every sample
        assert np.isfinite(seen[:, 1, : cell.k]).reshape(20, -1, 4).all(-1).any(-1).all()
        assert not np.isfinite(seen[:, 0, : cell.k]).any()  # the hand camera does not focus on its own flange
    rel = np.abs(ds.intrinsics[:, :2] / cell.K_true[:, :2] - 1)
    assert 0 < rel.max() < 0.1
    noise = (ds.pixels - ds.extra["true_pixels"])[ds.observed]
    assert 0.3 < noise.std() < 0.5


@pytest.mark.parametrize("robot", ["ur5", "iiwa7", "random6"])
def test_the_cell_is_as_specified(robot):
    for seed in range(3):
        cell = make_hand_cell(robot, seed)
        t = cell.T_ee_cam[:3, 3]
        assert 0.03 - 1e-12 <= np.linalg.norm(t) <= 0.10 + 1e-12
        assert np.degrees(np.arccos(cell.T_ee_cam[2, 2])) <= 20 + 1e-9  # optical axis vs the tool axis
        assert 500 <= cell.K_true[0, 0] / 0.99 and cell.K_true[0, 1] <= 1000
        assert tuple(cell.image_size[0]) in {tuple(map(float, s)) for s in zoo_hand.IMAGE_SIZES}
        W, H = cell.image_size[0]
        assert abs(cell.K_true[0, 2] - W / 2) <= 0.02 * W and abs(cell.K_true[0, 3] - H / 2) <= 0.02 * H
        # at home the board is in front of the hand camera, 0.3-0.7 m away
        T_cam_world = cell.camera_poses(cell.arm.home[None])[0, 0]
        ctr = T_cam_world[:3, :3] @ cell.board_centre + T_cam_world[:3, 3]
        assert ctr[2] > 0 and 0.3 - 1e-9 <= np.linalg.norm(ctr) <= 0.7 + 1e-9
        # the board: square markers of 3-6 cm on one plane within a 25 cm square
        p = cell.p_world.reshape(-1, 4, 3)
        side = np.linalg.norm(p[:, 1] - p[:, 0], axis=1)
        assert np.allclose(side, side[0]) and 0.03 * 0.5 <= side[0] <= 0.06
        off = (cell.p_world - cell.board_centre) @ cell.board_normal
        assert np.abs(off).max() < 1e-12
        assert np.ptp(cell.p_world @ np.linalg.svd(cell.p_world - cell.board_centre)[2][:2].T, 0).max() <= 0.25 * 1.5


def test_project_is_the_pinhole_projection_of_the_moving_camera():
    cell = make_hand_cell("ur5", 0, "mixed")
    q = cell.sample_joints(6, np.random.default_rng(2))
    T_world_ee = cell.T_world_base @ chain_fk(cell.arm.dh, cell.arm.types, q)
    px = cell.project(q)
    for t in range(len(q)):
        cams = [cell.T_cam_ee @ inv_T(T_world_ee[t]), cell.T_cam_world[1]]
        pts = np.concatenate([cell.p_flange @ T_world_ee[t, :3, :3].T + T_world_ee[t, :3, 3], cell.p_world])
        for i, Tc in enumerate(cams):
            pc = pts @ Tc[:3, :3].T + Tc[:3, 3]
            fx, fy, cx, cy = cell.K_true[i]
            uv = np.stack([fx * pc[:, 0] / pc[:, 2] + cx, fy * pc[:, 1] / pc[:, 2] + cy], -1)
            obs = np.isfinite(px[t, i, :, 0])
            np.testing.assert_allclose(px[t, i][obs], uv[obs], atol=1e-9)
            front = pc[:, 2] > 0
            np.testing.assert_allclose(cell.project_all(q)[t, i][front], uv[front], atol=1e-9)
    # a world feature in the fixed camera stays put
    wf = np.isfinite(px[:, 1, cell.k:, 0]).all(0)
    if wf.any():
        assert np.ptp(px[:, 1, cell.k:][:, wf], axis=0).max() < 1e-9


def _one_marker_hand_cell(angle_deg, dist=0.5, lateral=0.0, f=600.0, image=(640, 480)):
    """A 1-joint prismatic arm that does not move; the hand camera at the flange looking along +z; one 5 cm
    marker ``dist`` m ahead, ``lateral`` m to the side, its normal ``angle_deg`` from the ray to the camera."""
    from durablevs.sim.zoo import ArmSpec

    arm = ArmSpec("one", np.zeros((1, 4)), "P", np.zeros(1), np.zeros(1), np.array([[-1.0, 1.0]]))
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about y
    nrm = R @ np.array([0, 0, -1.0])
    h = 0.025
    sq = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]]) @ R.T
    p = sq + np.array([lateral, 0, dist])
    K = np.array([[f, f, image[0] / 2, image[1] / 2]])
    return HandCell(arm, np.eye(4), np.eye(4), p, nrm[None], np.zeros((0, 3)), np.zeros((0, 3)), K, K.copy(),
                    np.eye(4)[None], np.array([image], float))


@pytest.mark.parametrize("angle,seen", [(0, True), (60, True), (74, True), (76, False), (120, False)])
def test_visibility_follows_the_view_angle_rule(angle, seen):
    cell = _one_marker_hand_cell(angle)
    assert bool(cell.visible(np.zeros((1, 1))).all()) is seen


def test_outside_the_image_too_near_or_behind_is_not_seen():
    assert _one_marker_hand_cell(0).visible(np.zeros((1, 1))).all()
    # 0.3 m off-axis at 0.5 m with f = 600 px: 360 px from the centre of a 640 px wide image
    assert not _one_marker_hand_cell(0, lateral=0.3).visible(np.zeros((1, 1))).any()
    assert not _one_marker_hand_cell(0, dist=0.15).visible(np.zeros((1, 1))).any()  # nearer than min_depth
    behind = _one_marker_hand_cell(180, dist=-0.5)  # behind the camera, facing it
    assert not behind.visible(np.zeros((1, 1))).any()
    assert np.isnan(behind.project_all(np.zeros((1, 1)))).all()


@pytest.mark.parametrize("robot", ["ur5", "iiwa7", "random6"])
def test_samples_obey_the_distance_rule_and_see_the_board_from_many_directions(robot):
    cell = make_hand_cell(robot, 2)
    q = cell.sample_joints(50, np.random.default_rng(0))
    T_cam_world = cell.camera_poses(q)[:, 0]
    ctr = np.einsum("tij,j->ti", T_cam_world[:, :3, :3], cell.board_centre) + T_cam_world[:, :3, 3]
    dist = np.linalg.norm(ctr, axis=1)
    assert (ctr[:, 2] > 0).all() and (dist >= 0.25).all() and (dist <= 0.9).all()
    d = cell.view_directions(q)
    ax, ay = np.degrees(np.arctan2(d[:, 0], d[:, 2])), np.degrees(np.arctan2(d[:, 1], d[:, 2]))
    for a in (ax, ay):  # the board seen from directions spanning about +-20 deg or more on both axes
        assert np.ptp(a) >= 40, np.ptp(a)
    # and the camera's rotation varies about every axis (hand-eye needs it)
    R_cam_world = T_cam_world[:, :3, :3]
    rv = Rotation.from_matrix(R_cam_world @ R_cam_world[0].T).as_rotvec()  # relative to the first sample
    assert (np.degrees(rv.std(0)) > 5).all()
    # hard cases: in some views the board centre projects into the outer quarter of the image
    fx, fy, cx, cy = cell.K_true[0]
    W, H = cell.image_size[0]
    u, v = fx * ctr[:, 0] / ctr[:, 2] + cx, fy * ctr[:, 1] / ctr[:, 2] + cy
    edge = (np.abs(u - W / 2) > 0.25 * W) | (np.abs(v - H / 2) > 0.25 * H)
    assert 0.05 <= edge.mean() <= 0.8


def test_a_tilted_board_is_not_planar_and_still_sampled():
    cell = make_hand_cell("ur5", 1, board_tilt=15.0)
    off = (cell.p_world - cell.board_centre) @ cell.board_normal
    assert np.abs(off).max() > 1e-3
    angles = np.degrees(np.arccos(np.clip(cell.normals_world @ cell.board_normal, -1, 1)))
    assert 1 < angles.max() <= 30  # each marker within 15 deg of the plane normal, the mean normal between
    assert cell.accepted(cell.sample_joints(10, np.random.default_rng(0))).all()


def test_dataset_round_trip_and_determinism(tmp_path):
    cell = make_hand_cell("iiwa7", 4, "mixed")
    ds = cell.dataset(8, seed=1)
    again = make_hand_cell("iiwa7", 4, "mixed").dataset(8, seed=1)
    np.testing.assert_array_equal(ds.pixels, again.pixels)
    path = str(tmp_path / "d.npz")
    ds.save(path)
    back = load_dataset(path)
    np.testing.assert_array_equal(back.pixels, ds.pixels)
    assert (back.camera_mount, back.feature_mount) == (cell.camera_mount, cell.feature_mount)
    np.testing.assert_array_equal(back.extra["true_pixels"], ds.extra["true_pixels"])


def test_one_sample_and_two_markers_work():
    cell = make_hand_cell("random6", 2, markers=2)
    ds = cell.dataset(1, seed=0)
    assert ds.pixels.shape == (1, 1, 8, 2) and ds.actions.shape == (0, cell.n)
    assert np.isfinite(ds.pixels).all()


def test_target_views_are_accepted_samples_with_their_pixels():
    cell = make_hand_cell("ur5", 3)
    q, px = cell.target_views(5, seed=0)
    assert q.shape == (5, cell.n) and px.shape == (5, 1, cell.m, 2)
    assert cell.accepted(q).all()
    np.testing.assert_array_equal(px, cell.project(q))
    assert not np.array_equal(q, cell.target_views(5, seed=1)[0])


def test_bad_rig_and_markers_are_one_line_errors():
    with pytest.raises(DVSError, match="rig"):
        make_hand_cell("ur5", rig="eye")
    for bad in (1, 9):
        with pytest.raises(DVSError, match="markers"):
            make_hand_cell("ur5", markers=bad)
    with pytest.raises(DVSError, match="robot"):
        make_hand_cell("random9")


@pytest.mark.parametrize("robot,rig", [("ur5", "hand"), ("iiwa7", "mixed"), ("random6", "mixed"), ("scara", "mixed")])
def test_true_arrays_reproduce_project_through_the_model(robot, rig):
    """Independent implementations of one cell: core.model (torch) and core.kernels (numpy) against this
    module's numpy chain + cv2."""
    cell = make_hand_cell(robot, 5, rig)
    q = cell.sample_joints(10, np.random.default_rng(1))
    A = cell.true_arrays()
    t = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in A.items() if isinstance(v, np.ndarray)}
    uv = predict(torch.as_tensor(q), t["T_world_base"], t["dh"], t["p_ee"], t["K"], t["T_cam_world"],
                 joint_types=A["joint_types"], camera_mount=A["camera_mount"], feature_mount=A["feature_mount"])[0]
    px = cell.project(q)
    obs = np.isfinite(px[..., 0])
    np.testing.assert_allclose(uv.numpy()[obs], px[obs], atol=1e-6)
    model = DVSModel.from_arrays(A["T_world_base"], A["dh"], A["p_ee"], A["K"], A["T_cam_world"],
                                 joint_types=A["joint_types"], camera_mount=A["camera_mount"],
                                 feature_mount=A["feature_mount"], gauge="true")
    np.testing.assert_allclose(model.predict_np(q)[obs], px[obs], atol=1e-6)
    KA = kernels.ModelArrays(A["T_world_base"], A["dh"], A["p_ee"], A["K"], A["T_cam_world"],
                             joint_types=A["joint_types"], camera_mount=A["camera_mount"],
                             feature_mount=A["feature_mount"])
    np.testing.assert_allclose(kernels.predict(KA, q)[0][obs], px[obs], atol=1e-6)
    np.testing.assert_allclose(kernels.pixels(KA, cell.T_world_ee(q))[0][obs], px[obs], atol=1e-6)


def test_stats_section_renders_the_measured_rows():
    from durablevs.experiments.zoo_hand_stats import run, section

    d = run(("ur5",), cells=1, samples=12)
    assert [r["rig"] for r in d["rows"]] == ["hand", "mixed"]
    assert all(r["board_markers_seen_min"] >= 2 for r in d["rows"])
    text = section(d)
    assert "| ur5 | hand |" in text and "| ur5 | mixed |" in text and d["command"] in text


@pytest.mark.parametrize("robot", ["ur5", "random6"])
def test_opencv_hand_eye_recovers_T_ee_cam_from_the_pixels(robot):
    """An outside check of the frames: per-sample cv2.solvePnP of the board + cv2.calibrateHandEye (Tsai) on the
    flange poses give back the cell's T_ee_cam (camera-to-gripper in OpenCV's words)."""
    import cv2

    cell = make_hand_cell(robot, 0)
    q = cell.sample_joints(15, np.random.default_rng(0))
    px = cell.project(q)
    T_world_ee = cell.T_world_ee(q)
    fx, fy, cx, cy = cell.K_true[0]
    Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    R_target, t_target = [], []
    for t in range(len(q)):
        ok = np.isfinite(px[t, 0, :, 0])
        _, rv, tv = cv2.solvePnP(cell.p_world[ok], px[t, 0, ok], Km, None)
        R_target.append(cv2.Rodrigues(rv)[0])
        t_target.append(tv.ravel())
    R, t = cv2.calibrateHandEye(list(T_world_ee[:, :3, :3]), list(T_world_ee[:, :3, 3]), R_target, t_target)
    np.testing.assert_allclose(R, cell.T_ee_cam[:3, :3], atol=1e-6)
    np.testing.assert_allclose(t.ravel(), cell.T_ee_cam[:3, 3], atol=1e-6)


@pytest.mark.parametrize("rig", ["hand", "mixed"])
def test_true_arrays_follow_the_mount_convention(rig):
    """The convention written out in numpy from the arrays alone: a hand camera k sees a world feature j at
    K T_cam_ee inv(T_world_ee(q)) p_world, a fixed camera sees a flange feature at K T_cam_world T_world_ee(q) p_ee."""
    cell = make_hand_cell("iiwa7", 6, rig)
    A = cell.true_arrays()
    assert A["p_ee"].shape == (cell.m, 3) and A["T_cam_world"].shape == (cell.c, 4, 4) and A["K"].shape == (cell.c, 4)
    q = cell.sample_joints(5, np.random.default_rng(0))
    T_world_ee = A["T_world_base"] @ chain_fk(A["dh"], A["joint_types"], q)
    px = cell.project(q)
    for k, cm in enumerate(A["camera_mount"]):
        for j, fm in enumerate(A["feature_mount"]):
            p = np.r_[A["p_ee"][j], 1.0]
            if cm == "H":
                T = A["T_cam_world"][k] @ (inv_T(T_world_ee) if fm == "W" else np.eye(4))
            else:
                T = A["T_cam_world"][k] @ (T_world_ee if fm == "E" else np.eye(4))
            pc = np.broadcast_to((T @ p)[..., :3], (len(q), 3))
            fx, fy, cx, cy = A["K"][k]
            uv = np.stack([fx * pc[..., 0] / pc[..., 2] + cx, fy * pc[..., 1] / pc[..., 2] + cy], -1)
            obs = np.isfinite(px[:, k, j, 0])
            np.testing.assert_allclose(px[:, k, j][obs], uv[obs], atol=1e-9)
    assert np.isfinite(px[:, 0, cell.k:, 0]).any()
