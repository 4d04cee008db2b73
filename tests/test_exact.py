"""Exact point-to-mesh distances (geometry.exact) against Coal's own call and closed forms."""

import coal
import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.exact import MeshDistance, pseudo_normals
from stocs_pin.geometry.grid import GridSDF
from stocs_pin.geometry.sdf import Box, HalfSpace, Union


def _wall_reference(p):
    """Exact signed distance of the wall scene's solid (floor z <= 0 plus the wall
    y in [0.6, 0.65], z <= 0.15) for points outside it or inside the floor away from the wall."""
    floor = HalfSpace((0, 0, 1), 0.0)
    wall = Box(pin.SE3(np.eye(3), np.array([0.5, 0.625, -0.05])), [0.5, 0.025, 0.2])
    return Union([floor, wall]).distance(p)


@pytest.fixture(scope="module")
def wall():
    mesh = shapes.wall(0.6, 0.05, 0.15)
    grid = GridSDF.from_mesh(mesh, 0.005).attach_mesh(mesh.vertices, mesh.faces)
    return mesh, grid


def test_distances_equal_coal_own_call():
    rng = np.random.default_rng(0)
    mesh = shapes.corner()
    md = MeshDistance(mesh.vertices, mesh.faces)
    p = rng.uniform([0.5, 0.5, -0.05], [0.8, 0.7, 0.2], (300, 3))
    d, q, _, _ = md.nearest(p)
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(mesh.faces), len(mesh.vertices))
    bvh.addVertices(mesh.vertices)
    bvh.addTriangles(mesh.faces)
    bvh.endModel()
    ref = np.array([coal.distance(bvh, coal.Transform3s(), coal.Sphere(0.0),
                                  coal.Transform3s(np.eye(3), x), coal.DistanceRequest(),
                                  coal.DistanceResult()) for x in p])
    np.testing.assert_allclose(d, np.abs(ref), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p - q, axis=1), d, atol=1e-12)


def test_exact_where_the_grid_underestimates_a_concave_edge(wall):
    _, grid = wall
    rng = np.random.default_rng(1)
    # Outside the solid, within 1 cm of the concave edge (y = 0.6, z = 0).
    p = np.column_stack([rng.uniform(0.2, 0.8, 3000), rng.uniform(0.59, 0.6, 3000), rng.uniform(0.0, 0.01, 3000)])
    ref = _wall_reference(p)
    phi, grad = grid.evaluate_exact(p)
    np.testing.assert_allclose(phi, ref, atol=1e-12)
    # The interpolated grid lies below the kink (what the exact query is for), by up to
    # about a quarter cell.
    below = ref - grid.distance(p)
    assert below.max() > 0.2 * 0.005
    # Gradients: unit, and the face normal away from the edge's Voronoi region.
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-9)
    on_floor = (p[:, 1] < 0.6 - p[:, 2] - 1e-6)
    np.testing.assert_allclose(grad[on_floor], [[0, 0, 1]] * on_floor.sum(), atol=1e-9)


def test_exact_deepest_per_pose_is_exact_deepest_at_each_pose():
    """The grouped call gives, pose by pose, exactly what exact_deepest gives: a pose the
    grid puts inside but that only touches, one that penetrates, one clear of everything,
    and one with a NaN point."""
    from stocs_pin.geometry.sdf import exact_deepest, exact_deepest_per_pose

    mesh = shapes.corner(0.7, 0.6)
    grid = GridSDF.from_mesh(mesh, 0.008, use_cache=False).attach_mesh(mesh.vertices, mesh.faces)
    g = np.linspace(-0.025, 0.025, 11)
    cube = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    cube = cube[np.abs(cube).max(axis=1) >= 0.025 - 1e-12]
    at_goal = cube + [0.675, 0.575, 0.025]
    with_nan = at_goal.copy()
    with_nan[3] = np.nan
    poses = np.stack([at_goal, at_goal + [0.0, 0.002, 0.0], at_goal + [-0.01, -0.01, 0.01], with_nan])
    with np.errstate(invalid="ignore"):  # the grid's cell index of a NaN point
        grouped = exact_deepest_per_pose(grid, poses)
        one_by_one = [exact_deepest(grid, w)[0] for w in poses]
    np.testing.assert_array_equal(grouped, one_by_one)  # NaN at the same place
    assert np.isnan(grouped[3]) and grouped[1] == pytest.approx(-0.002, abs=1e-9)
    with np.errstate(invalid="ignore"):
        phi = grid.distance(poses.reshape(-1, 3)).reshape(len(poses), -1)
        np.testing.assert_array_equal(exact_deepest_per_pose(grid, poses, phi), grouped)
    with pytest.raises(ValueError, match="phi must have shape"):
        exact_deepest_per_pose(grid, poses, phi.T)
    assert exact_deepest_per_pose(grid, np.zeros((2, 0, 3))).tolist() == [np.inf, np.inf]


def test_exact_deepest_judges_what_the_grid_puts_inside_with_exact_distances():
    """The cube of box_corner at its goal, both side faces on the walls, over an 8 mm grid:
    the grid puts its corner points 2.6 mm into the environment, the exact distances 0;
    moved 2 mm into the y-wall it penetrates 2 mm either way; NaN propagates."""
    from stocs_pin.geometry.sdf import exact_deepest

    mesh = shapes.corner(0.7, 0.6)
    grid = GridSDF.from_mesh(mesh, 0.008, use_cache=False).attach_mesh(mesh.vertices, mesh.faces)
    g = np.linspace(-0.025, 0.025, 11)
    cube = np.array(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1).T
    cube = cube[np.abs(cube).max(axis=1) >= 0.025 - 1e-12]  # its surface
    at_goal = cube + [0.675, 0.575, 0.025]
    assert grid.distance(at_goal).min() < -1e-3  # what the loop stalled on
    phi, i = exact_deepest(grid, at_goal)
    assert abs(phi) < 1e-12 and grid.distance(at_goal)[i] < 0
    into_wall = at_goal + [0.0, 0.002, 0.0]
    phi, i = exact_deepest(grid, into_wall)
    assert phi == pytest.approx(-0.002, abs=1e-9) and into_wall[i, 1] == pytest.approx(0.602)
    assert exact_deepest(grid, at_goal + [-0.01, -0.01, 0.01])[0] > 0  # clear: the grid's own minimum
    # A point truly 1.5 mm into the floor, ranked below the 64 edge points the grid puts
    # deeper (2.9 mm, exactly 0): the search goes on past them and finds it.
    g21 = np.linspace(-0.025, 0.025, 21)
    dense = np.array(np.meshgrid(g21, g21, g21, indexing="ij")).reshape(3, -1).T
    dense = dense[np.abs(dense).max(axis=1) >= 0.025 - 1e-12] + [0.675, 0.575, 0.025]
    with_floor_point = np.vstack([dense, [[0.3, 0.3, -0.0015]]])
    grid_phi = grid.distance(with_floor_point)
    assert (grid_phi < grid_phi[-1]).sum() > 64
    assert exact_deepest(grid, with_floor_point) == (pytest.approx(-0.0015, abs=1e-12), len(dense))
    with_nan = at_goal.copy()
    with_nan[3] = np.nan
    with np.errstate(invalid="ignore"):  # the grid's cell index of a NaN point
        assert np.isnan(exact_deepest(grid, with_nan)[0])
    # Given distances: the same answer; one per point, or a clear error.
    assert exact_deepest(grid, into_wall, grid.distance(into_wall)) == exact_deepest(grid, into_wall)
    assert exact_deepest(grid, np.zeros((0, 3))) == (np.inf, -1)
    for bad in (grid.distance(into_wall)[:-1], grid.distance(into_wall)[:, None]):
        with pytest.raises(ValueError, match="phi must have shape"):
            exact_deepest(grid, into_wall, bad)
    # The loop's whole-cloud test over a batch of poses: the pruned walk and brute force
    # give the per-pose exact minima of exact_deepest.
    from stocs_pin.oracle import ClosestPoints

    closest = ClosestPoints(cube, grid)
    shifts = np.array([[0.675, 0.575, 0.025], [0.675, 0.577, 0.025], [0.5, 0.3, 0.025], [0.6, 0.3, 0.1]])
    R = np.repeat(np.eye(3)[None], len(shifts), axis=0)
    assert closest.deepest_penetration(R, shifts) > 2e-3  # the grid alone
    assert closest.deepest_penetration(R, shifts, exact=True) == pytest.approx(0.002, abs=1e-9)
    assert closest.deepest_penetration(R[[0, 2, 3]], shifts[[0, 2, 3]], exact=True) < 1e-12
    closest._query = None  # the brute-force path
    assert closest.deepest_penetration(R, shifts, exact=True) == pytest.approx(0.002, abs=1e-9)


def test_sign_inside_near_edges_and_on_the_surface(wall):
    _, grid = wall
    rng = np.random.default_rng(2)
    # Just inside the floor, under the concave edge, inside the wall near its convex top edge.
    p = np.concatenate([
        np.column_stack([rng.uniform(0.2, 0.8, 500), rng.uniform(0.5, 0.7, 500), rng.uniform(-4e-3, -1e-6, 500)]),
        np.column_stack([rng.uniform(0.2, 0.8, 500), rng.uniform(0.6, 0.65, 500), rng.uniform(0.146, 0.15 - 1e-6, 500)]),
    ])
    phi, _ = grid.evaluate_exact(p)
    assert np.all(phi < 0)
    on = np.column_stack([rng.uniform(0.2, 0.8, 100), rng.uniform(0.2, 0.55, 100), np.zeros(100)])
    phi, grad = grid.evaluate_exact(on)
    np.testing.assert_allclose(phi, 0.0, atol=1e-15)
    np.testing.assert_allclose(grad, [[0, 0, 1]] * 100, atol=1e-12)


def test_pseudo_normals_of_a_cube():
    mesh = shapes.box((1.0, 1.0, 1.0))
    face, edge, vertex, across, convex = pseudo_normals(mesh.vertices, mesh.faces)
    assert convex[np.abs(np.einsum("fj,fej->fe", face, across)) < 0.5].all()  # the cube's 90 deg edges
    assert not convex[np.einsum("fj,fej->fe", face, across) > 0.99].any()  # diagonals of its faces are flat
    # Every vertex normal of a cube points along its corner diagonal.
    np.testing.assert_allclose(vertex, mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(edge, axis=2), 1.0)
    assert np.all(np.einsum("fj,fej->fe", face, edge) > 0.7)  # each edge normal leans to its face


def test_without_a_mesh_evaluate_exact_is_the_interpolation():
    mesh = shapes.plane_slab(1.0, 0.25)
    grid = GridSDF.from_mesh(mesh, 0.01, use_cache=False)
    p = np.random.default_rng(3).uniform([0.1, 0.1, -0.05], [0.9, 0.9, 0.05], (100, 3))
    a, b = grid.evaluate(p), grid.evaluate_exact(p)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_contact_normals_at_edges_do_not_swing():
    """A point touching a convex edge of a box, moved by micrometres: the exact direction
    p - q swings through the whole normal cone, the contact normal must not."""
    mesh = shapes.box((0.2, 0.2, 0.2))
    grid = GridSDF.from_mesh(mesh, 0.01, use_cache=False).attach_mesh(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(4)
    edge = np.array([0.05, 0.1, 0.1])  # on the +y/+z edge
    p = edge + rng.normal(0.0, 1e-6, (200, 3))
    phi, grad = grid.evaluate_exact(p)
    expected = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    # Rounded over 1 mm: micrometre moves turn the normal by ~1e-3 rad, not 45 deg.
    assert np.degrees(np.arccos(np.clip(grad @ expected, -1, 1))).max() < 0.5
    # Far from the surface the gradient is the exact direction again.
    far = edge + np.array([0.0, 0.02, 0.005])
    _, g = grid.evaluate_exact(far[None])
    np.testing.assert_allclose(g[0], [0.0, 0.02, 0.005] / np.linalg.norm([0.0, 0.02, 0.005]), atol=1e-12)


def test_contact_normals_are_interpolated_across_smooth_edges_only():
    """On a tessellated sphere (edges of ~0.035 rad, below SMOOTH_EDGE_ANGLE) the contact
    normal of a touching point follows the true surface normal much closer than its face's
    normal and does not jump across an edge; on a cube (90 deg creases) it is the face normal."""
    from stocs_pin.geometry.exact import SMOOTH_EDGE_ANGLE

    sphere = shapes.icosphere(0.05, subdivisions=5)
    dist = MeshDistance(sphere.vertices, sphere.faces)
    dihedral = np.arccos(np.clip(np.einsum("fj,fej->fe", dist.face_normals, dist.across_normals), -1, 1))
    assert dihedral.max() < SMOOTH_EDGE_ANGLE
    rng = np.random.default_rng(5)
    # Nearest points of random directions: on the faces, at random places within them.
    d, q, _, contact = dist.nearest(rng.normal(size=(400, 3)) * 0.05 / np.sqrt(3) * 1.2)
    true = q / np.linalg.norm(q, axis=1, keepdims=True)
    ang_contact = np.arccos(np.clip(np.einsum("ij,ij->i", contact, true), -1, 1))
    tri = np.array([_face_of(dist, p) for p in q[:50]])  # a few, for the face-normal baseline
    ang_face = np.arccos(np.clip(np.einsum("ij,ij->i", dist.face_normals[tri], true[:50]), -1, 1))
    assert ang_contact[:50].mean() < 0.3 * ang_face.mean()
    # Across an edge: the midpoint of one edge, approached from both faces (1 um apart).
    f0 = 0
    a, b = sphere.vertices[sphere.faces[f0, 0]], sphere.vertices[sphere.faces[f0, 1]]
    mid = 0.5 * (a + b)
    centroid = sphere.vertices[sphere.faces[f0]].mean(axis=0)
    inward = _unit_vec(centroid - mid)
    outside = mid / np.linalg.norm(mid) * 1e-5
    _, g1 = GridSDF.from_mesh(sphere, 0.01, use_cache=False).attach_mesh(
        sphere.vertices, sphere.faces).evaluate_exact(np.array([mid + 1e-6 * inward + outside, mid - 1e-6 * inward + outside]))
    assert np.arccos(np.clip(g1[0] @ g1[1], -1, 1)) < 1e-3
    # A cube's corner normals are its face normals: its faces keep their own normals.
    cube = shapes.box((0.2, 0.2, 0.2))
    cd = MeshDistance(cube.vertices, cube.faces)
    np.testing.assert_allclose(cd.corner_normals, np.repeat(cd.face_normals[:, None], 3, axis=1), atol=1e-12)


def _unit_vec(v):
    return v / np.linalg.norm(v)


def _face_of(dist, point):
    res = coal.DistanceResult()
    tf = coal.Transform3s()
    tf.setTranslation(np.asarray(point, dtype=np.float64))
    coal.distance(dist.bvh, coal.Transform3s(), coal.Sphere(0.0), tf, coal.DistanceRequest(), res)
    return res.b1


def test_smooth_corner_normals_do_not_depend_on_the_chunk():
    from stocs_pin.geometry.exact import corner_angles, smooth_corner_normals

    mesh = shapes.icosphere(0.05, 4)  # edges of ~0.07 rad: smooth below a 0.1 rad crease
    v, f = mesh.vertices, mesh.faces
    n, *_ = pseudo_normals(v, f)
    whole = smooth_corner_normals(v, f, n, corner_angles(v[f]), crease=0.1)
    small = smooth_corner_normals(v, f, n, corner_angles(v[f]), crease=0.1, chunk=50)
    np.testing.assert_allclose(small, whole, atol=1e-14)
    one = smooth_corner_normals(v, f, n, corner_angles(v[f]), crease=0.1, chunk=1)  # one corner a chunk
    np.testing.assert_allclose(one, whole, atol=1e-14)
    assert not np.allclose(whole, np.repeat(n[:, None], 3, axis=1))  # it smooths something


def test_face_normals_mode_gives_the_nearest_face_normal():
    """``evaluate_exact(..., face_normals=True)``: at a touching point the gradient is the
    normal of the face the point lies on (what the solver's final pass and verify use),
    while the default contact normal is interpolated across the sphere's smooth edges."""
    sphere = shapes.icosphere(0.05, subdivisions=5)
    grid = GridSDF.from_mesh(sphere, 0.01, use_cache=False).attach_mesh(sphere.vertices, sphere.faces)
    dist = grid.exact
    tri = sphere.vertices[sphere.faces[:40]]
    centroid = tri.mean(axis=1)
    outward = dist.face_normals[:40] * np.sign(np.einsum("ij,ij->i", dist.face_normals[:40], centroid))[:, None]
    # Points on 40 faces, off their centroids, 1 um outside.
    on_face = np.einsum("k,nkj->nj", np.array([0.6, 0.3, 0.1]), tri) + 1e-6 * outward
    phi, smooth = grid.evaluate_exact(on_face)
    phi_f, face = grid.evaluate_exact(on_face, face_normals=True)
    np.testing.assert_array_equal(phi_f, phi)  # the same exact distance
    np.testing.assert_allclose(face, outward, atol=1e-3)  # the face's normal (1 um into the blend)
    assert np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", smooth, face), -1, 1))).max() > 0.1


def test_contact_normals_do_not_jump_across_a_concave_smooth_edge():
    """Inside the bowl (concave edges of 0.017-0.02 rad, below SMOOTH_EDGE_ANGLE; concave
    edges are never rounded), a point touching the midpoint of an inner edge, moved 2 um
    across it, keeps its contact normal; the two faces' normals differ by the dihedral."""
    bowl = shapes.bowl()
    grid = GridSDF.from_mesh(bowl, 0.01, use_cache=False).attach_mesh(bowl.vertices, bowl.faces)
    dist = grid.exact
    n, across, convex = dist.face_normals, dist.across_normals, dist.convex_edges
    dihedral = np.arccos(np.clip(np.einsum("fj,fej->fe", n, across), -1, 1))
    f0, e0 = np.argwhere(~convex & (dihedral > 0.01) & (dihedral < 0.05))[0]
    a = bowl.vertices[bowl.faces[f0, e0]]
    b = bowl.vertices[bowl.faces[f0, (e0 + 1) % 3]]
    mid = 0.5 * (a + b)
    inward = _unit_vec(bowl.vertices[bowl.faces[f0]].mean(axis=0) - mid)
    _, outward = grid.evaluate_exact(mid[None])
    points = np.array([mid + 1e-6 * inward, mid - 1e-6 * inward]) + 1e-6 * outward
    _, g = grid.evaluate_exact(points)
    assert np.arccos(np.clip(g[0] @ g[1], -1, 1)) < 2e-3 < dihedral[f0, e0]


def test_face_normals_mode_gives_the_distance_gradient_beside_a_convex_edge():
    """With ``face_normals`` a point farther than FACE_BLEND from the surface gets the
    gradient of the exact distance, even where its nearest point lies on a convex edge and
    Coal names the top face (box_ledge with friction 0.6: 0.2 mm off the step's side face
    the pass had a gradient 76 deg off, and its line search stalled). The default contact
    normal there is the rounded edge's, by design; touching points keep the face's normal."""
    step = shapes.step(0.03, 0.5)
    grid = GridSDF.from_mesh(step, 0.005, use_cache=False).attach_mesh(step.vertices, step.faces)
    rng = np.random.default_rng(3)
    y = rng.uniform(0.2, 0.8, 20)
    # Beside the side face x = 0.5 at the top face's height, 0.05-0.5 mm off, and off the
    # edge diagonally: their nearest point is on the edge.
    off = rng.uniform(5e-5, 5e-4, 20)
    beside = np.column_stack([0.5 - off, y, np.full(20, 0.03)])
    diagonal = np.column_stack([0.5 - off / np.sqrt(2), y, 0.03 + off / np.sqrt(2)])
    h = 1e-9  # beside points sit at the kink z = 0.03, where a central difference errs by h / off

    def fd_gradient(points):
        return np.stack([(grid.evaluate_exact(points + h * e)[0] - grid.evaluate_exact(points - h * e)[0])
                         / (2 * h) for e in np.eye(3)], axis=1)

    for points in (beside, diagonal):
        _, grad = grid.evaluate_exact(points, face_normals=True)
        np.testing.assert_allclose(grad, fd_gradient(points), atol=1e-5)
    _, rounded = grid.evaluate_exact(beside)
    assert np.einsum("ij,ij->i", rounded, fd_gradient(beside)).min() < 0.99  # not the gradient
    # Touching the top face 0.1 mm from the edge: the face's normal in either mode.
    touching = np.column_stack([np.full(20, 0.5001), y, np.full(20, 0.03 + 1e-7)])
    _, face = grid.evaluate_exact(touching, face_normals=True)
    np.testing.assert_allclose(face, np.tile([0.0, 0.0, 1.0], (20, 1)), atol=1e-6)
