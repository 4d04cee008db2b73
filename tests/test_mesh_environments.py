"""End-to-end STOCS on mesh environments (baked grids with exact Coal distances for the
index points): a flat board, a wall, a corner, a shelf. Every claim is checked by the
independent verify (which solve_task runs, with the Coal mesh-level check of the object
mesh against the environment mesh) and by exact point-to-mesh distances of the cloud.
The tasks on the slope, step, bowl and curve meshes were added after every solver
constant was set (tools/check_constants.py holds them out)."""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.pointcloud import sample_count
from stocs_pin.stocs import solve_task, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.verify import check, mesh_check

MESH_TASKS = ["box_board", "box_wall", "box_corner", "box_shelf", "cylinder_wall", "box_wall_pivot",
              "box_slope", "box_ledge", "box_bowl", "cylinder_curve", "box_wall_slide", "edge_wall_slide"]


@pytest.fixture(scope="module", params=MESH_TASKS)
def solved(request):
    task = load_builtin(request.param)
    options = stocs_options_for(task)
    return task, options, solve_task(task, options)


def test_mesh_task_solves_and_the_physics_holds(solved):
    task, options, result = solved
    pb = task.problem
    assert all(p.kind == "mesh" for p in task.environment_parts)
    assert result.success, result.message
    # The mesh-level check solve_task ran: the object mesh at each planned pose against the
    # environment mesh, exact Coal distances.
    assert result.verification["mesh_penetration"] <= options.penetration_tolerance
    # Recomputed here from the result alone, with the tolerances of the solver's options.
    phys = check(pb, result, task.points, options)
    assert phys.passes(), phys.failures()
    assert phys.penetration <= options.penetration_tolerance
    assert phys.balance_force <= 1e-6 and phys.balance_torque <= 1e-6
    assert phys.start_error <= pb.start_tolerance + 1e-9 and phys.goal_error <= pb.goal_tolerance + 1e-9


def test_loaded_forces_lie_in_the_cones_of_the_faces_they_touch(solved):
    """Recomputed with Coal's own call on each task's meshes (not the solver's contact
    normals, which are smoothed): every loaded force lies in the friction cone about the
    normal of the face nearest its contact point (where that point lies on a face)."""
    import coal

    task, options, result = solved
    pb = task.problem

    def bvh_of(vertices, faces):
        bvh = coal.BVHModelOBBRSS()
        v, f = np.ascontiguousarray(vertices, float), np.ascontiguousarray(faces, np.int64)
        bvh.beginModel(len(f), len(v))
        bvh.addVertices(v)
        bvh.addTriangles(f)
        bvh.endModel()
        normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return [(bvh, normal / np.linalg.norm(normal, axis=1, keepdims=True))]

    # The triangles of each contact part (a convex patch's own, or a component's mesh).
    parts = pb.environment.contact_parts
    if len(parts) > 1:
        geometry = [getattr(q, "distance_to_patch", None) or getattr(q, "exact", None) for q in parts]
        meshes = [bvh_of(g.vertices, g.faces) if g is not None else [] for g in geometry]
    else:
        meshes = [sum((bvh_of(e.mesh.vertices, e.mesh.faces) for e in task.environment_parts), [])]
    cloud = result.solver_cloud(task.points)
    checked = 0
    for t, (X, idx, forces) in enumerate(zip(result.poses, result.contact_indices, result.contact_forces)):
        loaded = np.linalg.norm(forces, axis=1) > 1e-2 * pb.weight
        world = cloud[np.asarray(idx)[loaded]] @ X.rotation.T + X.translation
        part_of = (np.asarray(result.contact_parts[t])[loaded] if len(parts) > 1
                   else np.zeros(len(world), dtype=np.int64))
        for point, force, j in zip(world, np.asarray(forces)[loaded], part_of):  # a handful per step
            tf = coal.Transform3s()
            tf.setTranslation(point)
            best = None
            for bvh, normal in meshes[j]:  # the nearest face of the contact's own part
                res = coal.DistanceResult()
                d = coal.distance(bvh, coal.Transform3s(), coal.Sphere(0.0), tf, coal.DistanceRequest(), res)
                if best is None or d < best[0]:
                    best = (d, normal[res.b1], np.asarray(res.getNearestPoint1()))
            if best is None:  # a primitive part: nothing smoothed there
                continue
            _, n, q = best
            outward = (parts[j] if len(parts) > 1 else pb.environment).evaluate_exact(point[None])[1][0]
            n = n if outward @ n >= 0 else -n
            f_n = force @ n
            # On a face (p - q along its normal), not at an edge or a vertex, where the
            # normal cone is wider.
            offset = point - q
            if np.linalg.norm(offset - (offset @ n) * n) <= 1e-6 * np.linalg.norm(offset) + 1e-15:
                assert np.linalg.norm(force - f_n * n) - pb.friction * f_n <= 1e-6 * pb.weight
                checked += 1
    assert checked > 0


def test_whole_cloud_stays_out_of_the_exact_mesh(solved):
    task, options, result = solved
    env = task.problem.environment
    cloud = np.vstack([task.points, result.refined_points])
    world = np.concatenate([cloud @ X.rotation.T + X.translation for X in result.poses])
    phi, _ = env.evaluate_exact(world)
    assert -phi.min() <= options.penetration_tolerance
    # The grid broad phase and the exact distances agree to a fraction of a cell here.
    assert np.abs(env.distance(world) - phi).max() <= 0.5 * env.resolution


@pytest.mark.parametrize("solved", ["box_wall_pivot"], indirect=True)
def test_box_wall_pivot_turns_about_its_edge_and_ends_on_the_wall(solved):
    """The plan is the move the task names: once the cube tilts, the load on the floor stays
    on the cloud points along the far bottom edge, which hardly slide (a pivot), the robot
    pushes towards the wall throughout, and at the goal the cube's top edge is at the
    wall. Contact points are rebuilt here from the cloud, the indices and the poses (the
    physics of the plan is checked by the test above)."""
    task, _, result = solved
    assert result.success, result.message
    edge_y, wall_y = 0.575, 0.6  # the file's pivot line (far bottom edge) and wall face
    spacing = 0.005  # the file's cloud resolution: no sample lies exactly on the edge
    previous = {}
    for t in range(len(result.poses)):
        world, _, _, idx = _loaded_contacts(task, result, t, with_indices=True)
        on_floor = world[:, 2] < 1e-4
        assert on_floor.any(), f"step {t}: no loaded contact on the floor"
        assert result.robot_forces[t].sum(axis=0)[1] > 0.0, f"step {t}: robot not pushing towards the wall"
        if t == 0:  # the cube at rest on its face: its load anywhere under it
            continue
        assert np.abs(world[on_floor, 1] - edge_y).max() < spacing / 2, f"step {t}: floor load off the edge"
        # A loaded point slides less than 0.5 mm per step, where the near edge rises 2.5 mm.
        current = dict(zip(idx[on_floor].tolist(), world[on_floor]))
        for i in current.keys() & previous.keys():
            assert np.linalg.norm(current[i] - previous[i]) < 5e-4, f"step {t}: point {i} slides"
        previous = current
    # At the goal the cube's far top edge is at the wall face, at most 1 mm in (the mesh
    # tolerance) or short of it; wall.obj is one mesh with the floor, so its mesh distance
    # alone would not tell. The wall carries no load there: the 5 mm cloud has no sample on
    # that edge, its nearest ones stop short of the wall by about 1 mm, so the robot holds
    # the cube (README, Mesh environments).
    X = result.poses[-1]
    top_edge = np.array([[-0.025, 0.025, 0.025], [0.025, 0.025, 0.025]]) @ X.rotation.T + X.translation
    assert np.all(np.abs(top_edge[:, 1] - wall_y) <= 1e-3), top_edge
    goal = mesh_check(task.mesh, result.pose_array[-1:], task.environment_parts)
    assert goal.penetration[0] <= 1e-3


def _loaded_contacts(task, result, t, share=0.01, with_indices=False):
    """World positions, object-frame positions and forces (and, ``with_indices``, cloud
    indices) of the contacts of step ``t`` that carry more than ``share`` of the weight,
    rebuilt from the cloud and the pose."""
    cloud = np.vstack([task.points, result.refined_points])
    idx, forces = result.contact_indices[t], result.contact_forces[t]
    loaded = np.linalg.norm(forces, axis=1) > share * task.problem.body.mass * 9.81
    X = result.poses[t]
    body = cloud[idx[loaded]]
    out = body @ X.rotation.T + X.translation, body, forces[loaded]
    return (*out, idx[loaded]) if with_indices else out


@pytest.mark.parametrize("solved", ["box_slope"], indirect=True)
def test_box_slope_slides_flat_up_the_incline(solved):
    """The cube keeps its face on the 15 deg incline (its orientation is the start's), every
    load lies on the incline's plane, the cube climbs at every step (the start and goal
    bounds fix only the whole climb), and the robot pushes up the incline while it moves."""
    task, _, result = solved
    assert result.success, result.message
    angle = np.radians(15.0)
    up = np.array([np.cos(angle), 0.0, np.sin(angle)])  # along the incline, uphill
    normal = np.array([-np.sin(angle), 0.0, np.cos(angle)])
    foot = np.array([0.3, 0.0, 0.0])  # the incline's foot line
    R0 = task.problem.start.rotation
    for t in range(len(result.poses)):
        X = result.poses[t]
        assert np.linalg.norm(pin.log3(R0.T @ X.rotation)) < 2e-3, f"step {t}: the cube tips"
        world, _, _ = _loaded_contacts(task, result, t)
        assert len(world), f"step {t}: nothing holds the cube"
        assert np.abs((world - foot) @ normal).max() < 1e-4, f"step {t}: a load off the incline's plane"
        assert np.all((world[:, 0] > 0.3) & (world[:, 0] < 0.7)), f"step {t}: a load off the incline"
        if t:
            step = X.translation - result.poses[t - 1].translation
            assert step @ up > 0.0, f"step {t}: the cube does not climb"
            assert result.robot_forces[t].sum(axis=0) @ up > 0.0, f"step {t}: the robot does not push uphill"


@pytest.mark.parametrize("solved", ["box_ledge"], indirect=True)
def test_box_ledge_overhangs_the_edge_on_the_level_alone(solved):
    """The cube slides flat (it never tips over the edge, which would also put its loads on
    the edge line), every load stays on the raised level (x >= 0.5, z = 0.03) and none
    reaches over the edge into the air; at the goal, by the exact mesh distance, its lowest
    corners beyond the edge are in the air, 2 cm from the riser."""
    task, _, result = solved
    assert result.success, result.message
    edge_x, level_z = 0.5, 0.03
    for t in range(len(result.poses)):
        tilt = np.linalg.norm(pin.log3(result.poses[t].rotation))
        assert tilt < 2e-3, f"step {t}: the cube tips by {tilt:.1e} rad"
        world, _, _ = _loaded_contacts(task, result, t)
        assert len(world), f"step {t}: nothing holds the cube"
        assert np.all(world[:, 0] >= edge_x - 1e-4), f"step {t}: a load beyond the edge: {world[:, 0].min()}"
        assert np.abs(world[:, 2] - level_z).max() < 1e-4, f"step {t}: a load off the level"
    X = result.poses[-1]
    corners = np.array([[sx, sy, -0.025] for sx in (-0.025, 0.025) for sy in (-0.025, 0.025)])
    corners = corners @ X.rotation.T + X.translation
    outside = corners[corners[:, 0] < edge_x]
    assert len(outside) == 2, corners
    assert np.allclose(outside[:, 2], level_z, atol=1e-3)
    phi, _ = task.problem.environment.evaluate_exact(outside)
    # In the air: as far from the mesh as from the riser (2 cm), the lower floor being 3 cm down.
    assert np.allclose(phi, edge_x - outside[:, 0], atol=1e-4) and np.all(phi > 0.018), phi


def test_with_less_friction_the_ledge_push_slides_with_saturated_friction():
    """A held-out variant (tools/task_variants.py, ``mu06``): box_ledge with friction 0.6.
    Its face-normal pass stalled on an unloaded point beside the step's side face whose
    gradient was a face's normal 76 deg off the distance's, and the plan kept a contact
    sliding with 13 % of its cone's friction (dissipation 7e-3 W, the check failed)."""
    task = load_builtin("box_ledge")
    task = dataclasses.replace(task, problem=dataclasses.replace(task.problem, friction=0.6))
    options = stocs_options_for(task)
    result = solve_task(task, options)
    assert result.success, result.message
    phys = check(task.problem, result, task.points, options)
    assert phys.passes(), phys.failures()
    assert phys.dissipation <= phys.tolerances.dissipation


def _variant(load_tool, tmp_path, name, kind, seed=None):
    """The ``kind`` variant of built-in task ``name`` (tools/task_variants.py), loaded."""
    import tomllib

    from stocs_pin.tasks import builtin_tasks, load_task

    tool = load_tool("task_variants")
    source = builtin_tasks()[name]
    with open(source, "rb") as stream:
        data = tool.VARIANTS[kind](tool._absolute_paths(tomllib.load(stream), source.parent))
    path = tmp_path / f"{name}_{kind}.toml"
    path.write_text(tool.to_toml(data))
    return load_task(path, seed=seed)


def test_on_a_coarse_grid_the_corner_push_loads_and_converges(load_tool, tmp_path):
    """box_corner with its environment baked onto an 8 mm grid (tools/task_variants.py,
    ``grid8``). The grid puts the cube's edge in the corner 1.3 mm (start) and 2.6 mm
    (goal) into the walls, where the exact distance is 0: the task was rejected, and past
    that the loop stalled on a whole-cloud penetration of 2.5 mm that no point could
    mend. Whole-cloud penetration is now judged on exact distances where the grid says a
    point is inside (sdf.exact_deepest), in the reader, the loop and verify."""
    task = _variant(load_tool, tmp_path, "box_corner", "grid8")
    assert task.problem.environment.resolution == 0.008
    options = stocs_options_for(task)
    result = solve_task(task, options)
    assert result.success, result.message
    assert result.verification["mesh_penetration"] <= options.penetration_tolerance
    phys = check(task.problem, result, task.points, options)
    assert phys.passes(), phys.failures()


def test_on_a_scanned_table_the_retry_with_the_exact_gradient_pivots_the_box(load_tool, tmp_path):
    """box_pivot on the scanned table of tools/task_variants.py (``scan``: 1.7 cm cells,
    0.2 mm height noise, start and goal settled), cloud seed 2. With the distance rows
    linearised with the smoothed contact normal the loop ends relaxed (the facets' normals
    lie 14 mrad, median, off it); the retry with ``distance_gradient="exact"``
    (``StocsOptions.exact_gradient_retry``) plans it, and the plan passes the check, the
    Coal mesh-level one included. Both attempts are in the result's log."""
    task = _variant(load_tool, tmp_path, "box_pivot", "scan", seed=2)
    assert [p.kind for p in task.environment_parts] == ["mesh"]
    options = stocs_options_for(task)
    result = solve_task(task, options)
    assert result.success, result.message
    gradients = [it.distance_gradient for it in result.iterations]
    assert gradients[0] == "contact" and gradients[-1] == "exact"
    assert [it.iteration for it in result.iterations] == list(range(1, len(gradients) + 1))
    assert "with the exact distance gradient; the first attempt, with the contact normal: " in result.message
    assert result.verification["mesh_penetration"] <= options.penetration_tolerance
    phys = check(task.problem, result, task.points, options)
    assert phys.passes(), phys.failures()
    assert phys.widest_loaded_gap <= options.loaded_gap_tolerance


@pytest.mark.parametrize("solved", ["box_bowl"], indirect=True)
def test_box_bowl_tilts_with_the_dish_and_rests_on_its_rim(solved):
    """The cube's tilt follows the dish's slope under it (z = 0.4 r^2: slope 0.8 (x - 0.5)),
    and a flat face in a concave dish rests on its rim: every load lies on the bottom
    face within one cloud spacing of its outline, none near its centre."""
    task, _, result = solved
    assert result.success, result.message
    spacing = 0.005  # the file's cloud resolution
    for t in range(len(result.poses)):
        X = result.poses[t]
        tilt = pin.log3(X.rotation)
        expected = -np.arctan(0.8 * (X.translation[0] - 0.5))
        assert abs(tilt[1] - expected) < 1e-2 and abs(tilt[0]) < 1e-2, f"step {t}: tilt {tilt}"
        _, body, _ = _loaded_contacts(task, result, t)
        assert len(body), f"step {t}: nothing holds the cube"
        assert np.allclose(body[:, 2], -0.025, atol=1e-6), f"step {t}: a load off the bottom face"
        rim = np.abs(body[:, :2]).max(axis=1)
        assert np.all(rim >= 0.025 - 1.2 * spacing), f"step {t}: a load inside the face: {rim}"


@pytest.mark.parametrize("solved", ["cylinder_curve"], indirect=True)
def test_cylinder_curve_rolls_rather_than_slides(solved):
    """The cylinder rolls out of the trough: its axis stays along y, and each loaded point of
    a moving step has slid less than 1 mm along the floor since the step before, while the
    axis advances (about 4.4 mm per step: a point that slid with the axis would have moved
    that much). The turn itself (1.46 rad, s / r - atan z') is fixed by the goal."""
    task, _, result = solved
    assert result.success, result.message
    axis = np.array([0.0, 0.0, 1.0])  # the cylinder's axis, object frame
    for t in range(1, len(result.poses)):
        X, Xp = result.poses[t], result.poses[t - 1]
        assert abs((X.rotation @ axis)[1]) > 0.999, f"step {t}: the axis leaves y"
        advance = np.linalg.norm(X.translation - Xp.translation)
        assert advance > 1e-3, f"step {t}: the cylinder stops"
        world, body, _ = _loaded_contacts(task, result, t)
        assert len(world), f"step {t}: nothing holds the cylinder"
        before = body @ Xp.rotation.T + Xp.translation
        slid = world - before
        # Rolling lifts the material point off the contact (r (1 - cos dphi), about
        # 0.3 mm here); slip is the displacement along the surface, i.e. along x.
        assert np.abs(slid[:, 0]).max() < 1e-3 < advance, f"step {t}: a loaded point slides {slid[:, 0]}"


def test_a_final_stage_converging_when_the_budget_ends_may_finish(monkeypatch):
    """box_ledge with cloud seed 3: the first outer iteration's budget of 20 QPs ends while
    the stage at eps_min converges at about 0.2 per QP (3.3e-7 after 8 QPs). Finishing the
    stage (sqp.FINISH_EXTRA) converges 2 QPs later, and the face-normal pass then moves the
    loads 0.1-0.6 mm from the step's edge, balanced in the cones of normals rounded by up
    to 0.68 rad, into the top face's cones (its first QP starts from forces rebalanced
    about the faces' normals; from the rounded frames' forces it crept at 0.8 per QP and
    did not converge in sqp.FACE_PASS_QPS). Without finishing, the loop goes on from the
    1e-4 relaxation (a relaxed solve stopped by the budget resumes) and ends relaxed in a
    later outer iteration, which fails the true-contact check (then the retry with the
    exact distance gradient plans it, so it is turned off here)."""
    import stocs_pin.sqp as sqp

    task = load_builtin("box_ledge", seed=3)
    options = stocs_options_for(task)
    result = solve_task(task, options)
    assert result.success, result.message
    first = result.iterations[0]
    assert first.sqp_status == "converged"
    budget = options.inner_iterations
    assert budget < first.sqp_iterations <= budget + sqp.FINISH_EXTRA + sqp.FACE_PASS_QPS
    monkeypatch.setattr(sqp, "FINISH_EXTRA", 0)
    cut = solve_task(task, dataclasses.replace(options, exact_gradient_retry=False))
    assert not cut.success and cut.status == "check_failed" and cut.message.startswith("relaxed"), cut.message


@pytest.mark.parametrize("solved", ["box_wall_slide"], indirect=True)
def test_box_wall_slide_leans_on_the_wall(solved):
    """Pushed at 45 deg into the wall, the sliding cube leans on it: at every moving step
    contacts on the wall face (y = 0.6) carry a normal force of at least 10 % of the
    weight (the file's pyramid argument gives 0.70 N under the weight alone), and the
    wall's and the floor's friction both oppose the slide (-x)."""
    task, _, result = solved
    assert result.success, result.message
    weight = task.problem.body.mass * 9.81
    wall_y = 0.6
    for t in range(1, len(result.poses)):
        world, _, forces = _loaded_contacts(task, result, t)
        on_wall = world[:, 1] > wall_y - 1e-4
        on_floor = world[:, 2] < 1e-4
        assert np.all(on_wall | on_floor), f"step {t}: a load neither on the wall nor on the floor"
        assert on_wall.any() and on_floor.any(), f"step {t}: not on both surfaces"
        wall = forces[on_wall].sum(axis=0)
        assert -wall[1] >= 0.1 * weight, f"step {t}: the wall carries {-wall[1]:.3f} N"
        assert wall[0] < 0.0 and forces[on_floor].sum(axis=0)[0] < 0.0, f"step {t}: friction along the slide"


def test_the_seed_0_area_samples_of_the_slanted_block_do_not_touch_floor_and_wall_at_once():
    """Why edge_wall_slide asks for sharp_edges: at the start pose none of the file's area
    samples (seed 0) lies within 0.1 mm of both the floor and the wall, while the edge
    samples of the bottom +y edge lie on both. (Other seeds may put a sample that close:
    a third of 200 did; bench_parts shows the plan failing without edge points.)"""
    task = load_builtin("edge_wall_slide")
    X = task.problem.start
    n_surface = sample_count(task.mesh, 0.005)
    world = task.points @ X.rotation.T + X.translation
    in_crease = (world[:, 1] > 0.6 - 1e-4) & (world[:, 2] < 1e-4)
    assert len(task.points) == n_surface + 114  # the 12 edges in 118 segments, corners once
    assert not in_crease[:n_surface].any()
    assert in_crease[n_surface:].sum() == 11  # the edge in 10 segments, both ends included


@pytest.mark.parametrize("solved", ["edge_wall_slide"], indirect=True)
def test_edge_wall_slide_pushes_on_floor_and_wall_from_the_same_points(solved):
    """The slanted block touches the wall only along its bottom +y edge, so the wall's load
    (at least 0.70 N at every moving step, by the box_wall_slide argument in the task
    file) goes through points in the crease; and at every step some of those points are
    loaded by the floor as well: one point, two contacts (one per convex part of the
    mesh), both carrying, the wall's share through them at least 10 % of the weight."""
    task, _, result = solved
    assert result.success, result.message
    env = task.problem.environment
    assert len(env.contact_parts) >= 2 and result.contact_parts is not None
    weight = task.problem.body.mass * 9.81
    # Which part is the wall: its exact normal at a point on the wall face is -y.
    wall_face = np.array([[0.5, 0.6, 0.07]])
    normals = [part.evaluate_exact(wall_face)[1][0] for part in env.contact_parts]
    wall_parts = [p for p, n in enumerate(normals) if n[1] < -0.99]
    assert wall_parts, normals
    for t in range(1, len(result.poses)):
        world, _, forces, idx = _loaded_contacts(task, result, t, with_indices=True)
        parts = result.contact_parts[t][np.linalg.norm(result.contact_forces[t], axis=1)
                                        > 0.01 * weight]
        on_wall = np.isin(parts, wall_parts)
        assert -forces[on_wall, 1].sum() >= 0.70, f"step {t}: the wall carries {-forces[on_wall, 1].sum():.3f} N"
        crease = world[on_wall]
        assert np.all(crease[:, 1] > 0.6 - 1e-4) and np.all(crease[:, 2] < 1e-4), crease
        assert np.all(forces[on_wall, 1] < 0.0), f"step {t}: a wall force pulls"
        # Points with a loaded wall contact and a loaded floor contact (pressing up).
        dual = on_wall & np.isin(idx, idx[~on_wall & (forces[:, 2] > 0.0)])
        assert -forces[dual, 1].sum() >= 0.1 * weight, (
            f"step {t}: the points loaded by floor and wall carry {-forces[dual, 1].sum():.3f} N of the wall's load")
