"""The diagnostic tools: the static-rest LP of tools/check_rest_poses.py, the plan checks of
tools/verify_plans.py and the held-out variants of tools/task_variants.py."""

import numpy as np
import pytest
import pinocchio as pin

from stocs_pin.geometry.sdf import HalfSpace
from stocs_pin.problem import RigidObject, TrajectoryProblem


def test_rest_lp_holds_a_flat_box_and_not_one_on_its_edge(load_tool):
    tool = load_tool("check_rest_poses")
    side, m = 0.1, 0.5
    g = np.linspace(-side / 2, side / 2, 11)
    u, v = np.meshgrid(g, g, indexing="ij")
    bottom = np.c_[u.ravel(), v.ravel(), np.full(u.size, -side / 2)]
    cloud = np.concatenate([bottom, bottom * [1, 1, -1]])  # bottom and top faces, centred
    body = RigidObject(m, [0, 0, 0], np.eye(3) * m * side**2 / 6, size=side)
    pose = pin.SE3(np.eye(3), np.array([0, 0, 0.3]))
    pb = TrajectoryProblem(HalfSpace(), body, None, pose, pose)
    flat, n_flat = tool.rest_residual(pb, cloud, np.eye(3), np.array([0, 0, 0.3]), 3e-4)
    assert flat < 1e-9 and n_flat == 121  # lowered onto the plane: the whole bottom face
    # Tilted 0.3 rad about x it touches along one edge only, not below the centre of mass:
    # without a robot, the cheapest imbalance is the weight's torque about that edge,
    # m g d with d the horizontal distance from the centre of mass to the edge.
    R = pin.exp3(np.array([0.3, 0.0, 0.0]))
    tilted, n_edge = tool.rest_residual(pb, cloud, R, np.array([0, 0, 0.3]), 3e-4)
    assert n_edge == 11
    edges = np.array([[0, -side / 2, -side / 2], [0, side / 2, -side / 2]]) @ R.T
    d = abs(edges[np.argmin(edges[:, 2]), 1])
    assert np.isclose(tilted, m * 9.81 * d, rtol=1e-6)


def test_rest_lp_counts_only_rests_within_the_position_bounds(load_tool):
    """A cube lowered onto the plane from 0.3 m rests with its centre at half its side; with
    a lower position bound above that height the solver cannot place it there."""
    from dataclasses import replace

    from stocs_pin.problem import Bounds

    tool = load_tool("check_rest_poses")
    side = 0.1
    g = np.linspace(-side / 2, side / 2, 5)
    cloud = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    body = RigidObject(0.5, [0, 0, 0], np.eye(3) * 0.5 * side**2 / 6, size=side)
    pose = pin.SE3(np.eye(3), np.array([0, 0, 0.3]))
    pb = TrajectoryProblem(HalfSpace(), body, None, pose, pose)
    x = tool.rested_position(pb, cloud, np.eye(3), pose.translation)
    np.testing.assert_allclose(x, [0, 0, side / 2], atol=1e-9)
    assert tool.within_bounds(pb, x)
    high = replace(pb, bounds=Bounds(position=np.array([[-1.0, -1.0, 0.06], [1.0, 1.0, 1.0]])))
    assert not tool.within_bounds(high, x)


def test_verify_plans_prints_cloud_and_mesh_penetration_per_step(load_tool, capsys):
    tool = load_tool("verify_plans")
    assert tool.main(["--builtin", "box_push"]) == 0
    out = capsys.readouterr().out
    assert "mesh_penetration" in out and "cloud penetration (mm)" in out and "=> PASS" in out


def test_task_variants_round_trip_every_builtin_file_and_change_one_thing(load_tool, tmp_path):
    """The variants' TOML writer gives back every built-in file's data, and each variant
    changes what it says and nothing else; a pivot gets no ``short`` variant."""
    import tomllib

    from stocs_pin.tasks import builtin_tasks, load_task

    tool = load_tool("task_variants")
    files = builtin_tasks()
    for name, path in files.items():
        with open(path, "rb") as stream:
            data = tomllib.load(stream)
        assert tomllib.loads(tool.to_toml(data)) == data, name
    odd = {"tags": [], "text": 'a\nb"c\\d \u00e9', "limit": float("inf"),
           "table": {"values": [1.5, -2]}, "parts": [{"a": 1, "sub": {"b": 2}}, {"a": 2}]}
    assert tomllib.loads(tool.to_toml(odd)) == odd
    with open(files["box_push"], "rb") as stream:
        original = tool._absolute_paths(tomllib.load(stream), files["box_push"].parent)
    for kind, key, factor in (("heavy", ("object", "mass"), 3.0), ("mu06", ("settings", "friction"), 0.6)):
        changed = tool.VARIANTS[kind](tomllib.loads(tool.to_toml(original)))
        assert changed[key[0]][key[1]] == pytest.approx(factor * original[key[0]][key[1]])
        changed[key[0]][key[1]] = original[key[0]][key[1]]
        assert changed == original
    short = tool.VARIANTS["short"](tomllib.loads(tool.to_toml(original)))
    start, goal = np.array(original["start"]["position"]), np.array(original["goal"]["position"])
    np.testing.assert_allclose(short["goal"]["position"], start + 0.6 * (goal - start))
    path = tmp_path / "box_push__short.toml"
    path.write_text(tool.to_toml(short))
    assert load_task(path).problem.goal.translation == pytest.approx(start + 0.6 * (goal - start))
    with open(files["box_pivot"], "rb") as stream:
        assert tool.VARIANTS["short"](tomllib.load(stream)) is None
    # The seed variants change the cloud's sampling seed only, and the cloud with it.
    reseeded = tool.VARIANTS["seed2"](tomllib.loads(tool.to_toml(original)))
    assert reseeded["object"]["seed"] == original["object"].get("seed", 0) + 2
    path = tmp_path / "box_push__seed2.toml"
    path.write_text(tool.to_toml(reseeded))
    other, same = load_task(path), load_task(files["box_push"])
    assert other.points.shape == same.points.shape and not np.allclose(other.points, same.points)
    del reseeded["object"]["seed"]
    assert reseeded == {**original, "object": {k: v for k, v in original["object"].items() if k != "seed"}}
    assert tool.VARIANTS["seed1"]({"object": {"points": "cloud.npy"}}) is None


def test_yaw_variants_turn_the_whole_scene(load_tool, tmp_path):
    """The quarter-turn variant is the same problem in other world axes: box_step (a plane
    and a box) and box_wall (a mesh) read back with the start turned about the vertical
    through YAW_PIVOT, the robot's contact unchanged in the object frame, the environment's
    distance at every turned cloud point equal to the original's, and the bounds the turned
    boxes. The 30 deg turn keeps the distances of the start's cloud too."""
    import tomllib

    from stocs_pin.tasks import builtin_tasks, load_task

    tool = load_tool("task_variants")
    files = builtin_tasks()
    for name in ("box_step", "box_wall"):
        original = load_task(files[name])
        for kind, degrees in (("yaw90", 90.0), ("yaw30", 30.0)):
            with open(files[name], "rb") as stream:
                data = tool.VARIANTS[kind](tool._absolute_paths(tomllib.load(stream), files[name].parent))
            path = tmp_path / f"{name}__{kind}.toml"
            path.write_text(tool.to_toml(data))
            turned = load_task(path)
            Rz = pin.exp3(np.array([0.0, 0.0, np.radians(degrees)]))
            c = tool.YAW_PIVOT
            for a, b in ((original.problem.start, turned.problem.start), (original.problem.goal, turned.problem.goal)):
                np.testing.assert_allclose(b.rotation, Rz @ a.rotation, atol=1e-12)
                np.testing.assert_allclose(b.translation, Rz @ (a.translation - c) + c, atol=1e-12)
            np.testing.assert_allclose(turned.problem.robot.points, original.problem.robot.points)
            world = original.points @ original.problem.start.rotation.T + original.problem.start.translation
            near = world[original.problem.environment.distance(world) < 0.02]
            assert len(near) > 10
            exact = original.problem.environment.evaluate_exact(near)[0]
            exact_turned = turned.problem.environment.evaluate_exact((near - c) @ Rz.T + c)[0]
            np.testing.assert_allclose(exact_turned, exact, atol=1e-9)
            if kind == "yaw90":
                lo, hi = original.problem.bounds.position
                lo_t, hi_t = turned.problem.bounds.position
                np.testing.assert_allclose(lo_t, [c[0] - (hi[1] - c[1]), c[1] + lo[0] - c[0], lo[2]], atol=1e-12)
                np.testing.assert_allclose(hi_t, [c[0] - (lo[1] - c[1]), c[1] + hi[0] - c[0], hi[2]], atol=1e-12)


def test_scan_variant_puts_the_resting_tasks_on_a_scanned_table(load_tool):
    """The ``scan`` variant swaps the plane for the scanned table (written once, the
    generator's bytes) and settles start and goal; tasks held up by the robot get none."""
    import tomllib

    from stocs_pin.geometry.mesh import load_mesh
    from stocs_pin.geometry.shapes import scanned_table
    from stocs_pin.tasks import builtin_tasks

    tool = load_tool("task_variants")
    files = builtin_tasks()
    with open(files["box_push"], "rb") as stream:
        data = tool.VARIANTS["scan"](tool._absolute_paths(tomllib.load(stream), files["box_push"].parent))
    assert data["environment"] == [{"type": "mesh", "mesh": str(tool.SCAN_TABLE), "resolution": 0.005}]
    assert data["start"]["settle"] is True and data["goal"]["settle"] is True
    np.testing.assert_allclose(load_mesh(tool.SCAN_TABLE).vertices,
                               scanned_table(2e-4, 5e-4, resolution=61, seed=0).vertices, atol=1e-9)
    for name in ("blob_pivot", "cylinder_rim_roll", "sphere_roll", "box_wall"):
        with open(files[name], "rb") as stream:
            assert tool.VARIANTS["scan"](tomllib.load(stream)) is None, name


def test_trace_solve_measures_the_frame_refreshes(load_tool, capsys):
    """The SQP's log says what refreshing the contact frames does to the merit of each
    accepted point: nothing on a plane (the frames do not turn: the ratio is exactly 1),
    and on box_bowl's faceted dish the refreshed frames raise it (the corners' facet normals
    change under the SQP). A failed plain QP is logged with the elastic iteration it led to
    (sphere_roll has some), and the tool's kinds count each proxsuite QP once, with its own
    seconds. The tool exits 0 on a successful plan, 2 on an unknown task."""
    from stocs_pin.stocs import solve_task
    from stocs_pin.tasks import load_builtin

    tool = load_tool("trace_solve")
    assert tool.main(["box_push"]) == 0
    out = capsys.readouterr().out
    assert "box_push: converged, success" in out and "median ratio 1.00" in out
    failed_plain = 0
    for name in ("box_push", "box_bowl", "sphere_roll"):
        result = solve_task(load_builtin(name))
        assert result.success, name
        qps = [q for it in result.iterations for q in it.qps]
        assert len(qps) <= sum(it.sqp_iterations for it in result.iterations)
        for q in qps:
            assert q.qp_mode == "elastic" or not q.plain_status, (name, q)
            assert 0.0 <= q.plain_time <= q.qp_time and (q.plain_time > 0) == bool(q.plain_status), (name, q)
        failed_plain += sum(bool(q.plain_status) for q in qps)
        kinds = tool.qp_kinds(qps)
        assert kinds.get("plain QP solved", (0, 0.0))[0] == sum(q.qp_mode == "plain" for q in qps)
        assert kinds.get("elastic QP", (0, 0.0))[0] == sum(q.qp_mode == "elastic" for q in qps)
        assert sum(n for k, (n, _) in kinds.items() if k.startswith("plain QP ") and k != "plain QP solved") == \
            sum(bool(q.plain_status) for q in qps)
        assert sum(t for _, t in kinds.values()) == pytest.approx(sum(q.qp_time for q in qps))
        ratios = tool.refresh_ratios(qps)
        assert len(ratios) >= 2, name
        if name == "box_push":
            assert np.all(ratios == 1.0)
        elif name == "box_bowl":
            assert ratios.max() > tool.JUMP_RATIO
    assert failed_plain > 0  # sphere_roll's plain QPs proven infeasible before elastic ones
    assert tool.main(["no_such_task"]) == 2
    assert "unknown built-in task" in capsys.readouterr().err
