"""Mesh container and loaders: OBJ, OFF, STL (ASCII/binary), DAE, bad files, paper meshes."""

from __future__ import annotations

import struct

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.mesh import MeshError, TriangleMesh, load_mesh, save_obj

# Unit cube [0, 1]^3, corner index = 4x + 2y + z, faces counter-clockwise from outside.
CUBE_VERTICES = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
CUBE_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)  # fmt: skip
# The same cube as six quads (counter-clockwise from outside), for polygon support.
CUBE_QUADS = np.array(
    [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
)


def cube_mesh() -> TriangleMesh:
    return TriangleMesh(CUBE_VERTICES, CUBE_FACES, "unit cube")


def assert_unit_cube(mesh: TriangleMesh, scale=(1.0, 1.0, 1.0)) -> None:
    scale = np.asarray(scale, float)
    assert mesh.n_vertices == 8 and mesh.n_faces == 12
    assert mesh.is_watertight()
    np.testing.assert_allclose(mesh.bounds, [np.minimum(0, scale), np.maximum(0, scale)])
    assert mesh.signed_volume == pytest.approx(abs(np.prod(scale)), rel=1e-12)


def write_binary_stl(path, triangles: np.ndarray, header: bytes = b"binary stl") -> None:
    record = np.zeros(len(triangles), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    record["v"] = triangles
    path.write_bytes(header.ljust(80, b" ") + struct.pack("<I", len(triangles)) + record.tobytes())


def write_ascii_stl(path, triangles: np.ndarray) -> None:
    lines = ["solid cube"]
    for tri in triangles:
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {x:.6f} {y:.6f} {z:.6f}" for x, y, z in tri]
        lines += [" endloop", "endfacet"]
    path.write_text("\n".join(lines + ["endsolid cube", ""]))


DAE_TEMPLATE = """<?xml version="1.0" encoding="utf-8"?>
<COLLADA xmlns="http://www.collada.org/2005/11/COLLADASchema" version="1.4.1">
  <asset><unit name="meter" meter="1"/><up_axis>Z_UP</up_axis></asset>
  <library_geometries><geometry id="cube"><mesh>
    <source id="pos"><float_array id="pos-a" count="24">{positions}</float_array>
      <technique_common><accessor source="#pos-a" count="8" stride="3">
        <param name="X" type="float"/><param name="Y" type="float"/><param name="Z" type="float"/>
      </accessor></technique_common></source>
    <vertices id="vtx"><input semantic="POSITION" source="#pos"/></vertices>
    <triangles count="12"><input semantic="VERTEX" source="#vtx" offset="0"/>
      <p>{indices}</p></triangles>
  </mesh></geometry></library_geometries>
  <library_visual_scenes><visual_scene id="s">
    <node id="n">{matrix}<instance_geometry url="#cube"/></node>
  </visual_scene></library_visual_scenes>
  <scene><instance_visual_scene url="#s"/></scene>
</COLLADA>
"""


def write_dae(path, matrix: str = "") -> None:
    path.write_text(
        DAE_TEMPLATE.format(
            positions=" ".join(f"{v:g}" for v in CUBE_VERTICES.ravel()),
            indices=" ".join(str(i) for i in CUBE_FACES.ravel()),
            matrix=matrix,
        )
    )


# ---------------------------------------------------------------------------- container
def test_container_properties():
    mesh = cube_mesh()
    assert mesh.area == pytest.approx(6.0)
    np.testing.assert_allclose(mesh.face_areas, 0.5)
    centroids = mesh.triangles.mean(axis=1)
    # Outward: the normal points away from the cube centre.
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, centroids - 0.5) > 0)
    np.testing.assert_allclose(np.linalg.norm(mesh.face_normals, axis=1), 1.0)
    np.testing.assert_array_equal(mesh.bounds, [[0, 0, 0], [1, 1, 1]])
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int64
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 3.0  # stored read-only: the dataclass is frozen all the way


def test_watertight_detects_holes_and_bad_orientation():
    assert cube_mesh().is_watertight()
    open_box = TriangleMesh(CUBE_VERTICES, CUBE_FACES[:-1], "open")
    assert not open_box.is_watertight() and open_box.boundary_edge_count() == 3
    flipped = CUBE_FACES.copy()
    flipped[0] = flipped[0, ::-1]
    assert not TriangleMesh(CUBE_VERTICES, flipped).is_watertight()
    doubled = TriangleMesh(CUBE_VERTICES, np.concatenate([CUBE_FACES, CUBE_FACES]))
    assert not doubled.is_watertight()


def test_transformed_and_scaled():
    mesh = cube_mesh()
    R = pin.utils.rpyToMatrix(0.3, -0.2, 1.1)
    t = np.array([0.1, -2.0, 0.5])
    moved = mesh.transformed(R, t)
    np.testing.assert_allclose(moved.vertices, CUBE_VERTICES @ R.T + t)
    assert moved.is_watertight() and moved.signed_volume == pytest.approx(1.0)
    via_se3 = mesh.transformed(pin.SE3(R, t))
    np.testing.assert_allclose(via_se3.vertices, moved.vertices)
    mirrored = mesh.transformed(np.diag([1.0, -1.0, 1.0]))
    assert mirrored.signed_volume == pytest.approx(1.0)  # winding reversed: still outward
    scaled = mesh.scaled([2.0, 3.0, -0.5])
    assert scaled.signed_volume == pytest.approx(3.0)
    with pytest.raises(ValueError):
        mesh.transformed(2.0 * np.eye(3))
    with pytest.raises(MeshError, match="unit cube"):
        mesh.scaled(0.0)


def test_constructor_validation_names_source():
    with pytest.raises(MeshError, match="my-mesh.*NaN"):
        TriangleMesh([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], [[0, 1, 2]], "my-mesh")
    with pytest.raises(MeshError, match="my-mesh.*out of range"):
        TriangleMesh(CUBE_VERTICES, [[0, 1, 8]], "my-mesh")
    with pytest.raises(MeshError, match="shape"):
        TriangleMesh(np.zeros((4, 2)), [[0, 1, 2]], "my-mesh")


def test_cleaned_drops_only_safe_things():
    vertices = np.concatenate([CUBE_VERTICES, [[9.0, 9.0, 9.0]]])  # vertex 8 unused
    faces = np.concatenate([CUBE_FACES, [[0, 0, 1]]])  # index-degenerate face
    cleaned = TriangleMesh(vertices, faces, "dirty").cleaned()
    assert cleaned.n_vertices == 8 and cleaned.n_faces == 12 and cleaned.is_watertight()
    # A collinear sliver with distinct indices is kept (removing it could open a hole).
    sliver = TriangleMesh([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], [[0, 1, 2], [0, 1, 3]])
    assert sliver.cleaned().n_faces == 2


# ---------------------------------------------------------------------------- formats
def test_obj_with_quads_texture_normals_comments_and_negative_indices(tmp_path):
    lines = ["# cube", "mtllib none.mtl", "o cube"]
    lines += [f"v {x} {y} {z}" for x, y, z in CUBE_VERTICES]
    lines += ["vt 0 0", "vn 0 0 1", "usemtl m", "s off"]
    for k, quad in enumerate(CUBE_QUADS):
        if k == 0:  # negative (relative) indices: -8 is the first vertex
            lines.append("f " + " ".join(str(i - 8) for i in quad))
        else:
            lines.append("f " + " ".join(f"{i + 1}/1/1" for i in quad))
    path = tmp_path / "cube.obj"
    path.write_text("\n".join(lines) + "\n")
    mesh = load_mesh(path)
    assert_unit_cube(mesh)
    assert mesh.source == str(path)
    assert_unit_cube(load_mesh(path, backend="coal"))  # assimp agrees on this file


def test_obj_vertex_colour_columns_are_ignored(tmp_path):
    lines = [f"v {x} {y} {z} 0.5 0.5 0.5" for x, y, z in CUBE_VERTICES]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in CUBE_FACES]
    (tmp_path / "c.obj").write_text("\n".join(lines))
    assert_unit_cube(load_mesh(tmp_path / "c.obj"))


def test_off_variants(tmp_path):
    body = [" ".join(map(str, v)) for v in CUBE_VERTICES]
    faces = [f"4 {a} {b} {c} {d}" for a, b, c, d in CUBE_QUADS]
    (tmp_path / "a.off").write_text("\n".join(["OFF", "# comment", "8 6 0", *body, *faces]))
    assert_unit_cube(load_mesh(tmp_path / "a.off"))
    # Counts on the header line, triangles with per-face colours, mixed polygon sizes.
    mixed = [f"3 {a} {b} {c} 255 0 0" for a, b, c in CUBE_FACES[:4]]
    mixed += [f"4 {a} {b} {c} {d}" for a, b, c, d in CUBE_QUADS[2:]]
    (tmp_path / "b.off").write_text("\n".join(["OFF 8 8 0", *body, *mixed]))
    assert_unit_cube(load_mesh(tmp_path / "b.off"))


@pytest.mark.parametrize("kind", ["binary", "binary_with_solid_header", "ascii"])
def test_stl(tmp_path, kind):
    path = tmp_path / f"{kind}.stl"
    triangles = CUBE_VERTICES[CUBE_FACES]
    if kind == "ascii":
        write_ascii_stl(path, triangles)
    else:  # binary files that start with "solid" trip naive ASCII detection
        write_binary_stl(path, triangles, b"solid but binary" if "solid" in kind else b"bin")
    mesh = load_mesh(path, scale=0.05)
    assert_unit_cube(mesh, scale=(0.05, 0.05, 0.05))  # per-facet corners welded by assimp


def test_dae_applies_node_transform(tmp_path):
    write_dae(tmp_path / "cube.dae")
    assert_unit_cube(load_mesh(tmp_path / "cube.dae"))
    write_dae(tmp_path / "moved.dae", "<matrix>1 0 0 5 0 1 0 0 0 0 1 0 0 0 0 1</matrix>")
    np.testing.assert_allclose(load_mesh(tmp_path / "moved.dae").bounds[0], [5, 0, 0])


def test_scale_scalar_per_axis_and_mirroring(tmp_path):
    path = tmp_path / "cube.obj"
    save_obj(cube_mesh(), path)
    assert_unit_cube(load_mesh(path, 0.05), (0.05, 0.05, 0.05))
    assert_unit_cube(load_mesh(path, [1.0, 1.0, 0.25]), (1.0, 1.0, 0.25))
    mirrored = load_mesh(path, [-1.0, 1.0, 1.0])
    assert mirrored.signed_volume == pytest.approx(1.0) and mirrored.is_watertight()
    with pytest.raises(MeshError, match="cube.obj"):
        load_mesh(path, [1.0, 2.0])


def test_save_obj_round_trip_is_deterministic(tmp_path):
    mesh = cube_mesh().transformed(pin.utils.rpyToMatrix(0.1, 0.2, 0.3), [1e-3, -0.0, 2.0])
    save_obj(mesh, tmp_path / "a.obj", header="test")
    save_obj(mesh, tmp_path / "b.obj", header="test")
    assert (tmp_path / "a.obj").read_bytes() == (tmp_path / "b.obj").read_bytes()
    back = load_mesh(tmp_path / "a.obj")
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-8)
    np.testing.assert_array_equal(back.faces, mesh.faces)


# ---------------------------------------------------------------------------- bad files
BAD_FILES = {
    "empty.obj": "",
    "no_faces.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
    "text.obj": "hello world\n",
    "nan.obj": "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n",
    "out_of_range.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
    "zero_index.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
    "short_vertex.obj": "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "non_numeric.obj": "v 0 0 x\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "zero_area.obj": "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
    "no_header.off": "8 12 0\n",
    "truncated.off": "OFF\n8 12 0\n0 0 0\n",
    "no_faces.off": "OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n",
    "short_face.off": "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n",
    "bad_index.off": "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 x\n",
    "garbage.stl": "this is not an stl file\n",
    "garbage.dae": "<COLLADA>broken",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_raise_mesh_error_naming_the_file(tmp_path, name):
    path = tmp_path / name
    path.write_text(BAD_FILES[name])
    with pytest.raises(MeshError, match=name.replace(".", r"\.")):
        load_mesh(path)


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="nowhere.obj.*does not exist"):
        load_mesh(tmp_path / "nowhere.obj")
    assert issubclass(MeshError, ValueError)


def test_nan_in_stl(tmp_path):
    triangles = CUBE_VERTICES[CUBE_FACES].copy()
    triangles[0, 0, 0] = np.nan
    write_binary_stl(tmp_path / "nan.stl", triangles)
    with pytest.raises(MeshError, match=r"nan\.stl.*NaN"):
        load_mesh(tmp_path / "nan.stl")


# ---------------------------------------------------------------------------- paper meshes
@pytest.mark.parametrize(
    "relative, scale, n_vertices, n_faces",
    [
        ("manipulands/shoe/meshes/model.obj", 1.0, 11560, 23144),
        ("manipulands/cube/cube.off", 0.05, 8, 12),
        ("manipulands/sphere/sphere.off", 0.05, 482, 960),
        ("environments/fractal/fractal.stl", 0.05, 16901, 33798),
        ("manipulands/mustard/textured.obj", 1.0, 8194, 16384),
    ],
)
def test_paper_meshes(paper_models, relative, scale, n_vertices, n_faces):
    mesh = load_mesh(paper_models / relative, scale)
    assert (mesh.n_vertices, mesh.n_faces) == (n_vertices, n_faces)
    assert mesh.is_watertight() and mesh.signed_volume > 0


def test_paper_fractal_bounds(paper_models):
    mesh = load_mesh(paper_models / "environments/fractal/fractal.stl", 0.05)
    np.testing.assert_allclose(mesh.bounds[0], [0, 0, -0.125], atol=1e-6)
    assert 0.05 < mesh.bounds[1, 2] < 0.1


def test_coal_loader_drops_faces_of_the_mustard(paper_models):
    """Why OBJ uses the numpy parser: assimp drops 2 faces and a vertex of this mesh,
    which opens the surface; the numpy parser keeps the file's 16384 faces (watertight)."""
    path = paper_models / "manipulands/mustard/textured.obj"
    via_coal = load_mesh(path, backend="coal")
    assert via_coal.n_faces < 16384 and not via_coal.is_watertight()
    assert load_mesh(path).is_watertight()
