"""Mass properties by the divergence theorem against closed forms."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.mass import MassProperties, mass_properties
from stocs_pin.geometry.mesh import MeshError, TriangleMesh, load_mesh


def box_inertia(mass: float, extents) -> np.ndarray:
    a, b, c = np.asarray(extents, float) ** 2
    return mass / 12.0 * np.diag([b + c, a + c, a + b])


def test_box_closed_form_exact():
    extents = (0.1, 0.2, 0.3)
    props = mass_properties(shapes.box(extents), density=500.0)
    assert props.volume == pytest.approx(0.006, rel=1e-12)
    assert props.mass == pytest.approx(3.0, rel=1e-12)
    assert props.density == pytest.approx(500.0, rel=1e-12)
    np.testing.assert_allclose(props.com, 0.0, atol=1e-15)
    np.testing.assert_allclose(
        props.inertia, box_inertia(3.0, extents), rtol=0, atol=1e-12 * 3.0 * 0.13 / 12
    )


def test_moved_box_com_moves_and_inertia_rotates():
    extents = (0.05, 0.08, 0.02)
    R = pin.utils.rpyToMatrix(0.4, -1.1, 2.3)
    t = np.array([0.3, -0.7, 1.5])
    props = mass_properties(shapes.box(extents).transformed(R, t), mass=0.1)
    np.testing.assert_allclose(props.com, t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        props.inertia, R @ box_inertia(0.1, extents) @ R.T, rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(props.inertia, props.inertia.T, atol=0)


def test_mass_and_density_are_equivalent():
    mesh = shapes.bottle()
    by_density = mass_properties(mesh, density=800.0)
    by_mass = mass_properties(mesh, mass=by_density.mass)
    np.testing.assert_allclose(by_mass.inertia, by_density.inertia, rtol=1e-12)
    assert by_mass.volume == by_density.volume


def test_fine_icosphere_matches_solid_sphere():
    radius, mass = 0.05, 0.1
    props = mass_properties(shapes.icosphere(radius, 5), mass=mass)
    # The inscribed polyhedron's volume deficit is O(edge^2): ~1e-3 with 20,480 faces.
    assert props.volume == pytest.approx(4 / 3 * np.pi * radius**3, rel=2e-3)
    np.testing.assert_allclose(props.com, 0.0, atol=1e-12)
    np.testing.assert_allclose(
        props.inertia,
        0.4 * mass * radius**2 * np.eye(3),
        rtol=0,
        atol=2e-3 * 0.4 * mass * radius**2,
    )


def test_polygonal_cylinder_exact():
    """A k-gonal prism has closed forms too: area (k/2) r^2 sin(2 pi / k)."""
    radius, height, k = 0.03, 0.1, 12
    props = mass_properties(shapes.cylinder(radius, height, k), density=1000.0)
    section = 0.5 * k * radius**2 * np.sin(2 * np.pi / k)
    assert props.volume == pytest.approx(section * height, rel=1e-12)
    np.testing.assert_allclose(props.com, [0, 0, height / 2], atol=1e-15)
    # Regular polygon: polar second moment J = A r^2 (2 + cos(2 pi / k)) / 6 about its centre.
    polar = section * radius**2 * (2 + np.cos(2 * np.pi / k)) / 6
    izz = 1000.0 * height * polar
    ixx = 1000.0 * (height * polar / 2 + section * height**3 / 12)
    np.testing.assert_allclose(np.diag(props.inertia), [ixx, ixx, izz], rtol=1e-12)


def test_open_or_inside_out_meshes_are_rejected():
    box = shapes.box((1, 1, 1))
    open_box = TriangleMesh(box.vertices, box.faces[:-2], source="lidless.obj")
    with pytest.raises(MeshError, match="lidless.obj.*not watertight"):
        mass_properties(open_box, mass=1.0)
    inside_out = TriangleMesh(box.vertices, box.faces[:, ::-1], source="inverted.obj")
    with pytest.raises(MeshError, match="inverted.obj.*non-positive volume"):
        mass_properties(inside_out, mass=1.0)
    flat = TriangleMesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 1]], source="flat.obj"
    )
    with pytest.raises(MeshError, match="flat.obj"):
        mass_properties(flat, mass=1.0)
    # Opting out of the topological check still integrates a geometrically closed surface.
    assert mass_properties(box, mass=1.0, require_watertight=False).volume == pytest.approx(1.0)


@pytest.mark.parametrize(
    "kwargs", [{}, {"mass": 1.0, "density": 1.0}, {"mass": -1.0}, {"density": 0.0}]
)
def test_exactly_one_positive_of_mass_or_density(kwargs):
    with pytest.raises(ValueError):
        mass_properties(shapes.box((1, 1, 1)), **kwargs)


def test_to_pinocchio():
    props = mass_properties(shapes.l_tool(), mass=0.2)
    inertia = props.to_pinocchio()
    assert isinstance(props, MassProperties) and inertia.mass == pytest.approx(0.2)
    np.testing.assert_allclose(inertia.lever, props.com)
    np.testing.assert_allclose(inertia.inertia, props.inertia)


def test_paper_meshes_match_the_reference_com(paper_models):
    """tasks.json copies each available mesh's centre of mass from the reference configs."""
    tasks = json.loads((paper_models / "tasks.json").read_text())
    checked = set()
    for task in tasks.values():
        obj = task["object"]
        if not obj["mesh_available"] or obj["com"] is None or obj["name"] in checked:
            continue
        checked.add(obj["name"])
        mesh = load_mesh(paper_models / obj["mesh"], obj["scale"])
        props = mass_properties(mesh, mass=obj["mass"])
        np.testing.assert_allclose(props.com, obj["com"], atol=1e-6, err_msg=obj["name"])
        assert np.all(np.linalg.eigvalsh(props.inertia) > 0)
    assert {"shoe", "mustard", "drug", "tool"} <= checked
