"""Grid SDFs baked from meshes: accuracy against exact primitives, sign, interpolant
gradient, Lipschitz bound, extrapolation, open/inside-out meshes, transforms, disk cache."""

from __future__ import annotations

import os
import warnings

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry import grid as grid_module
from stocs_pin.geometry import shapes
from stocs_pin.geometry.grid import GridSDF, point_triangle_distance_squared
from stocs_pin.geometry.mesh import TriangleMesh, save_obj
from stocs_pin.geometry.sdf import Box, Sphere

H = 0.005  # grid resolution of these tests, metres
RADIUS = 0.05
BOX_HALF = np.array([0.05, 0.03, 0.02])


def _mesh_error(mesh: TriangleMesh, radius: float) -> float:
    """Largest distance between an inscribed icosphere and its sphere (the face sagitta)."""
    tri = mesh.triangles
    normal = mesh.face_normals
    return float(radius - np.abs(np.einsum("ij,ij->i", normal, tri[:, 0])).min())


@pytest.fixture(scope="module")
def sphere_mesh():
    return shapes.icosphere(RADIUS, 4)


@pytest.fixture(scope="module")
def sphere_grid(sphere_mesh):
    return GridSDF.from_mesh(sphere_mesh, H, use_cache=False)


@pytest.fixture(scope="module")
def box_grid():
    return GridSDF.from_mesh(shapes.box(2 * BOX_HALF), H, use_cache=False)


@pytest.fixture
def rng():
    return np.random.default_rng(11)


# ------------------------------------------------------------------ accuracy
def test_point_triangle_distance_against_sampling(rng):
    a, b, c = rng.normal(size=(3, 200, 3))
    p = 2 * rng.normal(size=(200, 3))
    d2 = point_triangle_distance_squared(p, a, b, c)
    # Dense barycentric sampling of each triangle gives an upper bound that converges.
    w = rng.dirichlet(np.ones(3), size=20000)
    pts = (
        w[None, :, 0, None] * a[:, None]
        + w[None, :, 1, None] * b[:, None]
        + w[None, :, 2, None] * c[:, None]
    )
    sampled = np.min(np.sum((pts - p[:, None]) ** 2, axis=2), axis=1)
    assert np.all(d2 <= sampled + 1e-12)
    assert np.all(np.sqrt(sampled) - np.sqrt(d2) < 0.05)
    # Degenerate (zero-area) triangles fall back to their edges.
    deg = point_triangle_distance_squared([[0, 1, 0]], [[0, 0, 0]], [[1, 0, 0]], [[2, 0, 0]])
    np.testing.assert_allclose(deg, [1.0])


def test_sphere_grid_matches_the_exact_sphere(sphere_mesh, sphere_grid, rng):
    """Node values: exact distance to the mesh within the band, so within the mesh error
    ``e_mesh`` of the true sphere; beyond the band within e_mesh + 0.05 h. Interpolated
    values: within e_mesh + 0.5 h everywhere and e_mesh + 0.15 h off the centre (the
    medial point, where the SDF has a kink)."""
    e_mesh = _mesh_error(sphere_mesh, RADIUS)
    exact = Sphere([0, 0, 0], RADIUS)
    nodes = sphere_grid.node_positions()
    values = sphere_grid.values.reshape(-1)
    err = np.abs(values - exact.distance(nodes))
    band = np.abs(values) <= sphere_grid.info.band
    assert err[band].max() <= e_mesh + 1e-12
    assert err.max() <= e_mesh + 0.05 * H
    # Sign: every node farther than the mesh error from the sphere has the right sign.
    clear = np.abs(exact.distance(nodes)) > e_mesh
    np.testing.assert_array_equal(np.sign(values[clear]), np.sign(exact.distance(nodes[clear])))
    p = rng.uniform(sphere_grid.origin, sphere_grid.upper, (20000, 3))
    err_p = np.abs(sphere_grid.distance(p) - exact.distance(p))
    assert err_p.max() <= e_mesh + 0.5 * H
    assert err_p[np.linalg.norm(p, axis=1) > 2 * H].max() <= e_mesh + 0.15 * H


def test_box_grid_matches_the_exact_box(box_grid, rng):
    """The box mesh is exact, so node values equal the Box SDF to rounding; interpolated
    values are within 0.5 h (kinks at the medial planes inside and the edges outside)."""
    exact = Box(pin.SE3.Identity(), BOX_HALF)
    nodes = box_grid.node_positions()
    np.testing.assert_allclose(box_grid.values.reshape(-1), exact.distance(nodes), atol=1e-12)
    p = rng.uniform(box_grid.origin, box_grid.upper, (20000, 3))
    assert np.abs(box_grid.distance(p) - exact.distance(p)).max() <= 0.5 * H
    assert box_grid.info.watertight and box_grid.info.capped_holes == 0


def test_grid_covers_mesh_with_margin(sphere_grid):
    assert np.all(sphere_grid.origin <= -RADIUS - 4 * H + 1e-12)
    assert np.all(sphere_grid.upper >= RADIUS + 4 * H - 1e-12)
    assert np.all(sphere_grid.values.take(0, axis=0) > 0)  # boundary is outside


# ------------------------------------------------------------------ interpolant
def test_interpolant_gradient_matches_central_differences(box_grid, rng):
    """Inside cells (local coordinates in [0.1, 0.9]) the trilinear interpolant is smooth."""
    n = np.array(box_grid.shape) - 1
    cell = rng.integers(0, n, size=(2000, 3))
    local = rng.uniform(0.1, 0.9, size=(2000, 3))
    p = box_grid.origin + H * (cell + local)
    phi, grad = box_grid.evaluate(p)
    np.testing.assert_array_equal(phi, box_grid.distance(p))
    eps = 1e-4 * H
    fd = np.empty_like(p)
    for a in range(3):
        step = np.zeros(3)
        step[a] = eps
        fd[:, a] = (box_grid.distance(p + step) - box_grid.distance(p - step)) / (2 * eps)
    np.testing.assert_allclose(grad, fd, atol=1e-8)


def test_interpolant_reproduces_node_values(sphere_grid):
    nodes = sphere_grid.node_positions()
    np.testing.assert_allclose(
        sphere_grid.distance(nodes), sphere_grid.values.reshape(-1), atol=1e-15
    )


def test_lipschitz_bound_holds_inside_and_outside(sphere_grid, box_grid, rng):
    for g in (sphere_grid, box_grid):
        L = g.lipschitz
        assert 1.0 <= L < 2.0
        p = rng.uniform(g.origin - 0.05, g.upper + 0.05, (20000, 3))
        q = p + rng.normal(scale=0.01, size=p.shape)
        diff = np.abs(g.distance(p) - g.distance(q))
        assert np.all(diff <= L * np.linalg.norm(p - q, axis=1) + 1e-12)
        grad = g.evaluate(p)[1]
        assert np.linalg.norm(grad, axis=1).max() <= L + 1e-9


def test_extrapolation_outside_the_grid(box_grid):
    g = box_grid
    # Continuous across the grid boundary.
    inside = np.array([[g.upper[0] - 1e-9, 0.0, 0.0]])
    outside = np.array([[g.upper[0] + 1e-9, 0.0, 0.0]])
    assert abs(g.distance(inside)[0] - g.distance(outside)[0]) < 1e-8
    # Far away: positive, between the distance to the grid box and the exact distance
    # plus the phi at the clamped point.
    far = np.array([[1.0, 0.2, -0.3], [0.0, 0.0, 0.5]])
    phi, grad = g.evaluate(far)
    exact = Box(pin.SE3.Identity(), BOX_HALF).distance(far)
    to_box = np.linalg.norm(far - np.clip(far, g.origin, g.upper), axis=1)
    assert np.all(phi >= to_box) and np.all(phi <= exact + 1e-9)
    assert np.all(np.linalg.norm(grad, axis=1) <= g.lipschitz + 1e-12)


# ------------------------------------------------------------------ meshes
def test_open_mesh_warns_and_is_capped():
    closed = shapes.box(2 * BOX_HALF)
    # Remove the two faces with the largest z: the top of the box is missing.
    top = np.argsort(-closed.triangles[:, :, 2].mean(axis=1))[:2]
    keep = np.setdiff1d(np.arange(closed.n_faces), top)
    open_box = TriangleMesh(closed.vertices, closed.faces[keep], source="open_box_for_test")
    with pytest.warns(UserWarning, match="open_box_for_test.*not watertight"):
        g = GridSDF.from_mesh(open_box, H, use_cache=False)
    assert not g.info.watertight and g.info.capped_holes == 1
    # The fan cap of a planar quad hole is the missing face: the SDF is the closed box's.
    exact = Box(pin.SE3.Identity(), BOX_HALF)
    np.testing.assert_allclose(g.values.reshape(-1), exact.distance(g.node_positions()), atol=1e-12)


def test_open_mesh_from_file_warning_names_the_file(tmp_path):
    closed = shapes.box(2 * BOX_HALF)
    path = tmp_path / "open_shelf.obj"
    save_obj(TriangleMesh(closed.vertices, closed.faces[:-1]), path)
    with pytest.warns(UserWarning, match="open_shelf.obj"):
        GridSDF.from_mesh(str(path), H, use_cache=False)


def test_inside_out_mesh_is_flipped_with_a_warning(box_grid):
    closed = shapes.box(2 * BOX_HALF)
    inverted = TriangleMesh(closed.vertices, closed.faces[:, ::-1], source="inverted_box")
    with pytest.warns(UserWarning, match="inverted_box.*inside-out"):
        g = GridSDF.from_mesh(inverted, H, use_cache=False)
    np.testing.assert_array_equal(g.values, box_grid.values)


def test_transforms_scale_translation_and_se3():
    unit = shapes.box((1.0, 1.0, 1.0))
    scaled = GridSDF.from_mesh(unit, H, (2 * BOX_HALF, [0.1, 0.2, 0.3]), use_cache=False)
    exact = Box(pin.SE3(np.eye(3), np.array([0.1, 0.2, 0.3])), BOX_HALF)
    np.testing.assert_allclose(
        scaled.values.reshape(-1), exact.distance(scaled.node_positions()), atol=1e-12
    )
    placement = pin.SE3(pin.exp3(np.array([0.2, -0.4, 0.3])), np.array([0.0, 0.1, -0.2]))
    rotated = GridSDF.from_mesh(shapes.box(2 * BOX_HALF), H, placement, use_cache=False)
    exact = Box(placement, BOX_HALF)
    nodes = rotated.node_positions()
    band = np.abs(rotated.values.reshape(-1)) <= rotated.info.band
    np.testing.assert_allclose(
        rotated.values.reshape(-1)[band], exact.distance(nodes[band]), atol=1e-12
    )


def test_bounds_clip_the_grid():
    g = GridSDF.from_mesh(
        shapes.box(2 * BOX_HALF), H, bounds=[[-1, -1, -0.01], [1, 1, 1]], use_cache=False
    )
    assert g.origin[2] >= -0.01 - 1e-12
    assert g.origin[0] < -BOX_HALF[0]


def test_save_and_load_roundtrip(box_grid, tmp_path):
    path = tmp_path / "grid.npz"
    box_grid.save(path)
    back = GridSDF.load(path)
    np.testing.assert_array_equal(back.values, box_grid.values)
    np.testing.assert_array_equal(back.origin, box_grid.origin)
    assert back.resolution == box_grid.resolution and back.lipschitz == box_grid.lipschitz


# ------------------------------------------------------------------ cache
def test_cache_hit_is_bit_identical_and_does_not_rebake(tmp_path, monkeypatch):
    mesh = shapes.icosphere(RADIUS, 2)
    first = GridSDF.from_mesh(mesh, H, cache_dir=tmp_path)
    assert not first.info.from_cache
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"  # no temporary file left behind
    with np.load(files[0], allow_pickle=False) as data:  # loads without pickle
        assert all(data[k].dtype != object for k in data.files)

    def no_bake(*args, **kwargs):
        raise AssertionError("re-baked despite a cache hit")

    monkeypatch.setattr(grid_module, "_bake", no_bake)
    second = GridSDF.from_mesh(mesh, H, cache_dir=tmp_path)
    assert second.info.from_cache
    assert second.values.tobytes() == first.values.tobytes()
    assert np.array_equal(second.origin, first.origin) and second.lipschitz == first.lipschitz
    p = np.random.default_rng(0).uniform(-0.1, 0.1, (1000, 3))
    assert np.array_equal(second.evaluate(p)[0], first.evaluate(p)[0])
    # Another resolution, transform or mesh is another key: it must bake.
    with pytest.raises(AssertionError, match="re-baked"):
        GridSDF.from_mesh(mesh, 2 * H, cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="re-baked"):
        GridSDF.from_mesh(mesh, H, (1.0, [0.0, 0.0, 1e-3]), cache_dir=tmp_path)


def test_cache_dir_from_environment_and_corrupt_file(tmp_path, monkeypatch):
    monkeypatch.setenv("STOCS_PIN_CACHE", str(tmp_path / "env_cache"))
    assert grid_module.default_cache_dir() == tmp_path / "env_cache"
    mesh = shapes.icosphere(RADIUS, 1)
    g = GridSDF.from_mesh(mesh, 2 * H)
    (path,) = (tmp_path / "env_cache").iterdir()
    assert g.info.cache_path == str(path)
    path.write_bytes(b"not an npz file")
    with pytest.warns(UserWarning, match="unreadable cache file"):
        again = GridSDF.from_mesh(mesh, 2 * H)
    assert not again.info.from_cache
    np.testing.assert_array_equal(again.values, g.values)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert GridSDF.from_mesh(mesh, 2 * H).info.from_cache  # rewritten, valid again
    assert os.listdir(tmp_path / "env_cache") == [path.name]


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": np.nan}, "resolution"),
        ({"transform": "big"}, "transform"),
        ({"transform": (0.0, [0, 0, 0])}, "scale"),
        ({"bounds": [[0, 0, 0], [0, 1, 1]]}, "bounds"),
        ({"bounds": [[1, 1, 1], [2, 2, 2]]}, "do not overlap"),
        ({"max_nodes": 100}, "max_nodes"),
        ({"band_cells": 0.5}, "band_cells"),
        ({"sweeps": -1}, "sweeps"),
    ],
)
def test_from_mesh_bad_input(kwargs, match):
    args = {"resolution": H, "use_cache": False}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        GridSDF.from_mesh(shapes.box(2 * BOX_HALF), **args)


def test_from_mesh_rejects_non_meshes_and_missing_files(tmp_path):
    with pytest.raises(ValueError, match="TriangleMesh or a mesh file path"):
        GridSDF.from_mesh(np.zeros((3, 3)), H)
    with pytest.raises(ValueError, match="missing.obj"):
        GridSDF.from_mesh(str(tmp_path / "missing.obj"), H)


def test_grid_constructor_bad_input():
    with pytest.raises(ValueError, match="3-D array"):
        GridSDF(np.zeros((2, 2)), [0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="NaN"):
        GridSDF(np.full((2, 2, 2), np.nan), [0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="resolution"):
        GridSDF(np.zeros((2, 2, 2)), [0, 0, 0], -1.0)
    with pytest.raises(ValueError, match="origin"):
        GridSDF(np.zeros((2, 2, 2)), [0, 0], 0.1)
