"""The arm layer (stocs_pin.robot): IK, torques, collisions, end-to-end mapping, re-planning,
bad input. Every reported number is recomputed here independently of robot.py."""

from __future__ import annotations

import dataclasses
import math

import coal
import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.cli import main
from stocs_pin.geometry.sdf import Box, HalfSpace
from stocs_pin.mpcc import InnerMPCC, pyramid_edges
from stocs_pin.robot import (
    Arm,
    ArmError,
    ArmPlan,
    CollisionScene,
    IKMethod,
    IKOptions,
    MappingOptions,
    base_from_xyz_yaw,
    dynamic_torques,
    ik_error,
    map_to_robot,
    patch_frame,
    patch_wrench,
    replan_for_robot,
    robot_force_limit,
    search_base,
    solve_ik,
    static_torques,
)
from stocs_pin.sqp import PAPER_SCHOLTES, SQPOptions
from stocs_pin.stocs import solve, stocs_options_for
from stocs_pin.tasks import EnvironmentPart, TaskError, load_builtin, load_task


def loose_options(task):
    """These tests are about the arm, not about contact quality: the plans use the single
    loose relaxation (PAPER_SCHOLTES, no loaded-gap goal). It was chosen when the default
    homotopy did not reach true contact on box_pivot, sphere_roll and blob_pivot; all three
    do now, and test_homotopy.py and test_stocs.py test that goal."""
    return stocs_options_for(task, verbose=False, sqp=SQPOptions(scholtes=PAPER_SCHOLTES),
                             loaded_gap_tolerance=math.inf)


@pytest.fixture(scope="module")
def panda() -> Arm:
    return Arm.load("panda")


@pytest.fixture(scope="module")
def solved():
    """box_push and box_pivot solved once (task, result)."""
    out = {}
    for name in ("box_push", "box_pivot"):
        task = load_builtin(name)
        result = solve(task.problem, task.points, loose_options(task))
        assert result.success, f"{name}: STOCS failed ({result.message})"
        out[name] = (task, result)
    return out


def _rot_err(A: pin.SE3, B: pin.SE3) -> float:
    return float(np.linalg.norm(pin.log3(A.rotation.T @ B.rotation)))


# =========================================================================== loading
def test_panda_model_and_tool_frame(panda):
    assert panda.model.nq == 7  # fingers locked
    assert panda.tool_frame == "panda_hand_tcp"
    names = {panda.collision_model.geometryObjects[i].name for i in panda.patch_geometry}
    assert names == {"panda_hand_0"} | {
        f"panda_{side}finger_{k}" for side in ("left", "right") for k in range(4)
    }
    assert "panda_link7" not in panda.patch_frames  # the wrist is checked against the object
    assert all(
        "link0" in panda.collision_model.geometryObjects[i].name for i in panda.base_geometry
    )


def test_ur5_loads_with_tool0():
    arm = Arm.load("ur5")
    assert arm.model.nq == 6 and arm.tool_frame == "tool0"
    assert "wrist_3_link" in arm.patch_frames and "wrist_2_link" not in arm.patch_frames
    assert arm.patch_geometry


def test_urdf_path_with_package_dirs(panda):
    import example_robot_data as erd

    wrapper = erd.load("ur5")
    urdf = wrapper.urdf if hasattr(wrapper, "urdf") else None
    if urdf is None:
        pytest.skip("example-robot-data does not expose the URDF path")
    share = str(urdf).split("/example-robot-data/")[
        0
    ]  # package://example-robot-data/... lives here
    arm = Arm.load(urdf, tool_frame="tool0", package_dirs=[share])
    assert arm.model.nq == 6 and arm.collision_model.ngeoms > 0
    with pytest.raises(ArmError, match=r"does not load .*could not be found.*package dirs"):
        Arm.load(urdf, tool_frame="tool0", package_dirs=["/nonexistent"])


def test_unknown_robot_and_frame_are_clear_errors():
    with pytest.raises(ArmError, match=r"unknown robot 'pandaa'.*closest names: panda"):
        Arm.load("pandaa")
    with pytest.raises(ArmError, match=r"no frame 'panda_hand_tpc'.*panda_hand_tcp"):
        Arm.load("panda", tool_frame="panda_hand_tpc")
    with pytest.raises(ArmError, match="does not exist"):
        Arm.load("/nonexistent/robot.urdf")


def test_placed_models_bake_the_base(panda):
    base = base_from_xyz_yaw(0.3, -0.2, 0.1, 0.7)
    model, _visual, collision = panda.placed_models(base)
    q = panda.random_configuration(np.random.default_rng(3))
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    expected = base * panda.tool_placement(q)
    assert np.allclose(data.oMf[panda.tool_frame_id].homogeneous, expected.homogeneous, atol=1e-12)
    gdata = pin.GeometryData(collision)
    pin.updateGeometryPlacements(model, data, collision, gdata, q)
    assert np.allclose(
        gdata.oMg[0].translation,
        base.translation
        + base.rotation @ panda.collision_model.geometryObjects[0].placement.translation,
    )


# =========================================================================== IK
@pytest.mark.parametrize("method", [IKMethod.DLS, IKMethod.QP])
def test_ik_reaches_forward_kinematics_targets(panda, method):
    rng = np.random.default_rng(0)
    opts = IKOptions(method=method)
    for _ in range(12):
        q_true = panda.random_configuration(rng)
        target = panda.tool_placement(q_true)
        # Start from a nearby configuration (as along a trajectory) and from the reference.
        start = panda.clamp(q_true + rng.normal(scale=0.3, size=7))
        res = solve_ik(panda, target, start, opts)
        reached = panda.tool_placement(res.q)  # independent FK
        assert res.reached
        assert np.linalg.norm(reached.translation - target.translation) < 1e-6
        assert _rot_err(reached, target) < 1e-6
        lo, hi = panda.model.lowerPositionLimit, panda.model.upperPositionLimit
        assert np.all(res.q >= lo) and np.all(res.q <= hi)


def test_ik_reaches_fk_targets_from_the_reference_with_restarts(panda):
    rng = np.random.default_rng(10)
    for _ in range(10):
        target = panda.tool_placement(panda.random_configuration(rng))
        res = solve_ik(panda, target, panda.q_reference)
        for _ in range(12):  # what map_to_robot does with IKOptions.restarts
            if res.reached:
                break
            res = solve_ik(panda, target, panda.random_configuration(rng))
        reached = panda.tool_placement(res.q)
        assert np.linalg.norm(reached.translation - target.translation) < 1e-6
        assert _rot_err(reached, target) < 1e-6


def test_ik_error_jacobian_matches_finite_differences(panda):
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(5):
        q = panda.random_configuration(rng)
        target = panda.tool_placement(panda.random_configuration(rng))
        _, J = ik_error(panda, q, target)
        fd = np.zeros_like(J)
        for k in range(panda.model.nv):
            dq = np.zeros(panda.model.nv)
            dq[k] = h
            ep = ik_error(panda, pin.integrate(panda.model, q, dq), target)[0]
            em = ik_error(panda, pin.integrate(panda.model, q, -dq), target)[0]
            fd[:, k] = (ep - em) / (2 * h)
        assert np.max(np.abs(fd - J)) < 1e-6 * max(1.0, np.abs(J).max())


def test_point_contact_ik_leaves_the_approach_rotation_free(panda):
    rng = np.random.default_rng(1)
    q_true = panda.random_configuration(rng)
    target = panda.tool_placement(q_true)
    # Spin the target about its approach axis: the 5-D IK reaches it from q_true unchanged.
    spun = target * pin.SE3(pin.utils.rotate("z", 1.0), np.zeros(3))
    res = solve_ik(panda, spun, q_true, IKOptions(), point_contact=True)
    reached = panda.tool_placement(res.q)
    assert res.reached
    assert np.linalg.norm(reached.translation - spun.translation) < 1e-6
    assert math.acos(min(1.0, reached.rotation[:, 2] @ spun.rotation[:, 2])) < 1e-6
    # ... while the 6-D residual of the spun rotation stays (about 1 rad).
    assert _rot_err(reached, spun) > 0.5


def test_out_of_workspace_target_is_unreachable(panda):
    target = pin.SE3(np.eye(3), np.array([2.5, 0.0, 0.5]))
    res = solve_ik(panda, target, panda.q_reference, IKOptions(restarts=3))
    assert not res.reached
    assert res.position_error > 1.0  # the residual is reported, not clipped away
    assert np.isclose(
        res.position_error,
        np.linalg.norm(panda.tool_placement(res.q).translation - target.translation),
    )


# =========================================================================== wrench and torques
def test_patch_wrench_is_the_sum_of_moments():
    rng = np.random.default_rng(2)
    points, forces, origin = rng.normal(size=(5, 3)), rng.normal(size=(5, 3)), rng.normal(size=3)
    W = patch_wrench(points, forces, origin)
    f = np.zeros(3)
    m = np.zeros(3)
    for p, fj in zip(points, forces):
        f += fj
        r = p - origin
        m += np.array(
            [r[1] * fj[2] - r[2] * fj[1], r[2] * fj[0] - r[0] * fj[2], r[0] * fj[1] - r[1] * fj[0]]
        )
    assert np.allclose(W, np.concatenate([f, m]), atol=1e-13)


def test_static_torques_match_rnea_with_external_force(panda):
    rng = np.random.default_rng(4)
    model = panda.model
    data = model.createData()
    joint = model.frames[panda.tool_frame_id].parentJoint
    for _ in range(10):
        q = panda.random_configuration(rng)
        W = rng.normal(size=6) * np.array([10, 10, 10, 1, 1, 1])  # at the tool, world axes
        tau = static_torques(panda, q, W)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        p_tool = data.oMf[panda.tool_frame_id].translation
        oMi = data.oMi[joint]
        # The object pushes the arm with -W; written at the joint origin, joint axes.
        f_world, m_world = -W[:3], -W[3:] + np.cross(p_tool - oMi.translation, -W[:3])
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        fext[joint] = pin.Force(oMi.rotation.T @ f_world, oMi.rotation.T @ m_world)
        ref = pin.rnea(model, data, q, np.zeros(model.nv), np.zeros(model.nv), fext)
        assert np.max(np.abs(tau - ref)) < 1e-9
        v, a = rng.normal(size=model.nv), rng.normal(size=model.nv)
        assert np.max(np.abs(dynamic_torques(panda, q, np.zeros(7), np.zeros(7), W) - tau)) < 1e-9
        assert (
            np.max(
                np.abs(
                    dynamic_torques(panda, q, v, a, np.zeros(6)) - pin.rnea(model, data, q, v, a)
                )
            )
            < 1e-9
        )


# =========================================================================== collisions
def _coal_distance(scene: CollisionScene, i: int, j: int) -> float:
    gm, gd = scene.geom_model, scene.geom_data
    a, b = gm.geometryObjects[i], gm.geometryObjects[j]
    Ta = coal.Transform3s(gd.oMg[i].rotation, gd.oMg[i].translation)
    Tb = coal.Transform3s(gd.oMg[j].rotation, gd.oMg[j].translation)
    return coal.distance(
        a.geometry, Ta, b.geometry, Tb, coal.DistanceRequest(), coal.DistanceResult()
    )


def test_collisions_detected_clear_and_equal_to_coal(panda):
    q = panda.q_reference
    probe = CollisionScene(panda, [EnvironmentPart("plane", HalfSpace([0, 0, 1], 0.0))])
    probe.check(q)
    lowest = min(
        _coal_distance(probe, p.first, p.second)
        for p in probe.geom_model.collisionPairs
        if p.second in probe.env_ids
    )  # height of the lowest non-base link
    # A table top 20 cm up through the arm: collision; 2 cm below the lowest link: clear.
    for offset, expect_hit in ((lowest + 0.2, True), (lowest - 0.02, False)):
        parts = [
            EnvironmentPart("plane", HalfSpace([0, 0, 1], offset)),
            EnvironmentPart(
                "box", Box(pin.SE3(np.eye(3), np.array([2.0, 0, offset])), [0.1, 0.1, 0.1])
            ),
        ]
        scene = CollisionScene(panda, parts)
        scene.set_base(pin.SE3.Identity())
        report = scene.check(q)
        assert bool(report.colliding) == expect_hit
        assert (report.min_distance <= 0) == expect_hit
        n_exact = 0
        for k, pair in enumerate(scene.geom_model.collisionPairs):
            coal_d = _coal_distance(scene, pair.first, pair.second)
            if np.isfinite(report.distances[k]):  # within the window: Coal's exact distance
                assert abs(report.distances[k] - coal_d) < 1e-9
                n_exact += 1
            else:  # pruned by the broad phase: truly farther than the window
                assert coal_d >= scene.window - 1e-9
            if not expect_hit and pair.second in scene.env_ids:
                assert coal_d > 0
        assert n_exact >= 1
        if not expect_hit:
            assert abs(report.min_distance - 0.02) < 1e-6  # the lowest link, 2 cm above the table
        assert np.isclose(report.min_distance, min(np.min(report.distances), scene.window))


def test_moving_the_base_moves_the_scene(panda):
    parts = [
        EnvironmentPart("box", Box(pin.SE3(np.eye(3), np.array([0.5, 0.0, 0.5])), [0.1, 0.1, 0.1]))
    ]
    scene = CollisionScene(panda, parts)
    q = panda.q_reference
    scene.set_base(pin.SE3.Identity())
    far = scene.check(q).min_distance
    tip = pin.SE3(np.eye(3), np.array([0.5, 0.0, 0.5]) - panda.tool_placement(q).translation)
    scene.set_base(tip)  # the tool now sits inside the box
    assert scene.check(q).colliding and far > 0


# =========================================================================== targets
def test_patch_frame_and_targets(panda):
    task = load_builtin("box_pivot")
    rb = task.problem.robot
    M = patch_frame(rb.points, rb.normals, task.arm.patch_x)
    assert np.allclose(M.translation, rb.points.mean(axis=0))
    n = rb.normals.mean(axis=0)
    assert np.allclose(M.rotation[:, 2], n / np.linalg.norm(n))
    assert np.allclose(M.rotation.T @ M.rotation, np.eye(3), atol=1e-12) and np.isclose(
        np.linalg.det(M.rotation), 1
    )
    assert np.allclose(M.rotation[:, 1], [0, 1, 0], atol=1e-9)  # patch_x chosen so y is the edge


# =========================================================================== end to end
def _mesh_bvh(mesh) -> coal.BVHModelOBBRSS:
    """A Coal BVH of a mesh, built here (not with the library's helper, which is under test)."""
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(mesh.n_faces, mesh.n_vertices)
    bvh.addVertices(np.asarray(mesh.vertices))
    bvh.addTriangles(np.asarray(mesh.faces))
    bvh.endModel()
    return bvh


def _depth_inside(part, points: np.ndarray) -> float:
    """Deepest penetration (m, >= 0) of ``points`` (world) into an environment part, written
    here independently of the library's signed distances."""
    if isinstance(part.sdf, HalfSpace):
        return float(max(0.0, np.max(part.sdf.offset - points @ part.sdf.normal)))  # solid: n.p <= offset
    if isinstance(part.sdf, Box):
        local = (points - part.sdf.translation) @ part.sdf.rotation
        inside = np.min(part.sdf.half_extents - np.abs(local), axis=1)
        return float(max(0.0, inside.max()))
    assert part.kind == "mesh", part.kind
    v, f = np.asarray(part.mesh.vertices), np.asarray(part.mesh.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Parity of the crossings of an upward ray from each point with the triangles; the
    # points are nudged off the mesh's vertex lines (a ray through an edge shared by two
    # triangles would count twice).
    points = points + np.array([1.234567e-7, 2.345678e-7, 0.0])
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-15  # vertical faces never cross a vertical ray
    a, b, c, det = a[ok], b[ok], c[ok], det[ok]
    px, py = points[:, None, 0] - a[None, :, 0], points[:, None, 1] - a[None, :, 1]
    u = (px * (c[:, 1] - a[:, 1]) - py * (c[:, 0] - a[:, 0])) / det
    w = (py * (b[:, 0] - a[:, 0]) - px * (b[:, 1] - a[:, 1])) / det
    z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + w * (c[:, 2] - a[:, 2])
    crossing = (u >= 0) & (w >= 0) & (u + w <= 1) & (z > points[:, None, 2])
    inside = crossing.sum(axis=1) % 2 == 1
    if not inside.any():
        return 0.0
    bvh = _mesh_bvh(part.mesh)
    depth = 0.0
    for p in points[inside]:  # a few vertices of one link
        req, res = coal.DistanceRequest(), coal.DistanceResult()
        depth = max(depth, coal.distance(coal.Sphere(0.0), coal.Transform3s(np.eye(3), p), bvh,
                                         coal.Transform3s(), req, res))
    return float(depth)


def _check_plan_independently(plan: ArmPlan, task, result, arm: Arm):
    """Recompute the report's claims: FK vs targets, limits, velocities, torques, collisions."""
    model, data = arm.model, arm.model.createData()
    pb = task.problem
    bMpatch = patch_frame(pb.robot.points, pb.robot.normals, task.arm.patch_x)
    bMtool = bMpatch * task.arm.tool_offset
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    # The environment's parts as Coal shapes, written here from the task (planes and boxes,
    # and meshes in the world frame: the built-in tasks' parts).
    env = []
    for part in task.environment_parts:
        if isinstance(part.sdf, HalfSpace):
            env.append((coal.Halfspace(part.sdf.normal, part.sdf.offset), coal.Transform3s()))
        elif isinstance(part.sdf, Box):
            shape = coal.Box(*(2 * part.sdf.half_extents))
            env.append((shape, coal.Transform3s(part.sdf.rotation, part.sdf.translation)))
        elif part.kind == "mesh":
            env.append((_mesh_bvh(part.mesh), coal.Transform3s()))
        else:
            raise AssertionError(f"no independent check for a {part.kind} part")
    bvh = _mesh_bvh(task.mesh)
    gm = arm.collision_model
    gd = pin.GeometryData(gm)
    patch = {gm.geometryObjects[i].name for i in arm.patch_geometry}
    # The base link may rest on its support but not sink into it by more than the mapping's
    # tolerance: its collision vertices, world frame, against each part (an inside test by
    # ray parity and a Coal point distance for meshes, closed forms for planes and boxes).
    pin.updateGeometryPlacements(model, data, gm, gd, arm.q_reference)
    for i in arm.base_geometry:
        oMg = plan.base * gd.oMg[i]
        vertices = np.asarray(gm.geometryObjects[i].geometry.vertices()) @ oMg.rotation.T + oMg.translation
        for part in task.environment_parts:
            depth = _depth_inside(part, vertices)
            assert depth <= MappingOptions().base_tolerance, (gm.geometryObjects[i].name, part.kind, depth)
    for t, oMb in enumerate(result.poses):
        q = plan.q[t]
        oMtarget = oMb * bMtool
        oMtool = plan.base * arm.tool_placement(q)
        assert np.linalg.norm(oMtool.translation - oMtarget.translation) < 1e-4
        assert _rot_err(oMtool, oMtarget) < 1e-3
        assert np.all(q > lo + 1e-6) and np.all(q < hi - 1e-6)
        if t:
            qd = (q - plan.q[t - 1]) / pb.dt
            assert np.all(np.abs(qd) <= model.velocityLimit)
        # Torques from the result's forces, summed point by point.
        p_tool = oMtool.translation
        W = np.zeros(6)
        for p, f in zip(result.robot_points[t], result.robot_forces[t]):
            W[:3] += f
            W[3:] += np.cross(p - p_tool, f)
        J = pin.computeFrameJacobian(model, data, q, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
        R = plan.base.rotation
        J_world = np.vstack([R @ J[:3], R @ J[3:]])
        tau = pin.computeGeneralizedGravity(model, data, q) + J_world.T @ W
        assert np.allclose(tau, plan.tau[t], atol=1e-9)
        assert np.all(np.abs(tau) <= model.effortLimit)
        # Collisions: every non-base link clear of the environment, every non-patch link of
        # the object.
        pin.updateGeometryPlacements(model, data, gm, gd, q)
        for i, go in enumerate(gm.geometryObjects):
            oMg = plan.base * gd.oMg[i]
            Tg = coal.Transform3s(oMg.rotation, oMg.translation)
            if i not in arm.base_geometry:
                for shape, Te in env:
                    req, res = coal.CollisionRequest(), coal.CollisionResult()
                    assert not coal.collide(go.geometry, Tg, shape, Te, req, res), (t, go.name)
            if go.name not in patch:
                req, res = coal.CollisionRequest(), coal.CollisionResult()
                To = coal.Transform3s(oMb.rotation, oMb.translation)
                assert not coal.collide(go.geometry, Tg, bvh, To, req, res), (t, go.name)


@pytest.mark.parametrize("name", ["box_push", "box_pivot"])
def test_end_to_end_with_base_search(panda, solved, name):
    task, result = solved[name]
    plan, stats = search_base(result, task, panda)
    assert plan.ok, plan.message
    assert stats["feasible"] >= 1
    assert all(
        s.reached and not s.colliding and s.torque_ratio <= 1 and s.velocity_ratio <= 1
        for s in plan.steps
    )
    _check_plan_independently(plan, task, result, panda)
    # The task file's own base gives an executable plan as well.
    fixed = map_to_robot(result, task, panda)
    assert fixed.ok, fixed.message
    _check_plan_independently(fixed, task, result, panda)


@pytest.mark.parametrize("name", ["sphere_roll", "box_step", "blob_pivot", "box_wall_pivot", "box_ledge",
                                  "box_slope", "box_bowl"])
def test_other_builtin_tasks_map_at_their_file_base(panda, name):
    task = load_builtin(name)
    result = solve(task.problem, task.points, loose_options(task))
    assert result.success, result.message
    plan = map_to_robot(result, task, panda)  # the [arm] base of the file
    assert plan.ok, plan.message
    assert np.allclose(plan.base.homogeneous, task.arm.base.homogeneous)
    _check_plan_independently(plan, task, result, panda)


def test_arm_plan_files_round_trip(panda, solved, tmp_path):
    task, result = solved["box_push"]
    plan = map_to_robot(result, task, panda, options=MappingOptions(dynamic=True))
    npz, js = plan.save(tmp_path / "arm")
    back = ArmPlan.load(js)
    for key in ("q", "tau", "tau_dynamic", "targets", "wrenches"):
        assert np.array_equal(getattr(back, key), getattr(plan, key))
    assert np.array_equal(back.base_array, plan.base_array)  # stored as [x, y, z, qx, qy, qz, qw]
    assert np.allclose(back.base.homogeneous, plan.base.homogeneous, atol=1e-15)
    assert back.steps == plan.steps and back.ok == plan.ok
    with np.load(npz, allow_pickle=False) as data:
        assert np.allclose(data["base"], pin.SE3ToXYZQUAT(plan.base))  # [x, y, z, qx, qy, qz, qw]


# =========================================================================== re-planning
def _weak_panda(plan: ArmPlan, fraction: float) -> tuple[Arm, int, float]:
    """A Panda whose effort limit, at the joint where the patch adds the most torque relative
    to its limit, is gravity's largest torque plus ``fraction`` of what the patch adds."""
    arm = Arm.load("panda")
    g = np.array([pin.computeGeneralizedGravity(arm.model, arm.data, q) for q in plan.q])
    g_max, tau_max = np.abs(g).max(axis=0), np.abs(plan.tau).max(axis=0)
    limit = arm.model.effortLimit.copy()
    j = int(np.argmax((tau_max - g_max) / limit))
    limit[j] = g_max[j] + fraction * (tau_max[j] - g_max[j])
    arm.model.effortLimit = limit
    return arm, j, g_max[j]


def test_replanning_bounds_the_robot_force_until_the_torques_fit(panda, solved):
    task, result = solved["box_push"]
    plan = map_to_robot(result, task, panda)
    weak, _, _ = _weak_panda(plan, 0.5)
    first = map_to_robot(result, task, weak)
    assert not first.ok and any(s.torque_ratio > 1 for s in first.steps)
    limit, reason = robot_force_limit(first, result, task, weak)
    assert not reason and np.all(limit > 0)
    out = replan_for_robot(
        result, task, weak, task.arm.base, stocs_options=loose_options(task)
    )
    assert out.success, out.message
    assert out.rounds >= 1 and out.result.success
    assert out.plan.ok and all(s.torque_ratio <= 1 for s in out.plan.steps)
    _check_plan_independently(out.plan, task, out.result, weak)
    # The re-planned forces obey the bound: |F_j| <= u_n + sum u_k <= (1 + mu) c_t.
    c = out.limits[-1]
    mu = task.problem.robot.friction
    assert np.all(np.linalg.norm(out.result.robot_forces, axis=-1) <= (1 + mu) * c[:, None] + 1e-6)


def test_replanning_reports_when_gravity_alone_is_too_much(panda, solved):
    task, result = solved["box_push"]
    plan = map_to_robot(result, task, panda)
    weak, j, g_max = _weak_panda(plan, 0.0)
    limit = weak.model.effortLimit.copy()
    limit[j] = 0.5 * g_max
    weak.model.effortLimit = limit
    out = replan_for_robot(result, task, weak, task.arm.base)
    assert not out.success and out.rounds == 0
    assert out.message.startswith("cannot: gravity alone")


def test_robot_force_limit_bounds_the_torques(panda, solved):
    """Random admissible forces up to the bound c_t keep |tau| <= |g| + safety (effort - |g|)."""
    task, result = solved["box_pivot"]
    plan = map_to_robot(result, task, panda)
    limit, reason = robot_force_limit(plan, result, task, panda, safety=0.9)
    assert not reason
    pb = task.problem
    dirs = np.concatenate(
        [pb.robot.normals[:, None], pyramid_edges(pb.robot.normals, pb.friction_edges)], axis=1
    )
    rng = np.random.default_rng(5)
    for t, oMb in enumerate(result.poses):
        q = plan.q[t]
        g = pin.computeGeneralizedGravity(panda.model, panda.data, q)
        for _ in range(20):  # random admissible components: 0 <= u <= c, sum u_f <= mu u_n
            u = rng.uniform(0, limit[t], size=(pb.n_robot, pb.friction_edges + 1))
            scale = np.minimum(1.0, pb.robot.friction * u[:, 0] / u[:, 1:].sum(axis=1))
            u[:, 1:] *= scale[:, None]
            f_world = np.einsum("jk,jkd->jd", u, dirs) @ oMb.rotation.T
            p_world = pb.robot.points @ oMb.rotation.T + oMb.translation
            p_base = (p_world - plan.base.translation) @ plan.base.rotation
            f_base = f_world @ plan.base.rotation
            W = patch_wrench(p_base, f_base, panda.tool_placement(q).translation)
            tau = static_torques(panda, q, W)
            room = panda.model.effortLimit - np.abs(g)
            assert np.all(np.abs(tau) <= np.abs(g) + 0.9 * room + 1e-9)


def test_force_limit_reaches_the_inner_problem_bounds(tmp_path):
    task = load_builtin("box_push")
    limit = np.linspace(3.0, 5.0, task.problem.n_steps)
    problem = dataclasses.replace(task.problem, robot_force_limit=limit)
    mpcc = InnerMPCC(problem, [np.zeros((0, 3))] * problem.n_steps)
    lo, hi = mpcc.bounds()
    idx = mpcc.layout.robot()
    assert np.allclose(hi[idx], limit[:, None, None]) and np.allclose(lo[idx], 0.0)
    with pytest.raises(ValueError, match="robot_force_limit must have shape"):
        dataclasses.replace(task.problem, robot_force_limit=np.ones(3))
    text = task.source.read_text().replace(
        "friction = 1.0\n\n[arm]", "friction = 1.0\nforce_limit = 4.0\n\n[arm]"
    )
    path = tmp_path / "limited.toml"
    path.write_text(
        text.replace(
            '"../objects/box.obj"', f'"{task.source.parent.parent / "objects" / "box.obj"}"'
        )
    )
    assert np.allclose(load_task(path).problem.robot_force_limit, 4.0)
    path.write_text(path.read_text().replace("force_limit = 4.0", "force_limit = [1.0, 2.0]"))
    with pytest.raises(TaskError, match=r"\[robot\] force_limit must have 11 entries"):
        load_task(path)


# =========================================================================== bad input
def test_base_inside_the_environment_is_an_error(panda, solved):
    task, result = solved["box_push"]
    with pytest.raises(ArmError, match="inside the environment"):
        map_to_robot(result, task, panda, base_from_xyz_yaw(0.0, 0.5, -0.3, 0.0))


def test_base_inside_a_mesh_environment_is_an_error(panda):
    """Coal reports a mesh-mesh contact without a depth: the base link standing at z = 0 on
    box_ledge's 3 cm step (x > 0.5) or buried in it must still be refused, and the same base
    on the lower floor accepted; the depth is checked against this file's own inside test."""
    task = load_builtin("box_ledge")
    scene = CollisionScene(panda, task.environment_parts, task.mesh)
    data, gd = panda.model.createData(), pin.GeometryData(panda.collision_model)
    pin.updateGeometryPlacements(panda.model, data, panda.collision_model, gd, panda.q_reference)
    i = panda.base_geometry[0]
    # On the step (3 cm in), on the lower floor, and wholly inside the solid (no triangle
    # crossed: Coal reports no contact at all there).
    for x, z, sunk in ((0.7, 0.0, True), (0.3, 0.0, False), (0.7, -0.2, True)):
        base = base_from_xyz_yaw(x, 0.15, z, 0.0)
        scene.set_base(base)
        depth, _ = scene.base_penetration()
        oMg = base * gd.oMg[i]
        vertices = np.asarray(panda.collision_model.geometryObjects[i].geometry.vertices())
        expected = _depth_inside(task.environment_parts[0], vertices @ oMg.rotation.T + oMg.translation)
        assert depth == pytest.approx(expected, abs=1e-6)
        assert (depth > MappingOptions().base_tolerance) == sunk, depth


def test_result_and_task_that_do_not_belong_together(panda, solved):
    task, result = solved["box_push"]
    other, _ = solved["box_pivot"]
    with pytest.raises(ArmError, match="robot contacts"):
        map_to_robot(result, other, panda, task.arm.base)
    short = dataclasses.replace(
        result,
        pose_array=result.pose_array[:5],
        robot_points=result.robot_points[:5],
        robot_forces=result.robot_forces[:5],
    )
    with pytest.raises(ArmError, match="5 steps but task 'box_push' has n_steps = 11"):
        map_to_robot(short, task, panda, task.arm.base)


def test_bad_arm_table_names_the_key(tmp_path):
    task = load_builtin("box_push")
    text = task.source.read_text().replace(
        '"../objects/box.obj"', f'"{task.source.parent.parent / "objects" / "box.obj"}"'
    )
    path = tmp_path / "bad.toml"
    path.write_text(
        text.replace("base = [0.55, 0.15, 0.0, 1.5707963267948966]", "base = [0.55, 0.15]")
    )
    with pytest.raises(TaskError, match=r"bad.toml: \[arm\] base must have 4 entries, got 2"):
        load_task(path)
    path.write_text(text.replace("point_contact = false", "point_contakt = false"))
    with pytest.raises(TaskError, match=r"\[arm\] unknown key 'point_contakt'"):
        load_task(path)


def test_cli_robot_subcommand(solved, tmp_path, capsys):
    _, result = solved["box_push"]
    stem = tmp_path / "box_push"
    result.save(stem)
    assert main(["robot", str(stem), "--task", "box_push"]) == 0
    out = capsys.readouterr().out
    assert "executable" in out and (tmp_path / "box_push_arm.json").is_file()
    assert ArmPlan.load(tmp_path / "box_push_arm").ok
    # Base in the object's path: not executable, exit 3, the table says why.
    assert (
        main(
            [
                "robot",
                str(stem),
                "--task",
                "box_push",
                "--base",
                "0.5,0.5,0,0",
                "--out",
                str(tmp_path / "x"),
            ]
        )
        == 3
    )
    assert "NOT executable" in capsys.readouterr().out
    # Bad input: exit 2 with a message naming the problem.
    assert main(["robot", str(stem), "--task", "box_push", "--robot", "pandaa"]) == 2
    assert "unknown robot 'pandaa'" in capsys.readouterr().err
    assert main(["robot", str(stem), "--task", "box_pivot"]) == 2
    assert "do not belong together" in capsys.readouterr().err
    assert main(["robot", str(stem), "--task", "box_push", "--base", "0,0,-0.3,0"]) == 2
    assert "inside the environment" in capsys.readouterr().err
    assert main(["robot", str(stem), "--task", "box_push", "--base", "1,2"]) == 2
    assert "--base must be x,y,z,yaw" in capsys.readouterr().err


def test_cli_solve_with_robot(tmp_path, capsys):
    assert main(["-q", "solve", "box_push", "--robot", "panda", "--out", str(tmp_path)]) == 0
    assert ArmPlan.load(tmp_path / "box_push_arm").ok


def test_point_contact_mapping_matches_position_and_approach(panda, solved):
    task, result = solved["box_push"]
    plan = map_to_robot(result, task, panda, options=MappingOptions(point_contact=True))
    assert plan.point_contact and all(s.reached for s in plan.steps)
    for q, row in zip(plan.q, plan.targets):
        target = pin.XYZQUATToSE3(row)
        tool = plan.base * panda.tool_placement(q)
        assert np.linalg.norm(tool.translation - target.translation) < 1e-4
        assert tool.rotation[:, 2] @ target.rotation[:, 2] > math.cos(1e-3)


def test_cli_replan_flag_when_the_torques_already_fit(solved, tmp_path, capsys):
    _, result = solved["box_push"]
    stem = tmp_path / "box_push"
    result.save(stem)
    assert main(["robot", str(stem), "--task", "box_push", "--replan"]) == 0
    assert "torques fit without re-planning" in capsys.readouterr().out


def test_the_independent_check_rejects_a_bad_plan(panda, solved):
    """The end-to-end checker is not vacuous: a base in the object's path fails it."""
    task, result = solved["box_push"]
    plan = map_to_robot(result, task, panda, base_from_xyz_yaw(0.5, 0.5, 0.0, 0.0))
    assert not plan.ok
    with pytest.raises(AssertionError):
        _check_plan_independently(plan, task, result, panda)
    # A plan whose torques were tampered with fails the torque recomputation.
    good = map_to_robot(result, task, panda)
    good.tau = good.tau + 1e-6
    with pytest.raises(AssertionError):
        _check_plan_independently(good, task, result, panda)


def test_every_builtin_arm_table_maps_onto_the_panda(panda):
    """Every built-in task that carries [arm] data is executable by the Panda at that base:
    reached, within joint, velocity and torque limits, no collision."""
    from stocs_pin.stocs import solve_task
    from stocs_pin.tasks import builtin_tasks

    with_arm = [n for n in builtin_tasks() if load_builtin(n).arm is not None]
    assert {"box_push", "box_pivot", "box_board", "box_shelf", "box_wall_pivot", "box_ledge", "box_slope",
            "box_bowl"} <= set(with_arm)
    for name in ("box_board", "box_shelf"):  # mesh tasks (the others, box_wall_pivot too, are tested above)
        task = load_builtin(name)
        result = solve_task(task)
        assert result.success, (name, result.message)
        plan = map_to_robot(result, task, panda, task.arm.base)
        assert plan.ok, (name, plan.message)
        # Independently: forward kinematics of the returned joints puts the tool where the
        # patch is, at every step.
        for q, target in zip(plan.q, plan.targets):
            oMtool = plan.base * panda.tool_placement(q)
            err = pin.log6(oMtool.actInv(pin.XYZQUATToSE3(target))).vector
            assert np.abs(err).max() < 1e-4, (name, err)
