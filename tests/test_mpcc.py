"""Inner MPCC: index map, warm-start transfer, analytic Jacobians vs finite differences."""

import numpy as np
import pinocchio as pin
import pytest
from fd import central_jacobian, relative_error

from stocs_pin.geometry.sdf import HalfSpace, SignedDistanceField, as_points
from stocs_pin.mpcc import InnerMPCC, pyramid_edges
from stocs_pin.problem import Bounds, RigidObject, RobotContact, TrajectoryProblem


class Ball(SignedDistanceField):
    """Exact SDF of a solid ball: a curved environment with varying normals."""

    def __init__(self, center, radius):
        self.center, self.radius = np.asarray(center, float), float(radius)

    def evaluate(self, points):
        d = as_points(points) - self.center
        r = np.linalg.norm(d, axis=1)
        return r - self.radius, d / r[:, None]


def random_problem(env, rng, sliding=True, quasi_dynamic=True, n_steps=4):
    body = RigidObject(0.1, [0.01, 0.02, 0.025], np.diag([1e-4, 2e-4, 1.5e-4]) + 1e-5, 0.05)
    robot = RobotContact(rng.normal(size=(3, 3)) * 0.03, rng.normal(size=(3, 3)), 0.8)
    big = Bounds(position=np.array([[-5.0] * 3, [5.0] * 3]))
    return TrajectoryProblem(
        env, body, robot, pin.SE3.Random(), pin.SE3.Random(), n_steps=n_steps,
        sliding=sliding, quasi_dynamic=quasi_dynamic, bounds=big,
    )


def random_iterate(mpcc, rng):
    """A random iterate and a workspace with the frames refreshed there."""
    ws = mpcc.new_workspace()
    it = mpcc.initial_iterate(ws)
    it.positions += rng.normal(size=it.positions.shape) * 0.1
    it.rotations = np.array([R @ pin.exp3(rng.normal(size=3)) for R in it.rotations])
    it.values = np.abs(rng.normal(size=it.values.shape))
    it.values[mpcc.layout.pose_mask()] = 0.0
    mpcc.refresh_frames(ws, it)
    return it, ws


def assert_jacobians_match_central_differences(mpcc, it, ws, frame_derivatives, eps=1e-3):
    """Every equality and inequality row of ``mpcc.linearize`` at ``it`` against central
    differences; with ``frame_derivatives`` the frames follow the perturbed points."""
    _, J_eq, _, J_in, _, _ = mpcc.linearize(ws, it, eps)

    def rows(step, which):
        moved = mpcc.retract(it, step, 1.0)
        frames = ws
        if frame_derivatives:
            frames = mpcc.new_workspace()
            frames.helper_axis = ws.helper_axis.copy()
            mpcc.refresh_frames(frames, moved)
        return mpcc.evaluate(frames, moved, eps)[which]

    n = mpcc.layout.size
    assert relative_error(J_eq.toarray(), central_jacobian(lambda d: rows(d, 0), n)) <= 1e-6
    assert relative_error(J_in.toarray(), central_jacobian(lambda d: rows(d, 1), n)) <= 1e-6


@pytest.mark.parametrize("env", [HalfSpace(), Ball([0.0, 0.0, -1.0], 1.0)], ids=["plane", "ball"])
@pytest.mark.parametrize("sliding", [True, False])
@pytest.mark.parametrize("quasi_dynamic", [True, False])
@pytest.mark.parametrize("frame_derivatives", [False, True], ids=["frozen-frames", "moving-frames"])
def test_jacobians_match_central_differences(env, sliding, quasi_dynamic, frame_derivatives):
    """Every equality and inequality row. Frozen frames: the frames are parameters of the
    linearisation; moving frames: they are re-evaluated at every perturbation."""
    rng = np.random.default_rng(7)
    pb = random_problem(env, rng, sliding, quasi_dynamic)
    mpcc = InnerMPCC(pb, [rng.normal(size=(n, 3)) * 0.05 for n in (2, 0, 3, 1)],
                     frame_derivatives=frame_derivatives)
    it, ws = random_iterate(mpcc, rng)
    assert_jacobians_match_central_differences(mpcc, it, ws, frame_derivatives)


def test_layout_is_a_partition_and_banded():
    rng = np.random.default_rng(0)
    pb = random_problem(HalfSpace(), rng)
    mpcc = InnerMPCC(pb, [np.zeros((n, 3)) for n in (1, 2, 0, 3)])
    L = mpcc.layout
    idx = np.concatenate([
        L.step(0).ravel(), L.step(3).ravel(), L.step(6).ravel(), L.step(9).ravel(),
        L.robot().ravel(), L.point(np.arange(L.point_size)).ravel(),
    ])
    assert np.array_equal(np.sort(idx), np.arange(L.size))
    # Each point's block lies inside its own time step's block.
    ends = np.append(L.step_base[1:], L.size)
    assert np.all(L.point_base >= L.step_base[L.point_step])
    assert np.all(L.point_base + L.point_size <= ends[L.point_step])


def test_transfer_keeps_values_and_loads_only_bare_steps():
    rng = np.random.default_rng(1)
    pb = random_problem(HalfSpace(), rng)
    old_pts = [rng.normal(size=(n, 3)) * 0.05 for n in (1, 0, 2, 1)]
    old = InnerMPCC(pb, old_pts)
    it, old_ws = random_iterate(old, rng)
    new_pts = [np.vstack([p, rng.normal(size=(k, 3)) * 0.05]) for p, k in zip(old_pts, (1, 2, 0, 1))]
    new = InnerMPCC(pb, new_pts)
    moved, ws = new.transfer(old, old_ws, it)
    Lo, Ln = old.layout, new.layout
    for t in range(4):
        no = Lo.points_per_step[t]
        sel_o = Lo.point_step == t
        sel_n = np.nonzero(Ln.point_step == t)[0]
        np.testing.assert_array_equal(
            moved.values[Ln.point(np.arange(Ln.point_size))[sel_n[:no]]],
            it.values[Lo.point(np.arange(Lo.point_size))[sel_o]],
        )
        fresh = sel_n[no:]
        lam_n = moved.values[Ln.point(Ln.LAM_N)[fresh]]
        if no:  # a step that already carries force: new points start unloaded
            assert np.all(lam_n == 0)
        elif len(fresh):  # a bare step: the new points share the weight
            np.testing.assert_allclose(lam_n.sum(), pb.weight, rtol=1e-12)
            np.testing.assert_allclose(lam_n, lam_n[0])
        assert np.all(moved.values[Ln.point(Ln.LAM_F)[fresh]] == 0)
        # slacks consistent: cone slack = mu lambda_n for unloaded friction
        np.testing.assert_allclose(moved.values[Ln.point(Ln.S_CONE)[fresh]], pb.friction * lam_n, atol=1e-12)
    np.testing.assert_array_equal(moved.values[Ln.robot()], it.values[Lo.robot()])
    with pytest.raises(ValueError, match="only grow"):
        old.transfer(new, ws, moved)


def test_pyramid_edges_are_unit_tangent_and_evenly_spaced():
    rng = np.random.default_rng(2)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = pyramid_edges(n, 6)
    np.testing.assert_allclose(np.linalg.norm(e, axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nkj,nj->nk", e, n), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("nj,nj->n", e[:, 0], e[:, 1]), np.cos(np.pi / 3), atol=1e-12)


def test_bad_input_is_reported():
    rng = np.random.default_rng(3)
    pb = random_problem(HalfSpace(), rng)
    with pytest.raises(ValueError, match="one entry per time step"):
        InnerMPCC(pb, [np.zeros((1, 3))] * 3)
    with pytest.raises(ValueError, match="finite"):
        InnerMPCC(pb, [np.full((1, 3), np.nan)] * 4)
    with pytest.raises(ValueError, match="friction"):
        TrajectoryProblem(HalfSpace(), pb.body, None, pb.start, pb.goal, friction=-0.1,
                          bounds=pb.bounds)
    with pytest.raises(ValueError, match="robot contact points"):
        RobotContact(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError, match="robot friction"):
        RobotContact(np.zeros((1, 3)), np.ones((1, 3)), friction=-1.0)
    with pytest.raises(ValueError, match="at least one point"):
        RobotContact(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="mass"):
        RigidObject(-1.0, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="positive definite"):
        RigidObject(1.0, np.zeros(3), -np.eye(3))
    with pytest.raises(ValueError, match="outside bounds.position"):
        TrajectoryProblem(HalfSpace(), pb.body, None, pin.SE3(np.eye(3), np.array([9.0, 0, 0])),
                          pb.goal, bounds=pb.bounds)


def test_pyramid_edges_do_not_jump_with_gradient_noise():
    """A baked grid's gradient on a flat face is (eps1, eps2, 1) with |eps| ~ 1e-14: the
    edges must not depend on which of eps1, eps2 is smaller (they turned by 90 deg)."""
    from stocs_pin.mpcc import helper_axes

    rng = np.random.default_rng(0)
    for axis in range(3):
        exact = np.zeros((200, 3))
        exact[:, axis] = rng.choice([-1.0, 1.0], 200)
        noisy = exact + rng.normal(0.0, 1e-14, exact.shape)
        noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
        np.testing.assert_allclose(pyramid_edges(noisy, 6), pyramid_edges(exact, 6), atol=1e-12)
        assert len(np.unique(helper_axes(noisy))) == 1


def test_held_helper_axis_turns_edges_continuously():
    """Turning a normal by 40 deg from +z towards +x and +y in small increments, the edges
    turn by about the same small angle at every step when each point keeps its helper."""
    from stocs_pin.mpcc import helper_axes

    angles = np.radians(np.linspace(0.0, 40.0, 401))
    directions = np.array([[1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)]])
    held = None
    previous = None
    for a in angles:
        n = np.column_stack([np.sin(a) * directions[:, 0], np.sin(a) * directions[:, 1],
                             np.full(3, np.cos(a))])
        held = helper_axes(n, held)
        edges = pyramid_edges(n, 6, held)
        if previous is not None:
            assert np.abs(edges - previous).max() < 5 * (angles[1] - angles[0])
        previous = edges


@pytest.mark.parametrize("frame_derivatives", [False, True], ids=["frozen-frames", "moving-frames"])
def test_jacobians_with_one_contact_per_environment_part(frame_derivatives):
    """The same object point in contact with two parts of a union (a plane and a ball),
    each contact with its own distance, normal and force: every row against central
    differences."""
    from stocs_pin.geometry.sdf import Union

    rng = np.random.default_rng(11)
    env = Union([HalfSpace(), Ball([0.0, 0.0, -1.0], 1.0)])
    pb = random_problem(env, rng)
    base = [rng.normal(size=(n, 3)) * 0.05 for n in (2, 0, 3, 1)]
    points = [np.vstack([p, p[:1]]) if len(p) else p for p in base]  # first point twice
    parts = [np.array([0] * len(p) + [1]) if len(p) else np.zeros(0, int) for p in base]
    parts = [q[: len(p)] for q, p in zip(parts, points)]
    mpcc = InnerMPCC(pb, points, frame_derivatives=frame_derivatives, parts=parts)
    it, ws = random_iterate(mpcc, rng)
    # Each contact's frame is its own part's: the duplicated point has two normals.
    world = mpcc.world_points(it)
    for j, part in enumerate(env.parts):
        rows = mpcc.part == j
        np.testing.assert_allclose(ws.normals[rows], part.evaluate(world[rows])[1], atol=1e-12)
    assert_jacobians_match_central_differences(mpcc, it, ws, frame_derivatives)


def test_exact_distance_gradient_linearises_the_distance_rows_on_a_faceted_mesh():
    """On a finely tessellated sphere, whose edges are all smooth (below
    SMOOTH_EDGE_ANGLE, so the contact normal is interpolated across the faces, Phong),
    ``distance_gradient="exact"`` linearises the distance rows with the gradient of the
    exact distance: they match central differences of the exact values, for index points
    touching (2 um) and hovering (0.3 mm) over random places inside faces. With the
    default contact normal, which the frames keep either way, the rows are off by the
    angle between it and the face's normal."""
    from stocs_pin.geometry import shapes
    from stocs_pin.geometry.exact import SMOOTH_EDGE_ANGLE
    from stocs_pin.geometry.grid import GridSDF

    sphere = shapes.icosphere(0.05, subdivisions=5)
    env = GridSDF.from_mesh(sphere, 0.01, use_cache=False).attach_mesh(sphere.vertices, sphere.faces)
    dist = env.exact
    dihedral = np.arccos(np.clip(np.einsum("fj,fej->fe", dist.face_normals, dist.across_normals), -1, 1))
    assert dihedral.max() < SMOOTH_EDGE_ANGLE
    rng = np.random.default_rng(3)
    pb = random_problem(env, rng)
    counts = (2, 0, 3, 1)
    n = sum(counts)
    # Index points just outside random places well inside random faces, in the object
    # frame of the identity pose (set below).
    faces = rng.choice(len(sphere.faces), n, replace=False)
    bary = rng.dirichlet([4.0, 4.0, 4.0], n)
    on_face = np.einsum("nk,nkj->nj", bary, sphere.vertices[sphere.faces[faces]])
    normal = dist.face_normals[faces]
    height = np.where(np.arange(n) % 2 == 0, 2e-6, 3e-4)
    points = np.split(on_face + height[:, None] * normal, np.cumsum(counts)[:-1])
    errors = {}
    for mode in ("exact", "contact"):
        mpcc = InnerMPCC(pb, points, distance_gradient=mode)
        it, ws = random_iterate(mpcc, rng)
        it.rotations[:] = np.eye(3)
        it.positions[:] = 0.0
        mpcc.refresh_frames(ws, it)
        np.testing.assert_allclose(mpcc.contact_distances(mpcc.world_points(it))[0], height, atol=1e-9)
        # The frames keep the contact normal, which is not the faces' normal (at most
        # points: only at a face's centroid would the two agree).
        turn = np.arccos(np.clip(np.einsum("ij,ij->i", ws.normals, normal), -1.0, 1.0))
        assert np.count_nonzero(turn > 2e-3) >= 4
        rows = mpcc.rows["distance_slack"].indices
        _, J_eq, _, _, _, _ = mpcc.linearize(ws, it, 1e-3)

        def distance_rows(step, mpcc=mpcc, ws=ws, it=it, rows=rows):
            return mpcc.evaluate(ws, mpcc.retract(it, step, 1.0), 1e-3)[0][rows]

        errors[mode] = relative_error(J_eq.toarray()[rows], central_jacobian(distance_rows, mpcc.layout.size, h=1e-7))
    assert errors["exact"] <= 1e-6
    assert errors["contact"] > 1e-3


def test_distance_gradient_is_validated():
    from stocs_pin.stocs import StocsOptions

    rng = np.random.default_rng(0)
    pb = random_problem(HalfSpace(), rng)
    with pytest.raises(ValueError, match="distance_gradient must be one of 'contact', 'exact', got 'face'"):
        InnerMPCC(pb, [np.zeros((0, 3))] * pb.n_steps, distance_gradient="face")
    with pytest.raises(ValueError, match="distance_gradient must be one of 'contact', 'exact', got 'smooth'"):
        StocsOptions(distance_gradient="smooth")
