"""Task files: the built-in tasks load and rest on their environments; bad files are refused
with a message naming the file and the key."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.mesh import load_mesh
from stocs_pin.geometry.pointcloud import sample_surface
from stocs_pin.geometry.sdf import Box, HalfSpace, Union
from stocs_pin.problem import TrajectoryProblem
from stocs_pin.tasks import (
    MODELS_DIR,
    Task,
    TaskError,
    TaskOracleParameters,
    builtin_tasks,
    clearance,
    load_builtin,
    load_task,
    resolve_task,
    rest_placement,
    settled_placement,
)

BUILTIN = ["blob_pivot", "box_board", "box_bowl", "box_corner", "box_ledge", "box_pivot", "box_push",
           "box_shelf", "box_slope", "box_step", "box_wall", "box_wall_pivot", "box_wall_slide",
           "cylinder_curve", "cylinder_rim_roll", "cylinder_wall", "edge_wall_slide", "ltool_rotate",
           "sphere_roll"]
OBJECTS = MODELS_DIR / "objects"


# --------------------------------------------------------------------------- helpers
def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(float(value)) if isinstance(value, float) else repr(value)


def dump_toml(data: dict) -> str:
    """A tiny TOML writer for the subset task files use (tables, arrays of tables)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)
             and not (isinstance(v, list) and v and isinstance(v[0], dict))]  # fmt: skip
    for key, value in data.items():
        if isinstance(value, dict):
            lines.append(f"\n[{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            for table in value:
                lines.append(f"\n[[{key}]]")
                lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def base_task() -> dict:
    """A small valid task (the box push) with absolute paths, as a plain dict."""
    return {
        "name": "tiny",
        "description": "test task",
        "object": {"mesh": str(OBJECTS / "box.obj"), "resolution": 0.01, "mass": 0.1},
        "environment": [{"type": "plane", "normal": [0.0, 0.0, 1.0], "offset": 0.0}],
        "robot": {
            "points": [[-0.025, 0.0, 0.0], [-0.025, 0.01, 0.0]],
            "normals": [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            "friction": 1.0,
        },
        "start": {"position": [0.5, 0.5, 0.025], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]},
        "goal": {"position": [0.6, 0.5, 0.025], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]},
        "settings": {"n_steps": 5, "dt": 0.1, "start_tolerance": 1e-3, "goal_tolerance": 1e-3},
        "bounds": {"position": [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], "force": [0.0, 10.0]},
        "oracle": {"d_max": 0.02},
    }


def write(tmp_path, data: dict, name: str = "bad.toml"):
    path = tmp_path / name
    path.write_text(dump_toml(data))
    return path


@pytest.fixture(scope="module")
def tasks() -> dict[str, Task]:
    return {name: load_builtin(name) for name in BUILTIN}


# --------------------------------------------------------------------------- built-in tasks
def test_builtin_list():
    listed = builtin_tasks()
    assert sorted(listed) == BUILTIN
    assert all(p.is_file() and p.suffix == ".toml" for p in listed.values())


@pytest.mark.parametrize("name", BUILTIN)
def test_builtin_loads_and_rests_on_environment(tasks, name):
    task = tasks[name]
    problem = task.problem
    assert isinstance(problem, TrajectoryProblem) and task.name == name
    assert task.source == builtin_tasks()[name].resolve()
    # The common physical settings of the built-in tasks.
    assert (problem.n_steps, problem.dt, problem.friction) == (11, 0.1, 1.0)
    assert problem.quasi_dynamic and problem.sliding
    # box_wall_slide's and edge_wall_slide's robot pushes into the wall with little friction,
    # so that the wall must carry load (their files say why).
    assert problem.robot is not None
    assert problem.robot.friction == (0.1 if name in ("box_wall_slide", "edge_wall_slide") else 1.0)
    assert 1 <= problem.robot.n_points <= 5
    assert problem.bounds.force == (0.0, 10.0)
    assert problem.body.mass == 0.1
    assert isinstance(task.oracle, TaskOracleParameters)
    # Cloud in the object frame, on the mesh; size is the bounding-box diagonal.
    assert task.points.ndim == 2 and task.points.shape[1] == 3
    lo, hi = task.mesh.bounds
    assert np.all(task.points >= lo - 1e-9) and np.all(task.points <= hi + 1e-9)
    assert problem.body.size == pytest.approx(np.linalg.norm(hi - lo))
    # Start and goal rest on the environment: the lowest cloud point touches (box_wall_pivot's
    # goal stands on the cube's edge, which the 5 mm cloud does not sample: its nearest
    # points are 0.23 mm up).
    for placement in (problem.start, problem.goal):
        assert abs(task.clearance(placement)) <= (5e-4 if name == "box_wall_pivot" else 1e-4)
    # Pushes are relaxed by 1 mm, rotations by 1 cm (README of models/tasks).
    pushes = ("box_push", "box_board", "box_wall", "box_corner", "box_shelf", "box_slope", "box_ledge",
              "box_wall_slide", "edge_wall_slide")
    tolerance = 1e-3 if name in pushes else 1e-2
    assert problem.start_tolerance == problem.goal_tolerance == tolerance


def test_blob_cloud_is_dense(tasks):
    assert 60_000 <= tasks["blob_pivot"].n_points <= 80_000


def test_box_pivot_goal_is_rotation_about_bottom_edge(tasks):
    problem = tasks["box_pivot"].problem
    edge = np.array([[0.025, y, -0.025] for y in (-0.025, 0.0, 0.025)])  # +x bottom edge
    start_w = edge @ problem.start.rotation.T + problem.start.translation
    goal_w = edge @ problem.goal.rotation.T + problem.goal.translation
    np.testing.assert_allclose(goal_w, start_w, atol=1e-12)  # the edge does not move
    relative = problem.start.actInv(problem.goal)  # start-frame rotation of 90 deg about y
    np.testing.assert_allclose(pin.log3(relative.rotation), [0.0, np.pi / 2, 0.0], atol=1e-12)


def test_sphere_rolls_without_slipping(tasks):
    problem = tasks["sphere_roll"].problem
    angle = np.linalg.norm(pin.log3(problem.start.rotation.T @ problem.goal.rotation))
    distance = np.linalg.norm((problem.goal.translation - problem.start.translation)[:2])
    assert angle == pytest.approx(np.pi / 2)
    assert distance == pytest.approx(0.05 * angle, rel=1e-9)


def test_cylinder_rim_roll_poses_roll_without_slipping(tasks):
    """Start and goal are Ry(40 deg) Rz(-psi) at psi = 0 and 0.8 rad: the tilt is the same,
    the relative rotation is 0.8 rad about the cylinder's own axis, and the origin moves
    r x 0.8 along +y (heights aside, which rest_placement set on the cloud)."""
    problem = tasks["cylinder_rim_roll"].problem
    start, goal = problem.start, problem.goal
    for pose in (start, goal):
        axis = pose.rotation[:, 2]
        assert np.degrees(np.arccos(axis[2])) == pytest.approx(40.0, abs=1e-6)
    np.testing.assert_allclose(pin.log3(start.rotation.T @ goal.rotation), [0.0, 0.0, -0.8], atol=1e-9)
    np.testing.assert_allclose((goal.translation - start.translation)[:2], [0.0, 0.03 * 0.8], atol=1e-12)
    # The centre of mass lies beyond the rim point in contact: the robot must hold it.
    com = start.act(problem.body.com)
    world = tasks["cylinder_rim_roll"].points @ start.rotation.T + start.translation
    contact = world[np.argmin(world[:, 2])]
    assert com[0] - contact[0] > 0.008


def test_box_step_uses_exact_primitives(tasks):
    task = tasks["box_step"]
    assert [p.kind for p in task.environment_parts] == ["plane", "box"]
    assert isinstance(task.problem.environment, Union)
    goal = task.problem.goal.translation
    assert goal[2] - task.problem.start.translation[2] == pytest.approx(0.005)


def test_rest_placement_and_clearance():
    plane = HalfSpace((0, 0, 1), 0.2)
    points = np.array([[0.0, 0.0, -0.05], [0.0, 0.0, 0.05]])
    rest = rest_placement(plane, points, pin.SE3(np.eye(3), np.array([0.1, 0.2, 1.0])))
    np.testing.assert_allclose(rest.translation, [0.1, 0.2, 0.25])
    assert clearance(plane, points, rest) == pytest.approx(0.0, abs=1e-12)


def _box_cloud(resolution: float = 0.005) -> np.ndarray:
    return sample_surface(load_mesh(OBJECTS / "box.obj"), resolution=resolution, seed=0)


def test_settled_placement_lays_a_face_flat_on_a_tilted_plane():
    """Set down level above a plane tilted by 0.02 rad, the cube turns onto it: its bottom
    face lies in the plane (every bottom point touches) and its z axis is the normal."""
    normal = pin.exp3(np.array([0.02, -0.01, 0.0])) @ np.array([0.0, 0.0, 1.0])
    plane = HalfSpace(normal, 0.0)
    points = _box_cloud()
    bottom = np.isclose(points[:, 2], -0.025)
    out = settled_placement(plane, points, pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.03])), np.zeros(3))
    phi = plane.distance(points @ out.rotation.T + out.translation)
    np.testing.assert_allclose(phi[bottom], 0.0, atol=1e-9)
    assert phi.min() >= -1e-12
    np.testing.assert_allclose(out.rotation[:, 2], normal, atol=1e-9)
    # Only a tilt: the heading (the rotation's component about the vertical) is unchanged.
    assert abs(pin.log3(out.rotation) @ [0.0, 0.0, 1.0]) < 1e-4


def test_settled_placement_rests_on_points_that_hold_the_centre():
    """On three bumps of different heights a level drop leaves the cube on the highest one;
    settled, tilted about its centre of mass, it touches three or more points that carry its
    weight, and nothing penetrates. Checked independently of the LP: non-negative normal
    forces there that carry the weight without a moment (least squares), and the touching
    points' hull, seen along gravity, about the centre."""
    from scipy.optimize import nnls
    from scipy.spatial import ConvexHull

    from stocs_pin.geometry.sdf import Sphere

    # Domes of radius 0.2 m whose tops differ by up to 0.8 mm: gentle bumps, as on a scan
    # (where the normals lean, friction carries part of the load and the hull test is moot).
    tops = [(0.010, 0.012, -0.004), (-0.014, 0.004, -0.0045), (0.002, -0.016, -0.0048)]
    env = Union([HalfSpace((0, 0, 1), -0.01)] + [Sphere(np.add(top, (0.0, 0.0, -0.2)), 0.2) for top in tops])
    points = _box_cloud(0.0025)
    com = np.array([-0.006, 0.002, 0.006])  # well off the frame origin: the tilt is about it
    dropped = rest_placement(env, points, pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.03])))
    out = settled_placement(env, points, dropped, com)
    # Heading and horizontal position of the centre kept: only a drop and a tilt about it.
    np.testing.assert_allclose((out.rotation @ com + out.translation)[:2], (dropped.rotation @ com
                                                                           + dropped.translation)[:2], atol=1e-12)
    assert abs(pin.log3(out.rotation)[2]) < 1e-4 and np.linalg.norm(pin.log3(out.rotation)) > 0.01
    world = points @ out.rotation.T + out.translation
    phi = env.distance(world)
    assert phi.min() >= -1e-9
    touching = phi < 1e-7
    assert np.count_nonzero(np.abs(env.distance(points @ dropped.rotation.T + dropped.translation)) < 1e-7) < 3
    assert touching.sum() >= 3
    centre = out.rotation @ com + out.translation
    _, grad = env.evaluate_exact(world[touching])
    r = world[touching] - centre
    # Vertical force and horizontal moments of non-negative normal forces (least squares):
    # the weight is carried without a moment. What the leaning normals add sideways is
    # friction's, a small share here; and the hull of the touching points holds the centre
    # within the lean's lever (normals up to 0.05 rad, 3 cm above the contacts).
    moment = np.cross(r, grad)
    A = np.vstack([grad[:, 2], moment[:, 0], moment[:, 1]])
    forces, residual = nnls(A, np.array([1.0, 0.0, 0.0]))
    assert residual < 1e-6
    assert np.linalg.norm(forces @ grad[:, :2]) < 0.1
    hull = ConvexHull(world[touching, :2])
    outside = np.max(hull.equations[:, :2] @ centre[:2] + hull.equations[:, 2])
    assert outside < 0.05 * 0.03


@pytest.mark.parametrize("wall_gap", [0.001, 0.005])
def test_settled_placement_lowers_past_a_wall_to_the_floor(wall_gap):
    """Beside a wall the smallest gap is the wall's, which lowering does not close: the
    cube goes on down 0.175 m to the floor and ends there level, neither turned nor moved
    sideways."""
    env = Union([HalfSpace((0, 0, 1), 0.0), HalfSpace((0, -1, 0), -(0.525 + wall_gap))])
    out = settled_placement(env, _box_cloud(), pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.2])), np.zeros(3))
    np.testing.assert_allclose(out.translation, [0.5, 0.5, 0.025], atol=1e-9)
    np.testing.assert_allclose(out.rotation, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("depth", [0.001, 0.005, 0.025])
def test_settled_placement_lifts_a_penetrating_start(depth):
    """Set down inside the table (up to its centre on the top), the cube comes out onto it."""
    out = settled_placement(HalfSpace(), _box_cloud(), pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.025 - depth])),
                            np.zeros(3))
    np.testing.assert_allclose(out.translation, [0.0, 0.0, 0.025], atol=1e-9)
    np.testing.assert_allclose(out.rotation, np.eye(3), atol=1e-12)


def test_settle_rests_on_the_mesh_corners_the_cloud_misses(tmp_path):
    """A bump 0.2 mm high under the box's corner, between its cloud points (1 cm apart):
    set down on the cloud alone, the box lay flat with the corner 0.2 mm inside the bump
    (on a scanned table the solver's touch points, the mesh vertices it rests on, then
    started inside the table). Set down on its mesh vertices too, it tilts onto the bump."""
    data = base_task()
    data["environment"].append({"type": "sphere", "center": [0.475, 0.475, -0.0018], "radius": 0.002})
    data["start"]["settle"] = True
    task = load_task(write(tmp_path, data, "bump.toml"))
    start, env = task.problem.start, task.problem.environment
    world = start.translation + task.mesh.vertices @ start.rotation.T
    corners = env.evaluate_exact(world)[0]
    cloud = env.evaluate_exact(start.translation + task.points @ start.rotation.T)[0]
    assert corners.min() >= -1e-9 and cloud.min() >= -1e-9
    # The corner over the bump is one of the points it rests on, 0.2 mm up on the bump (not
    # on the plane, where the +x corners rest), so the box is tilted, not lying flat.
    on_bump = np.argmin(np.linalg.norm(world[:, :2] - [0.475, 0.475], axis=1))
    assert abs(corners[on_bump]) <= 1e-9
    assert world[on_bump, 2] == pytest.approx(2e-4, abs=2e-5)
    assert np.linalg.norm(pin.log3(start.rotation)) > 1e-3


def test_settle_key_replaces_the_pose_and_is_validated(tmp_path):
    """On a table tilted by 0.03 rad both poses, set down level, lie on it after loading; a
    pose that cannot be settled (over nothing, beside a ball) is refused naming the key."""
    data = base_task()
    normal = [0.0, np.sin(0.03), np.cos(0.03)]
    data["environment"] = [{"type": "plane", "normal": normal, "offset": 0.0}]
    for key in ("start", "goal"):
        data[key]["position"][2] = 0.05
        data[key]["settle"] = True
    task = load_task(write(tmp_path, data, "settle.toml"))
    for pose in (task.problem.start, task.problem.goal):
        np.testing.assert_allclose(pose.rotation[:, 2], normal, atol=1e-9)
        assert clearance(task.problem.environment, task.points, pose) == pytest.approx(0.0, abs=1e-9)
    data["environment"] = [{"type": "sphere", "center": [0.3, 0.5, 0.0], "radius": 0.05}]
    with pytest.raises(TaskError, match=re.escape("[start] settle = true, but the pose cannot be settled: "
                                                  "no support below within")):
        load_task(write(tmp_path, data, "steep.toml"))
    data["goal"]["settle"] = 1
    with pytest.raises(TaskError, match=re.escape("[goal] settle must be true or false")):
        load_task(write(tmp_path, data, "bad_settle.toml"))
    with pytest.raises(ValueError, match="gravity"):
        settled_placement(HalfSpace(), _box_cloud(0.01), pin.SE3.Identity(), np.zeros(3), np.zeros(3))


# --------------------------------------------------------------------------- valid variants
def test_quaternion_wxyz_is_converted(tmp_path):
    angle = 0.7
    c, s = np.cos(angle / 2), np.sin(angle / 2)
    a, b = base_task(), base_task()
    a["goal"]["quaternion_xyzw"] = [0.0, 0.0, s, c]
    del b["goal"]["quaternion_xyzw"]
    b["goal"]["quaternion_wxyz"] = [c, 0.0, 0.0, s]
    goal_a = load_task(write(tmp_path, a, "a.toml")).problem.goal
    goal_b = load_task(write(tmp_path, b, "b.toml")).problem.goal
    expected = pin.exp3(np.array([0.0, 0.0, angle]))
    np.testing.assert_allclose(goal_a.rotation, expected, atol=1e-12)
    np.testing.assert_allclose(goal_b.rotation, expected, atol=1e-12)


def test_defaults_relative_paths_and_explicit_inertia(tmp_path):
    data = base_task()
    data["object"] = {"mesh": "../objects/box.obj", "resolution": 0.01, "mass": 0.2,
                      "com": [0.0, 0.0, 0.001], "inertia": np.diag([1e-4, 2e-4, 3e-4]).tolist()}  # fmt: skip
    del data["settings"], data["bounds"], data["oracle"], data["robot"]
    folder = tmp_path / "tasks"
    folder.mkdir()
    (tmp_path / "objects").mkdir()
    (tmp_path / "objects" / "box.obj").write_bytes((OBJECTS / "box.obj").read_bytes())
    task = load_task(write(folder, data, "rel.toml"))
    p = task.problem
    assert p.robot is None and p.n_steps == 11 and p.friction_edges == 6
    np.testing.assert_allclose(p.body.com, [0.0, 0.0, 0.001])
    np.testing.assert_allclose(p.body.inertia, np.diag([1e-4, 2e-4, 3e-4]))
    assert task.oracle == TaskOracleParameters()
    assert task.n_points == round(0.015 / 0.01**2)


def cloud_object_task(tmp_path, com):
    """``base_task`` with the object given as the surface cloud of the 5 cm box (saved as
    ``cloud.npy``; the robot contacts of base_task lie on its -x face): (cloud, data)."""
    cloud = sample_surface(load_mesh(OBJECTS / "box.obj"), 0.005, seed=0)
    np.save(tmp_path / "cloud.npy", cloud)
    data = base_task()
    data["object"] = {"points": "cloud.npy", "mass": 0.1, "com": list(com),
                      "inertia": np.diag([1e-5] * 3).tolist()}  # fmt: skip
    return cloud, data


def test_point_cloud_object(tmp_path):
    cloud, data = cloud_object_task(tmp_path, [0.0, 0.0, 0.01])
    z = -cloud[:, 2].min()  # just below 0: widen the position bounds
    data["bounds"]["position"] = [[0.0, 0.0, -1.0], [1.0, 1.0, 1.0]]
    data["start"]["position"] = [0.5, 0.5, z]
    data["goal"]["position"] = [0.6, 0.5, z]
    task = load_task(write(tmp_path, data, "cloud.toml"))
    assert task.mesh is None
    np.testing.assert_array_equal(task.points, cloud)
    assert task.problem.body.size == pytest.approx(np.linalg.norm(np.ptp(cloud, axis=0)))


def test_robot_normals_must_lie_in_the_surface_normal_cone(tmp_path):
    """A face takes its own normal (within 5 deg); an edge any direction between its two
    faces' normals; a vertex any direction between its three."""
    data = base_task()
    cases = {
        "face, 3 deg": ([[-0.025, 0.0, 0.0]], [[np.cos(np.radians(3)), np.sin(np.radians(3)), 0.0]], True),
        "face, 6 deg": ([[-0.025, 0.0, 0.0]], [[np.cos(np.radians(6)), np.sin(np.radians(6)), 0.0]], False),
        "edge, bisector": ([[-0.025, -0.025, 0.0]], [[1.0, 1.0, 0.0]], True),
        "edge, along one face": ([[-0.025, -0.025, 0.0]], [[1.0, 0.0, 0.0]], True),
        "edge, beyond its faces": ([[-0.025, -0.025, 0.0]], [[1.0, -0.2, 0.0]], False),
        "vertex, diagonal": ([[-0.025, -0.025, 0.025]], [[1.0, 1.0, -1.0]], True),
        "50 um beside an edge, bisector": ([[-0.025, -0.02495, 0.0]], [[1.0, 1.0, 0.0]], True),
        "1 mm beside an edge, bisector": ([[-0.025, -0.024, 0.0]], [[1.0, 1.0, 0.0]], False),
    }
    from stocs_pin.geometry.surface import normal_cone_deviation

    box = load_builtin("box_push").mesh
    # A direction 90 deg or more outside the cone has no projection onto it: pi.
    assert normal_cone_deviation(box, [[-0.025, 0.0, 0.0]], [[1.0, 0.0, 0.0]])[0] == pytest.approx(np.pi)
    with pytest.raises(ValueError, match="must both be"):
        normal_cone_deviation(box, [[-0.025, 0.0, 0.0]] * 2, [[-1.0, 0.0, 0.0]])
    # Given the closest surface points, it answers as when it computes them itself.
    from stocs_pin.geometry.surface import closest_points_on_mesh

    probe = np.array([[-0.0251, 0.003, 0.0], [-0.025, -0.02495, 0.0]])
    pushes = np.array([[1.0, 0.1, 0.0], [1.0, 1.0, 0.0]])
    on_surface = closest_points_on_mesh(box, probe)[0]
    assert np.array_equal(normal_cone_deviation(box, probe, pushes, surface=on_surface),
                          normal_cone_deviation(box, probe, pushes))
    with pytest.raises(ValueError, match="shape of points"):
        normal_cone_deviation(box, probe, pushes, surface=on_surface[:1])
    for name, (points, normals, accepted) in cases.items():
        data["robot"]["points"], data["robot"]["normals"] = points, normals
        path = write(tmp_path, data)
        if accepted:
            load_task(path)
        else:
            with pytest.raises(TaskError, match="deg from the object's inward normal cone"):
                load_task(path)


def test_robot_contacts_of_a_point_cloud_object_are_validated(tmp_path):
    _, data = cloud_object_task(tmp_path, [0.0, 0.0, 0.0])
    load_task(write(tmp_path, data, "cloud.toml"))  # on the -x face, pushing +x: fine
    data["robot"]["points"][1] = [-0.04, 0.01, 0.0]  # 15 mm off the face
    with pytest.raises(TaskError, match=r"cloud\.toml: \[robot\] contact 2 .* from the nearest cloud point"):
        load_task(write(tmp_path, data, "cloud.toml"))
    _, data = cloud_object_task(tmp_path, [0.0, 0.0, 0.0])
    data["robot"]["normals"][0] = [0.0, 1.0, 0.0]  # along the face
    with pytest.raises(TaskError, match=r"\[robot\] contact 1 .* is tangent to the object's cloud"):
        load_task(write(tmp_path, data, "cloud.toml"))


def test_box_environment_with_orientation(tmp_path):
    data = base_task()
    data["environment"] = [{"type": "box", "position": [0.5, 0.5, -0.5],
                            "half_extents": [1.0, 1.0, 0.5], "quaternion_wxyz": [1.0, 0, 0, 0]}]  # fmt: skip
    task = load_task(write(tmp_path, data, "boxenv.toml"))
    assert isinstance(task.problem.environment, Box)
    assert abs(task.clearance(task.problem.start)) < 1e-12


def test_mesh_environment(tmp_path):
    """A baked mesh environment: step.obj, clipped near the start, coarse grid."""
    data = base_task()
    data["environment"] = [{"type": "mesh", "mesh": str(MODELS_DIR / "environments" / "step.obj"),
                            "resolution": 0.01, "bounds": [[0.3, 0.3, -0.05], [0.7, 0.7, 0.08]]}]  # fmt: skip
    data["start"]["position"] = [0.4, 0.5, 0.025]  # floor, 7.5 cm before the 3 cm riser
    data["goal"]["position"] = [0.6, 0.5, 0.055]  # on the step top
    task = load_task(write(tmp_path, data, "mesh.toml"), cache_dir=tmp_path / "cache")
    part = task.environment_parts[0]
    assert part.kind == "mesh" and part.mesh is not None
    assert abs(task.clearance(task.problem.start)) < 1e-4
    assert abs(task.clearance(task.problem.goal)) < 1e-4
    data["goal"]["position"] = [0.6, 0.5, 0.045]  # 1 cm into the step
    with pytest.raises(TaskError, match=r"mesh\.toml: \[goal\] pose penetrates .* by 10\.0"):
        load_task(write(tmp_path, data, "mesh.toml"), cache_dir=tmp_path / "cache")


# --------------------------------------------------------------------------- invalid files
def _set(data, path, value):
    *parents, key = path
    target = data
    for p in parents:
        target = target[p]
    if value is _DELETE:
        del target[key]
    else:
        target[key] = value


_DELETE = object()

#: (edits as (key path, value), regex the message must match after "bad.toml: ").
BAD = {
    "unknown top key": ([(("colour",), "red")], r"top level: unknown key 'colour'"),
    "unknown table": ([(("solver",), {"x": 1})], r"unknown key 'solver'"),
    "unknown object key": ([(("object", "masss"), 1.0)], r"\[object\] unknown key 'masss' \(did you mean 'mass'\?\)"),
    "unknown env key": ([(("environment", 0, "normall"), [0, 0, 1])], r"\[\[environment\]\] #1 \(plane\) unknown key 'normall'"),
    "unknown env type": ([(("environment", 0, "type"), "torus")], r"\[\[environment\]\] #1 type must be one of"),
    "unknown robot key": ([(("robot", "force"), 1.0)], r"\[robot\] unknown key 'force'"),
    "unknown start key": ([(("start", "quaternion"), [0, 0, 0, 1])], r"\[start\] unknown key 'quaternion'"),
    "unknown settings key": ([(("settings", "steps"), 3)], r"\[settings\] unknown key 'steps' \(did you mean 'n_steps'\?\)"),
    "unknown bounds key": ([(("bounds", "torque"), [0, 1])], r"\[bounds\] unknown key 'torque'"),
    "unknown oracle key": ([(("oracle", "dmax"), 0.1)], r"\[oracle\] unknown key 'dmax'"),
    "string for int": ([(("settings", "n_steps"), "11")], r"\[settings\] n_steps must be an integer, got a str"),
    "float for int": ([(("settings", "n_steps"), 11.0)], r"\[settings\] n_steps must be an integer"),
    "bool for number": ([(("settings", "dt"), True)], r"\[settings\] dt must be a number, got a boolean"),
    "int for bool": ([(("settings", "sliding"), 1)], r"\[settings\] sliding must be true or false"),
    "string mass": ([(("object", "mass"), "heavy")], r"\[object\] mass must be a number"),
    "table for section": ([(("robot",), 3)], r"\[robot\] must be a table, got an int \(3\)"),
    "short quaternion": ([(("start", "quaternion_xyzw"), [0, 0, 1])], r"^bad\.toml: \[start\] quaternion_xyzw must have 4 entries, got 3$"),
    "short position": ([(("goal", "position"), [0.5, 0.5])], r"\[goal\] position must have 3 entries, got 2"),
    "nested position": ([(("goal", "position"), [[0.5, 0.5, 0.0]])], r"\[goal\] position must be a list of 3 numbers, got shape \(1, 3\)"),
    "string in vector": ([(("goal", "position"), [0.5, "a", 0.0])], r"\[goal\] position must be a list of 3 numbers, got \[0\.5, 'a', 0\.0\]"),
    "bad bounds shape": ([(("bounds", "position"), [[0, 0, 0], [1, 1, 1], [2, 2, 2]])], r"\[bounds\] position must be a list of 2 lists of 3 numbers, got shape \(3, 3\)"),
    "ragged robot points": ([(("robot", "points"), [[0, 0, 0], [0, 0]])], r"\[robot\] points must be a list of n >= 1 lists of 3 numbers, got \[\[0, 0, 0\], \[0, 0\]\]"),
    "robot points shape": ([(("robot", "points"), [[0, 0], [0, 0]])], r"\[robot\] points must be a list of n >= 1 lists of 3 numbers, got shape \(2, 2\)"),
    "non-unit quaternion": ([(("goal", "quaternion_xyzw"), [0, 0, 0, 1.01])], r"\[goal\] quaternion_xyzw must be a unit quaternion .* got norm 1\.01"),
    "non-unit wxyz": ([(("start", "quaternion_xyzw"), _DELETE), (("start", "quaternion_wxyz"), [2, 0, 0, 0])], r"\[start\] quaternion_wxyz must be a unit quaternion .* got norm 2"),
    "both quaternions": ([(("start", "quaternion_wxyz"), [1, 0, 0, 0])], r"\[start\] gives both quaternion_xyzw and quaternion_wxyz"),
    "no quaternion": ([(("goal", "quaternion_xyzw"), _DELETE)], r"\[goal\] needs an orientation"),
    "zero mass": ([(("object", "mass"), 0.0)], r"\[object\] mass must be > 0 kg, got 0\.0"),
    "negative mass": ([(("object", "mass"), -1.0)], r"\[object\] mass must be > 0 kg, got -1\.0"),
    "missing mass": ([(("object", "mass"), _DELETE)], r"\[object\] mass is required"),
    "negative friction": ([(("settings", "friction"), -0.1)], r"\[settings\] friction must be >= 0, got -0\.1"),
    "negative robot friction": ([(("robot", "friction"), -1.0)], r"\[robot\] friction must be >= 0"),
    "odd friction edges": ([(("settings", "friction_edges"), 5)], r"\[settings\] friction_edges must be even"),
    "robot count mismatch": ([(("robot", "normals"), [[1, 0, 0]])], r"\[robot\] points and normals must have the same count, got 2 points and 1 normals"),
    "zero robot normal": ([(("robot", "normals"), [[1, 0, 0], [0, 0, 0]])], r"\[robot\] normals must be non-zero vectors \(row 2\)"),
    "robot contact off the object": ([(("robot", "points"), [[-0.025, 0.0, 0.0], [-0.5, 0.01, 0.0]])], r"\[robot\] contact 2 \(point \[-0\.5, 0\.01, 0\.0\]\) is 475\.000 mm from the object's surface \(allowed 1 mm\)"),
    "robot normal pointing out": ([(("robot", "normals"), [[1, 0, 0], [-1, 0, 0]])], r"\[robot\] contact 2 .* normal \[-1\.0, 0\.0, 0\.0\] does not point into the object"),
    "robot normal tilted on a face": ([(("robot", "normals"), [[1, 0, 0], [1, 1, 0]])], r"\[robot\] contact 2 \(point \[-0\.025, 0\.01, 0\.0\]\) normal \[0\.707107, 0\.707107, 0\.0\] is 45\.0 deg from the object's inward normal cone there \(nearest face's inward normal \[1\.0, 0\.0, 0\.0\]; allowed 5 deg\)"),
    "missing mesh file": ([(("object", "mesh"), "nope/missing.obj")], r"\[object\] mesh file 'nope/missing\.obj' not found"),
    "missing env mesh": ([(("environment", 0), {"type": "mesh", "mesh": "gone.obj"})], r"\[\[environment\]\] #1 \(mesh\) mesh file 'gone\.obj' not found"),
    "mesh and points": ([(("object", "points"), "cloud.npy")], r"\[object\] needs exactly one of mesh"),
    "no environment": ([(("environment",), _DELETE)], r"missing required \[\[environment\]\]"),
    "no goal": ([(("goal",), _DELETE)], r"missing required table \[goal\]"),
    "no name": ([(("name",), _DELETE)], r"top level: name is required"),
    "start outside bounds": ([(("start", "position"), [1.5, 0.5, 0.025])], r"\[start\] position \[1\.5, 0\.5, 0\.025\] lies outside \[bounds\] position"),
    "goal outside bounds": ([(("goal", "position"), [0.5, -0.1, 0.025])], r"\[goal\] position .* lies outside \[bounds\] position"),
    "start penetrates": ([(("start", "position"), [0.5, 0.5, 0.02])], r"\[start\] pose penetrates the environment by 5\.000 mm"),
    "goal penetrates": ([(("goal", "position"), [0.6, 0.5, 0.023])], r"\[goal\] pose penetrates the environment by 2\.000 mm"),
    "inertia not symmetric": ([(("object", "inertia"), [[1e-4, 1e-5, 0], [0, 1e-4, 0], [0, 0, 1e-4]])], r"\[object\] inertia must be symmetric"),
    "inertia not positive": ([(("object", "inertia"), [[1e-4, 0, 0], [0, -1e-4, 0], [0, 0, 1e-4]])], r"\[object\] inertia must be positive definite"),
    "negative resolution": ([(("object", "resolution"), -0.01)], r"\[object\] resolution must be > 0 m"),
    "sharp edges not a bool": ([(("object", "sharp_edges"), 1)], r"\[object\] sharp_edges must be true or false, got an int"),
    "sharp edge angle too wide": ([(("object", "sharp_edges"), True), (("object", "sharp_edge_angle"), 180.0)], r"\[object\] sharp_edge_angle must be in \(0, 180\) deg, got 180"),
    "sharp edge angle zero": ([(("object", "sharp_edges"), True), (("object", "sharp_edge_angle"), 0.0)], r"\[object\] sharp_edge_angle must be in \(0, 180\) deg, got 0"),
    "sharp edge angle alone": ([(("object", "sharp_edge_angle"), 200.0)], r"\[object\] sharp_edge_angle applies only with sharp_edges = true"),
    "bad force bounds": ([(("bounds", "force"), [5.0, 1.0])], r"\[bounds\] force must satisfy 0 <= lower < upper"),
    "bad oracle": ([(("oracle", "time_smoothing"), -1)], r"\[oracle\] time_smoothing must be >= 0"),
    "bad disturbance": ([(("oracle", "spatial_disturbances"), [0.01, 0.0])], r"\[oracle\] spatial_disturbances must all be > 0"),
    "zero sphere radius": ([(("environment", 0), {"type": "sphere", "center": [0, 0, -1], "radius": 0.0})], r"\[\[environment\]\] #1 \(sphere\) radius must be > 0"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD))
def test_invalid_task_is_refused_naming_the_key(tmp_path, case):
    edits, pattern = BAD[case]
    data = copy.deepcopy(base_task())
    for path, value in edits:
        _set(data, path, value)
    path = write(tmp_path, data)
    with pytest.raises(TaskError) as info:
        load_task(path)
    message = str(info.value)
    assert message.startswith("bad.toml: "), message
    assert re.search(pattern, message), message


def test_invalid_toml_and_missing_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("name = 'x'\n[object\nmesh = 1\n")
    with pytest.raises(TaskError, match=r"^broken\.toml: invalid TOML"):
        load_task(path)
    with pytest.raises(TaskError, match=r"absent\.toml: task file .* does not exist"):
        load_task(tmp_path / "absent.toml")
    with pytest.raises(
        TaskError, match=r"unknown built-in task 'box_psh' \(did you mean 'box_push'\?\)"
    ):
        load_builtin("box_psh")


def test_resolve_task_takes_built_in_names_then_paths(tmp_path, monkeypatch):
    assert resolve_task("box_push").source == load_builtin("box_push").source
    file = tmp_path / "mine.toml"
    file.write_text(builtin_tasks()["box_push"].read_text().replace('"../', f'"{MODELS_DIR.as_posix()}/'))
    monkeypatch.chdir(tmp_path)
    # A file given without a folder or suffix is still a file.
    no_suffix = tmp_path / "mine"
    no_suffix.write_text(file.read_text())
    for spec in (file, str(file), "mine.toml", "mine"):
        assert resolve_task(spec).source == Path(spec).resolve(), spec
    assert resolve_task("box_push", seed=3).seed == 3
    with pytest.raises(TaskError, match=r"unknown built-in task 'box_psh' \(did you mean 'box_push'\?\)"):
        resolve_task("box_psh")
    with pytest.raises(TaskError, match=r"gone\.toml: task file .* does not exist"):
        resolve_task("gone.toml")
    with pytest.raises(TaskError, match=r"does not exist"):
        resolve_task("sub/gone")


def test_task_error_is_value_error():
    assert issubclass(TaskError, ValueError)
