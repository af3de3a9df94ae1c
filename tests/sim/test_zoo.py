"""The zoo generator (sim/zoo.py): its chain, cameras and visibility on cases with known answers."""

from __future__ import annotations

import ast
import pathlib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from durablevs.io.dataset import load_dataset
from durablevs.sim import zoo
from durablevs.sim.zoo import ArmSpec, ZooCell, chain_fk, dh_link, make_zoo_cell, shuffled

ALLOWED = {"durablevs.io.dataset", "durablevs.core.errors"}


def test_zoo_imports_nothing_of_the_model():
    tree = ast.parse(pathlib.Path(zoo.__file__).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add(node.module or "")
    ours = {m for m in found if m.split(".")[0] == "durablevs"}
    assert ours and ours <= ALLOWED, ours - ALLOWED


def test_dh_link_is_rz_tz_tx_rx():
    th, d, a, al = 0.7, 0.12, -0.3, -1.1

    def T(R=None, t=(0, 0, 0)):
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = np.eye(3) if R is None else R, t
        return M

    expect = (T(Rotation.from_euler("z", th).as_matrix()) @ T(t=(0, 0, d)) @ T(t=(a, 0, 0))
              @ T(Rotation.from_euler("x", al).as_matrix()))
    np.testing.assert_allclose(dh_link(th, d, a, al), expect, atol=1e-15)


def test_planar_two_link_closed_form():
    a1, a2 = 0.4, 0.25
    dh = np.array([[0, 0, a1, 0], [0, 0, a2, 0]], float)
    q = np.array([[0.3, -0.9], [1.2, 0.4], [-2.0, 2.5]])
    T = chain_fk(dh, "RR", q)
    x = a1 * np.cos(q[:, 0]) + a2 * np.cos(q.sum(1))
    y = a1 * np.sin(q[:, 0]) + a2 * np.sin(q.sum(1))
    np.testing.assert_allclose(T[:, :3, 3], np.stack([x, y, np.zeros(3)], 1), atol=1e-14)
    np.testing.assert_allclose(np.arctan2(T[:, 1, 0], T[:, 0, 0]), np.angle(np.exp(1j * q.sum(1))), atol=1e-14)


def test_prismatic_joint_moves_the_flange_by_q_along_its_axis():
    dh = np.array([[0.3, 0.1, 0.2, 0.5], [0.0, 0.05, 0.1, 0.0]])
    q0, q1 = np.array([[0.4, 0.02]]), np.array([[0.4, 0.09]])
    T0, T1 = chain_fk(dh, "RP", q0)[0], chain_fk(dh, "RP", q1)[0]
    z1 = chain_fk(dh[:1], "R", q0[:, :1])[0][:3, 2]  # the prismatic axis is z of frame 1
    np.testing.assert_allclose(T1[:3, 3] - T0[:3, 3], 0.07 * z1, atol=1e-15)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-15)


def test_gantry_axes_are_orthogonal_and_scara_is_rrpr():
    g = zoo.make_arm("gantry", 1)
    assert g.types.startswith("PPP") and 4 <= g.n <= 6
    zs = [np.eye(3)[:, 2]]
    for i in range(2):
        zs.append(chain_fk(g.dh[: i + 1], g.types[: i + 1], g.home[None, : i + 1])[0][:3, 2])
    np.testing.assert_allclose(np.array(zs) @ np.array(zs).T, np.eye(3), atol=1e-12)
    s = zoo.make_arm("scara", 0)
    assert s.types == "RRPR"
    z1 = chain_fk(s.dh[:1], "R", s.home[None, :1])[0][:3, 2]
    assert abs(abs(z1[2]) - 1) < 1e-12  # second revolute axis vertical, parallel to the first


def test_planar_features_stay_in_their_horizontal_planes():
    cell = make_zoo_cell("planar", 2, seed=3)
    q = cell.sample_joints(20, np.random.default_rng(0))
    p_base = np.einsum("ij,tmj->tmi", np.linalg.inv(cell.T_world_base)[:3, :3],
                       cell.features_world(q) - cell.T_world_base[:3, 3])
    assert np.ptp(p_base[..., 2], axis=0).max() < 1e-12


def _one_marker_cell(cam_dir, size=0.05, image=(640, 480), f=600.0, dist=1.0):
    """A 1-joint prismatic arm at rest, one marker at the flange facing +z, one camera at ``dist`` along
    ``cam_dir`` looking at the marker."""
    arm = ArmSpec("one", np.zeros((1, 4)), "P", np.zeros(1), np.zeros(1), np.array([[-1.0, 1.0]]))
    h = size / 2
    p = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    d = np.asarray(cam_dir, float) / np.linalg.norm(cam_dir)
    Tc = zoo.look_at_camera(dist * d, np.zeros(3))
    K = np.array([[f, f, image[0] / 2, image[1] / 2]])
    return ZooCell(arm, np.eye(4), p, np.array([[0, 0, 1.0]]), K, K.copy(), np.zeros((1, 5)), Tc[None],
                   np.array([image], float))


@pytest.mark.parametrize("angle,seen", [(0, True), (60, True), (74, True), (76, False), (120, False)])
def test_visibility_follows_the_facing_rule(angle, seen):
    a = np.radians(angle)
    cell = _one_marker_cell([np.sin(a), 0.0, np.cos(a)])
    assert bool(cell.visible(np.zeros((1, 1))).all()) is seen


def test_marker_outside_the_image_or_behind_is_not_seen():
    cell = _one_marker_cell([0, 0, 1.0], f=600.0)
    assert cell.visible(np.zeros((1, 1))).all()
    # 0.6 m off-axis at 1 m with a 600 px focal length: ~360 px from the centre of a 640 px wide image
    moved = _one_marker_cell([0, 0, 1.0])
    moved.T_world_base = np.eye(4)
    moved.T_world_base[0, 3] = 0.6
    assert not moved.visible(np.zeros((1, 1))).any()
    behind = _one_marker_cell([0, 0, 1.0])
    behind.T_world_base = np.eye(4)
    behind.T_world_base[2, 3] = 1.5  # past the camera (which sits at z = 1)
    behind.normals_flange = np.array([[0, 0, -1.0]])  # facing the camera's back, so only depth rules it out
    assert not behind.visible(np.zeros((1, 1))).any()


def test_render_is_the_pinhole_projection():
    cell = make_zoo_cell("ur5", 2, seed=0)
    q = cell.sample_joints(5, np.random.default_rng(1))
    px = cell.render(q)
    p = cell.features_world(q)
    for i in range(cell.c):
        pc = p @ cell.T_cam_world[i, :3, :3].T + cell.T_cam_world[i, :3, 3]
        fx, fy, cx, cy = cell.K_true[i]
        uv = np.stack([fx * pc[..., 0] / pc[..., 2] + cx, fy * pc[..., 1] / pc[..., 2] + cy], -1)
        obs = np.isfinite(px[:, i, :, 0])
        assert obs.any()
        np.testing.assert_allclose(px[:, i][obs], uv[obs], atol=1e-9)
        np.testing.assert_allclose(cell.project(q)[:, i], uv, atol=1e-9)  # every feature, seen or not


@pytest.mark.parametrize("robot", ["ur5", "xarm6", "iiwa7", "random6", "random7", "random3", "planar", "scara",
                                   "gantry"])
def test_shapes_and_every_sample_seen_by_two_cameras(robot, tmp_path):
    cell = make_zoo_cell(robot, 3, seed=1, markers=4, layout="cube" if robot == "ur5" else "fanned")
    ds = cell.dataset(12, seed=5, noise=0.4)
    assert ds.pixels.shape == (12, 3, 16, 2) and ds.joints.shape == (12, cell.n)
    assert ds.intrinsics.shape == (3, 4) and ds.image_size.shape == (3, 2)
    assert ((ds.observed.sum(-1) >= 4).sum(-1) >= 2).all()
    assert ds.joint_types == ("RRPR" if robot == "scara" else cell.joint_types if robot == "gantry" else None)
    rel = np.abs(ds.intrinsics[:, :2] / cell.K_true[:, :2] - 1)
    assert 0 < rel.max() < 0.1
    ds.save(str(tmp_path / "d.npz"))
    assert load_dataset(str(tmp_path / "d.npz")).joint_types == ds.joint_types
    noise = (ds.pixels - ds.extra["true_pixels"])[ds.observed]
    assert 0.3 < noise.std() < 0.5


def test_cells_and_datasets_are_determined_by_the_seed():
    a, b = make_zoo_cell("random6", 2, seed=4), make_zoo_cell("random6", 2, seed=4)
    np.testing.assert_array_equal(a.arm.dh, b.arm.dh)
    np.testing.assert_array_equal(a.T_cam_world, b.T_cam_world)
    np.testing.assert_array_equal(a.dataset(5, 9).pixels, b.dataset(5, 9).pixels)
    assert not np.array_equal(a.arm.dh, make_zoo_cell("random6", 2, seed=5).arm.dh)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7"])
def test_other_branch_has_the_same_flange_pose_far_away(robot):
    cell = make_zoo_cell(robot, 2, seed=0)
    q = cell.dataset(2, 3).joints
    for x in q:
        y = cell.other_branch(x)
        assert y is not None
        np.testing.assert_allclose(cell.fk(y[None]), cell.fk(x[None]), atol=1e-5)
        d = (y - x + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(d).max() > 1.0
        assert (y >= cell.arm.limits[:, 0]).all() and (y <= cell.arm.limits[:, 1]).all()


def test_no_other_branch_for_a_one_wrist_gantry():
    cell = make_zoo_cell("gantry", 2, seed=0)
    assert cell.n == 4  # three prismatic axes and one wrist roll: the pose fixes every joint
    assert cell.other_branch(cell.arm.home, starts=6) is None


def test_shuffled_permutes_joints_only():
    ds = make_zoo_cell("ur5", 2, seed=0).dataset(10, 1)
    sh = shuffled(ds, 0)
    np.testing.assert_array_equal(sh.pixels, ds.pixels)
    assert not np.array_equal(sh.joints, ds.joints)
    np.testing.assert_array_equal(np.sort(sh.joints, 0), np.sort(ds.joints, 0))


def test_bad_family_and_layout_are_one_line_errors():
    from durablevs.core.errors import DVSError

    with pytest.raises(DVSError, match="robot 'random9'"):
        make_zoo_cell("random9")
    with pytest.raises(DVSError, match="layout"):
        make_zoo_cell("ur5", layout="ring")
    with pytest.raises(DVSError, match="cameras"):
        make_zoo_cell("ur5", cameras=5)


@pytest.mark.parametrize("robot", ["ur5", "iiwa7", "random5", "planar"])
def test_the_model_and_the_zoo_agree_on_revolute_cells(robot):
    """Two independent implementations (DVSModel in torch; zoo's numpy chain + cv2) of the same cell."""
    from durablevs.cli.core import zoo_true_model

    cell = make_zoo_cell(robot, 3, seed=2)
    ds = cell.dataset(10, 1, noise=0.0)
    pred = zoo_true_model(cell).predict_np(ds.joints)
    np.testing.assert_allclose(pred[ds.observed], ds.pixels[ds.observed], atol=1e-8)
