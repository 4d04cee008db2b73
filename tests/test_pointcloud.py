"""Point-cloud loaders (PLY/XYZ/NPY) and surface sampling (area-weighted and blue noise)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from stocs_pin.geometry import shapes
from stocs_pin.geometry.mesh import MeshError, load_mesh
from stocs_pin.geometry.pointcloud import (
    BLUE_NOISE_SPACING_FACTOR,
    PointCloudError,
    load_point_cloud,
    sample_count,
    sample_surface,
    sharp_edge_points,
    surface_points_with_normals,
)

POINTS = np.random.default_rng(7).normal(size=(50, 3))


def ply_header(fmt: str, n: int, vertex_props: list[str], extra: list[str] | None = None) -> bytes:
    lines = ["ply", f"format {fmt} 1.0", "comment test"]
    lines += extra or []
    lines += [f"element vertex {n}"] + [f"property {p}" for p in vertex_props]
    lines += ["element face 1", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode()


# ---------------------------------------------------------------------------- loaders
def test_ply_ascii_with_extra_properties(tmp_path):
    props = ["float x", "float y", "float z", "uchar red", "float nx"]
    rows = [f"{x:.17g} {y:.17g} {z:.17g} 255 0.5" for x, y, z in POINTS]
    (tmp_path / "a.ply").write_bytes(
        ply_header("ascii", 50, props) + ("\n".join(rows) + "\n3 0 1 2\n").encode()
    )
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "a.ply"), POINTS)


@pytest.mark.parametrize("order, fmt", [("<", "binary_little_endian"), (">", "binary_big_endian")])
def test_ply_binary(tmp_path, order, fmt):
    dtype = np.dtype([("red", "u1"), ("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8")])
    records = np.zeros(50, dtype)
    records["x"], records["y"], records["z"] = POINTS.T
    # A scalar-only element before "vertex" must be skipped by its byte size.
    header = ply_header(fmt, 50, ["uchar red", "double x", "double y", "double z"],
                        extra=["element info 2", "property short code"])  # fmt: skip
    info = np.array([1, 2], dtype=order + "i2").tobytes()
    face = b"\x03" + np.array([0, 1, 2], order + "i4").tobytes()
    (tmp_path / "b.ply").write_bytes(header + info + records.tobytes() + face)
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "b.ply"), POINTS)


def test_ply_float32(tmp_path):
    records = POINTS.astype("<f4")
    (tmp_path / "f.ply").write_bytes(
        ply_header("binary_little_endian", 50, ["float x", "float y", "float z"])
        + records.tobytes()
    )
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "f.ply"), records.astype(np.float64))


def test_xyz_and_npy(tmp_path):
    text = "# x y z nx ny nz\n" + "\n".join(
        f"{x:.17g} {y:.17g}\t{z:.17g} 0 0 1" for x, y, z in POINTS
    )
    (tmp_path / "p.xyz").write_text(text)
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "p.xyz"), POINTS)
    np.save(tmp_path / "p.npy", POINTS.astype(np.float32))
    np.testing.assert_array_equal(load_point_cloud(tmp_path / "p.npy"), POINTS.astype(np.float32))
    assert load_point_cloud(tmp_path / "p.npy").dtype == np.float64


BAD_CLOUDS = {
    "empty.xyz": b"",
    "comments_only.xyz": b"# nothing\n\n",
    "two_columns.xyz": b"1 2\n3 4\n",
    "nan.xyz": b"1 2 3\nnan 0 0\n",
    "words.xyz": b"1 2 a\n",
    "not_ply.ply": b"hello\n",
    "no_vertex.ply": b"ply\nformat ascii 1.0\nelement face 0\nend_header\n",
    "no_xyz.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
    "truncated.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
    b"property float y\nproperty float z\nend_header\n\x00\x00",
    "zero_points.ply": b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
    b"property float y\nproperty float z\nend_header\n",
    "cloud.pcd": b"1 2 3\n",
}


@pytest.mark.parametrize("name", sorted(BAD_CLOUDS))
def test_bad_clouds_name_the_file(tmp_path, name):
    (tmp_path / name).write_bytes(BAD_CLOUDS[name])
    with pytest.raises(PointCloudError, match=name.replace(".", r"\.")):
        load_point_cloud(tmp_path / name)


@pytest.mark.parametrize(
    "array", [np.zeros((5, 2)), np.zeros((0, 3)), np.zeros(3), np.array([[0, 0, np.inf]])]
)
def test_bad_npy_shapes_and_values(tmp_path, array):
    np.save(tmp_path / "bad.npy", array)
    with pytest.raises(PointCloudError, match=r"bad\.npy"):
        load_point_cloud(tmp_path / "bad.npy")


def test_npy_pickle_is_refused(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(PointCloudError, match=r"obj\.npy"):
        load_point_cloud(tmp_path / "obj.npy")


def test_missing_cloud(tmp_path):
    with pytest.raises(PointCloudError, match="gone.ply"):
        load_point_cloud(tmp_path / "gone.ply")
    assert issubclass(PointCloudError, ValueError) and issubclass(PointCloudError, MeshError)


# ---------------------------------------------------------------------------- sampling
def test_count_rule_and_reproducibility():
    cube = shapes.box((0.05, 0.05, 0.05))
    assert sample_count(cube, 0.002) == 3750 and sample_count(cube, 0.005) == 600
    a = sample_surface(cube, 0.002, seed=3)
    assert a.shape == (3750, 3)
    np.testing.assert_array_equal(a, sample_surface(cube, 0.002, seed=3))
    assert not np.array_equal(a, sample_surface(cube, 0.002, seed=4))
    assert sample_surface(cube, 1.0).shape == (1, 3)  # never empty
    assert sample_surface(cube, 0.01, count=17).shape == (17, 3)
    with pytest.raises(ValueError):
        sample_surface(cube, 0.0)
    with pytest.raises(ValueError):
        sample_surface(cube, 0.01, method="grid")


def test_samples_lie_on_the_surface_with_area_weighting():
    extents = np.array([0.1, 0.2, 0.3])
    mesh = shapes.box(extents)
    points, normals = surface_points_with_normals(mesh, 0.002, seed=1)
    half = extents / 2
    # On the surface: on the box and touching at least one face plane.
    assert np.all(np.abs(points) <= half + 1e-12)
    on_face = np.isclose(np.abs(points), half, atol=1e-12)
    assert np.all(on_face.any(axis=1))
    # Normals are the outward face normals of the face each point lies on.
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0)
    axis = np.argmax(np.abs(normals), axis=1)
    assert np.all(on_face[np.arange(len(points)), axis])
    assert np.all(
        np.sign(normals[np.arange(len(points)), axis])
        == np.sign(points[np.arange(len(points)), axis])
    )
    # Area weighting: the fraction of points on the +-x faces matches their area share.
    share_x = 2 * extents[1] * extents[2] / mesh.area
    assert np.mean(axis == 0) == pytest.approx(share_x, abs=0.02)


def test_sampling_density_in_paper_range():
    sphere = shapes.icosphere(0.05, 4)
    for resolution in (0.002, 0.005):
        points = sample_surface(sphere, resolution)
        assert len(points) == round(sphere.area / resolution**2)
        radius = np.linalg.norm(points, axis=1)
        assert radius.max() <= 0.05 + 1e-12 and radius.min() > 0.0495


def test_blue_noise_spacing_count_and_reproducibility():
    mesh = shapes.bottle(0.035, 0.2)
    resolution = 0.003
    points = sample_surface(mesh, resolution, seed=5, method="blue_noise")
    nearest = cKDTree(points).query(points, k=2)[0][:, 1]
    assert nearest.min() >= BLUE_NOISE_SPACING_FACTOR * resolution * (1 - 1e-9)
    # Maximal packing: about the same count as plain sampling, and evenly spread.
    assert len(points) == pytest.approx(sample_count(mesh, resolution), rel=0.1)
    assert nearest.std() / nearest.mean() < 0.15
    np.testing.assert_array_equal(
        points, sample_surface(mesh, resolution, seed=5, method="blue_noise")
    )


def test_blue_noise_on_a_paper_mesh(paper_models):
    shoe = load_mesh(paper_models / "manipulands/shoe/meshes/model.obj")
    points = sample_surface(shoe, 0.005, method="blue_noise")
    nearest = cKDTree(points).query(points, k=2)[0][:, 1]
    assert nearest.min() >= BLUE_NOISE_SPACING_FACTOR * 0.005 * (1 - 1e-9)
    assert len(points) == pytest.approx(sample_count(shoe, 0.005), rel=0.1)


# ---------------------------------------------------------------------------- sharp edges
def test_sharp_edge_points_lie_on_the_edges_of_a_box_and_include_its_corners():
    extents = np.array([0.05, 0.04, 0.03])
    half = extents / 2
    points = sharp_edge_points(shapes.box(extents), 0.0045)
    # On an edge: two coordinates at a face plane (the triangles' diagonals are flat).
    on_planes = np.isclose(np.abs(points), half, atol=1e-12).sum(axis=1)
    assert np.all(on_planes >= 2)
    corners = points[on_planes == 3]
    assert len(corners) == 8 and len(np.unique(corners, axis=0)) == 8
    # Each of the 12 edges in ceil(length / spacing) = 12, 9 or 7 equal segments (k + 1
    # points with its ends), and each corner, shared by 3 edges, once: 4 (12 + 9 + 7) + 12 - 16.
    assert len(points) == 108
    gaps = cKDTree(points).query(points, k=2)[0][:, 1]
    assert gaps.max() <= 0.0045 + 1e-12


def test_sharp_edge_points_follow_the_angle_and_ignore_welding_and_smooth_surfaces():
    assert len(sharp_edge_points(shapes.icosphere(0.05, 4), 0.005)) == 0
    # A 48-gon cylinder: its side edges turn by 7.5 deg, its two rims by 90 deg.
    cylinder = shapes.cylinder(0.03, 0.1, 48)
    rims = sharp_edge_points(cylinder, 0.005)
    assert len(rims) == 96 and set(np.round(rims[:, 2], 12)) == {0.0, 0.1}
    assert len(sharp_edge_points(cylinder, 0.005, angle=5.0)) > 96
    # Unwelded (every triangle its own vertices, as an STL): the same points.
    box = shapes.box((0.05, 0.05, 0.05))
    from stocs_pin.geometry.mesh import TriangleMesh

    soup = TriangleMesh(box.triangles.reshape(-1, 3), np.arange(3 * box.n_faces).reshape(-1, 3))
    np.testing.assert_array_equal(sharp_edge_points(soup, 0.005), sharp_edge_points(box, 0.005))
    # An exact multiple of the spacing gets no extra segment (0.07 / 0.01 > 7 in floats).
    assert len(sharp_edge_points(shapes.box((0.07, 0.07, 0.07)), 0.01)) == 12 * 8 - 16
    with pytest.raises(ValueError, match="spacing"):
        sharp_edge_points(box, 0.0)
    with pytest.raises(ValueError, match="angle"):
        sharp_edge_points(box, 0.005, angle=180.0)


def test_sharp_edge_points_ignore_orientation_errors_boundaries_and_zero_area_faces():
    from stocs_pin.geometry.mesh import TriangleMesh

    box = shapes.box((0.05, 0.05, 0.05))
    reference = np.sort(sharp_edge_points(box, 0.005), axis=0)
    # One side's two triangles reversed, or just one of them (a flat diagonal then joins
    # two faces with opposite normals): the same edges.
    for flipped in ([4, 5], [4]):
        faces = box.faces.copy()
        faces[flipped] = faces[flipped][:, ::-1]
        points = np.sort(sharp_edge_points(TriangleMesh(box.vertices, faces), 0.005), axis=0)
        assert points.shape == reference.shape
        np.testing.assert_allclose(points, reference, atol=1e-15)
    # An open flat square (boundary edges only) and the same with a zero-area face on its
    # diagonal (load_mesh keeps those): no sharp edge.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0]], dtype=float)
    assert len(sharp_edge_points(TriangleMesh(v, np.array([[0, 1, 2], [0, 2, 3]])), 0.1)) == 0
    assert len(sharp_edge_points(TriangleMesh(v, np.array([[0, 1, 2], [0, 2, 3], [0, 4, 2]])), 0.1)) == 0
