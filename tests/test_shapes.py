"""Procedural shapes are closed solids of the right size; shipped models are up to date."""

from __future__ import annotations

import numpy as np
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.mass import mass_properties
from stocs_pin.geometry.mesh import load_mesh

GENERATORS = {
    "box": lambda: shapes.box((0.1, 0.2, 0.3)),
    "slanted_box": lambda: shapes.slanted_box((0.05, 0.05, 0.05), 15.0),
    "icosphere": lambda: shapes.icosphere(0.05, 3),
    "cylinder": lambda: shapes.cylinder(0.03, 0.1, 24),
    "bottle": lambda: shapes.bottle(0.035, 0.2, 32),
    "l_tool": lambda: shapes.l_tool(),
    "blob": lambda: shapes.blob(0.05, 4, seed=1),
    "open_basket": lambda: shapes.open_basket(),
    "plane_slab": lambda: shapes.plane_slab(),
    "step": lambda: shapes.step(0.03),
    "slope": lambda: shapes.slope(20.0),
    "bowl": lambda: shapes.bowl(0.1, resolution=21),
    "curve": lambda: shapes.curve(0.03, resolution=21),
    "scanned_table": lambda: shapes.scanned_table(resolution=21),
}


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_every_shape_is_a_closed_outward_solid(name):
    mesh = GENERATORS[name]()
    assert mesh.is_watertight(), name
    assert mesh.signed_volume > 0, name
    assert np.all(mesh.face_areas > 0), name
    props = mass_properties(mesh, mass=1.0)
    assert np.all(np.linalg.eigvalsh(props.inertia) > 0), name


def test_convex_shapes_have_outward_normals():
    for mesh in (
        shapes.box((1, 2, 3)),
        shapes.icosphere(1.0, 2),
        shapes.cylinder(),
        shapes.bottle(),
    ):
        centre = mass_properties(mesh, density=1.0).com
        centroids = mesh.triangles.mean(axis=1)
        assert np.all(np.einsum("ij,ij->i", mesh.face_normals, centroids - centre) > 0)


def test_sizes_and_volumes():
    ico = shapes.icosphere(0.05, 3)
    assert (ico.n_vertices, ico.n_faces) == (642, 1280)
    np.testing.assert_allclose(np.linalg.norm(ico.vertices, axis=1), 0.05)
    np.testing.assert_allclose(shapes.box((0.1, 0.2, 0.3)).extents, [0.1, 0.2, 0.3])
    tool = shapes.l_tool(0.15, 0.06, 0.02, 0.015)
    assert tool.signed_volume == pytest.approx((0.15 * 0.02 + 0.04 * 0.02) * 0.015, rel=1e-12)
    basket = shapes.open_basket((0.36, 0.24, 0.2), 0.005)
    cavity = 0.35 * 0.23 * 0.195
    assert basket.signed_volume == pytest.approx(0.36 * 0.24 * 0.2 - cavity, rel=1e-12)
    np.testing.assert_allclose(basket.bounds, [[-0.18, -0.12, 0], [0.18, 0.12, 0.2]], atol=1e-15)
    # The slanted block: a cube less the wedge under its leaning +y side.
    lean = np.radians(15.0)
    slanted = shapes.slanted_box((0.05, 0.05, 0.05), 15.0)
    assert slanted.signed_volume == pytest.approx(0.05**3 - 0.5 * 0.05 * 0.05 * 0.05 * np.tan(lean), rel=1e-12)
    side = slanted.face_normals[slanted.face_normals[:, 1] > 0.5]
    np.testing.assert_allclose(side, [[0.0, np.cos(lean), np.sin(lean)]] * 2, atol=1e-12)
    with pytest.raises(ValueError, match="lean"):
        shapes.slanted_box((0.05, 0.01, 0.05), 15.0)
    bottle = shapes.bottle(0.035, 0.2)
    top = bottle.vertices[np.isclose(bottle.vertices[:, 2], 0.2)]
    assert np.linalg.norm(top[:, :2], axis=1).max() == pytest.approx(0.4 * 0.035)


def test_blob_is_irregular_scan_sized_and_seeded():
    a = shapes.blob(0.05, 4, seed=1)
    np.testing.assert_array_equal(a.vertices, shapes.blob(0.05, 4, seed=1).vertices)
    assert not np.array_equal(a.vertices, shapes.blob(0.05, 4, seed=2).vertices)
    assert a.n_vertices == 2562 and a.bounds[0, 2] == 0.0
    assert np.all((0.07 < a.extents) & (a.extents < 0.18))  # "about 0.1 m" class
    radial = np.linalg.norm(a.vertices - a.vertices.mean(axis=0), axis=1)
    assert radial.std() / radial.mean() > 0.05  # clearly not a sphere


def test_environments_ground_level_and_footprint():
    for mesh in (
        shapes.plane_slab(),
        shapes.step(0.03),
        shapes.slope(15.0),
        shapes.bowl(0.1),
        shapes.curve(),
    ):
        np.testing.assert_allclose(mesh.bounds[0], [0, 0, -0.25], atol=1e-12)
        np.testing.assert_allclose(mesh.bounds[1, :2], [1, 1], atol=1e-12)
    slope = shapes.slope(15.0, 0.3, 0.7)
    assert slope.bounds[1, 2] == pytest.approx(0.4 * np.tan(np.radians(15.0)))
    bowl = shapes.bowl(0.1, resolution=41)
    centre = np.argmin(
        np.linalg.norm(bowl.vertices[:, :2] - 0.5, axis=1) + (bowl.vertices[:, 2] < -0.2)
    )
    assert bowl.vertices[centre, 2] == pytest.approx(0.0, abs=1e-12)
    step = shapes.step(0.03, 0.5)
    top_faces = step.face_normals[:, 2] > 0.99
    levels = np.unique(np.round(step.triangles[top_faces][:, :, 2], 12))
    np.testing.assert_allclose(levels, [0.0, 0.03])


def test_polygon_triangulation_rejects_clockwise():
    with pytest.raises(ValueError):
        shapes.extrude_polygon([[0, 0], [0, 1], [1, 1], [1, 0]], 1.0)


def test_shipped_models_are_up_to_date_small_and_closed(tmp_path, repo_root, load_tool):
    make_models = load_tool("make_models")
    fresh = make_models.write_models(tmp_path)
    for path in fresh:
        committed = repo_root / "models" / path.relative_to(tmp_path)
        assert committed.is_file(), f"{committed} missing: run python tools/make_models.py"
        assert committed.read_bytes() == path.read_bytes(), f"{committed} is out of date"
        assert committed.stat().st_size < 2 * 1024 * 1024
        if committed.suffix == ".obj":
            mesh = load_mesh(committed)
            assert mesh.is_watertight() and mesh.signed_volume > 0, committed


def test_scanned_table_heights_are_noise_and_waviness_about_zero():
    """The top's heights (vertices above the bottom) have the requested noise about the
    waviness, and the same seed gives the same table."""
    mesh = shapes.scanned_table(noise=2e-4, waviness=5e-4, resolution=61, seed=3)
    top = mesh.vertices[mesh.vertices[:, 2] > -0.1]
    assert len(top) == 61 * 61
    x, y, z = top.T
    wave = 5e-4 * np.sin(2.0 * np.pi * x / 0.3 + 1.0) * np.cos(2.0 * np.pi * y / 0.4)
    assert np.std(z - wave) == pytest.approx(2e-4, rel=0.05)
    assert abs(np.mean(z - wave)) < 2e-5
    np.testing.assert_array_equal(mesh.vertices, shapes.scanned_table(2e-4, 5e-4, resolution=61, seed=3).vertices)
    assert not np.array_equal(mesh.vertices, shapes.scanned_table(2e-4, 5e-4, resolution=61, seed=4).vertices)
