"""Contact parts of ONE environment mesh (geometry/parts.py): connected components and
near-convex patches, read from task files with ``parts = ...``."""

from pathlib import Path

import numpy as np
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.grid import GridSDF
from stocs_pin.geometry.mesh import TriangleMesh, save_obj
from stocs_pin.geometry.parts import (
    MeshPartition,
    MeshPatch,
    PartsMode,
    PartsOptions,
    component_labels,
    convex_decomposition,
    mesh_environment,
)
from stocs_pin.geometry.sdf import Union
from stocs_pin.stocs import solve_task
from stocs_pin.tasks import TaskError, load_task

REPO = Path(__file__).resolve().parents[1]
H = 0.005  # grid spacing of every bake here, m


def two_boxes() -> TriangleMesh:
    """A table slab and a box 6 cm beside it, in one mesh (two connected components)."""
    slab = shapes.box((0.2, 0.15, 0.03))
    cube = shapes.box((0.05, 0.05, 0.05))
    v = np.vstack([slab.vertices, cube.vertices + [0.2, 0.0, 0.0]])
    f = np.vstack([slab.faces, cube.faces + len(slab.vertices)])
    return TriangleMesh(v, f, source="two_boxes")


def small_wall() -> TriangleMesh:
    """Floor z = 0 over [0, 0.3]^2 (5 cm thick) and a 10 cm wall from y = 0.2: one closed
    mesh with a concave edge at (y = 0.2, z = 0)."""
    return shapes.wall(wall_y=0.2, thickness=0.05, height=0.1, size=0.3, depth=0.05)


def near_surface_points(mesh: TriangleMesh, n: int, offset: float, seed: int) -> np.ndarray:
    """Random points within ``offset`` of random surface points (both sides)."""
    from stocs_pin.geometry.pointcloud import surface_points_with_normals

    rng = np.random.default_rng(seed)
    p, normal = surface_points_with_normals(mesh, 0.01, seed=seed)
    pick = rng.choice(len(p), size=min(n, len(p)), replace=False)
    return p[pick] + rng.uniform(-offset, offset, (len(pick), 1)) * normal[pick] \
        + rng.uniform(-offset, offset, (len(pick), 3)) * 0.3


# ----------------------------------------------------------------------------- (a) components
def test_components_of_two_disjoint_boxes_match_the_single_mesh(tmp_path):
    mesh = two_boxes()
    labels = component_labels(mesh.faces)
    assert np.bincount(labels).tolist() == [12, 12]
    field, info = mesh_environment(mesh, H, PartsOptions("components"), cache_dir=tmp_path)
    assert isinstance(field, Union) and info.n_parts == 2 and len(field.contact_parts) == 2
    assert all(isinstance(g, GridSDF) and g.exact is not None for g in field.contact_parts)
    single = GridSDF.from_mesh(mesh, H, cache_dir=tmp_path).attach_mesh(mesh.vertices, mesh.faces)

    # Grid reading (the broad phase): same geometry, grids with other nodes, so equal
    # within the interpolation error (a quarter cell at edges) wherever a component's
    # grid covers the point: within its bake margin (4 h) of the mesh. Farther from every
    # component the component grids extrapolate (README: up to 7.6 mm off at 3 cm).
    rng = np.random.default_rng(1)
    lo, hi = mesh.vertices.min(axis=0) - 0.03, mesh.vertices.max(axis=0) + 0.03
    p = rng.uniform(lo, hi, (6000, 3))
    covered = np.abs(single.evaluate_exact(p)[0]) < 4 * H
    grid_gap = np.abs(field.distance(p) - single.distance(p))[covered]
    assert covered.sum() > 1000 and grid_gap.max() < 0.25 * H, grid_gap.max()
    assert np.median(grid_gap) < 1e-9  # most points see a planar face: exact in both

    # Exact distances (index points): the min over components is the whole mesh's, to
    # round-off, with the same normal (points within 1 cm of a surface, 6 cm from the other).
    q = near_surface_points(mesh, 800, 0.01, seed=2)
    phi_u, grad_u = field.evaluate_exact(q)
    phi_s, grad_s = single.evaluate_exact(q)
    assert np.abs(phi_u - phi_s).max() < 1e-9
    assert np.abs(grad_u - grad_s).max() < 1e-9
    assert (phi_s < 0).any() and (phi_s > 0).any()


# ----------------------------------------------------------------------------- (b) convex
def test_convex_patches_of_an_l_shaped_mesh(tmp_path):
    mesh = small_wall()
    assert mesh.is_watertight() and np.all(component_labels(mesh.faces) == 0)  # one closed mesh
    field, info = mesh_environment(mesh, H, PartsOptions("convex"), cache_dir=tmp_path)
    assert isinstance(field, MeshPartition) and info.n_parts >= 2, info
    assert info.decomposition is not None and not info.decomposition.from_cache
    parts = field.contact_parts
    assert all(isinstance(q, MeshPatch) for q in parts)

    # A point 0.5 mm from the floor and 0.5 mm from the wall, at the concave edge: within
    # second_contact_reach (2 mm) of two parts, one seeing the floor (+z) and one the wall (-y).
    corner = np.array([[0.15, 0.2 - 5e-4, 5e-4]])
    values = [q.evaluate_exact(corner) for q in parts]
    phi = np.array([v[0][0] for v in values])
    near = np.flatnonzero(phi <= 2e-3)
    assert len(near) == 2, phi
    normals = np.array([values[j][1][0] for j in near])
    assert np.allclose(phi[near], 5e-4, atol=1e-9)
    assert any(np.allclose(n, [0, 0, 1], atol=1e-9) for n in normals), normals
    assert any(np.allclose(n, [0, -1, 0], atol=1e-9) for n in normals), normals
    # The single mesh gives that point one value and one normal only.
    assert field.evaluate_exact(corner)[0][0] == pytest.approx(5e-4, abs=1e-9)

    # Outside the solid the min over the patches is the whole mesh's exact distance.
    q = near_surface_points(mesh, 600, 0.01, seed=3)
    whole = field.evaluate_exact(q)[0]
    out = whole > 0
    patch_min = np.min([part.distance(q) for part in parts], axis=0)
    assert out.sum() > 100 and np.abs(patch_min[out] - whole[out]).max() < 1e-9

    # Each patch's gradient is the derivative of its distance (central differences),
    # beyond the 1 mm where the normal blends into the face normal; points outside and
    # inside, none on a patch's medial set (checked: both one-sided differences agree).
    for part in parts:
        phi_q, grad_q = part.evaluate_exact(q)
        step = 1e-6
        fd = np.stack([(part.distance(q + step * e) - part.distance(q - step * e)) / (2 * step)
                       for e in np.eye(3)], axis=1)
        one_sided = np.stack([(part.distance(q + step * e) - phi_q) / step for e in np.eye(3)], axis=1)
        smooth = (np.abs(phi_q) > 1.5e-3) & (np.abs(fd - one_sided).max(axis=1) < 1e-4)
        assert smooth.sum() > 100
        assert np.abs(grad_q[smooth] - fd[smooth]).max() < 1e-6
        assert np.isfinite(part.hessian(q[:20])).all()

    # The decomposition is read back from its cache (npz, no pickle), same pieces.
    again = convex_decomposition(*_welded(mesh), PartsOptions("convex"), cache_dir=tmp_path)
    assert again.from_cache and len(again.pieces) == len(info.decomposition.pieces)
    for (v1, f1), (v2, f2) in zip(again.pieces, info.decomposition.pieces):
        assert np.array_equal(v1, v2) and np.array_equal(f1, f2)
    np.load(again.cache_path, allow_pickle=False).close()


def _welded(mesh):
    from stocs_pin.geometry.grid import _orient_parts, _weld

    v, f = _weld(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    return v, _orient_parts(v, f)[0]


# ----------------------------------------------------------------------------- task files
def _task_text(env_lines: str) -> str:
    text = (REPO / "models/tasks/box_wall.toml").read_text()
    text = text.replace('"../objects/box.obj"', f'"{REPO / "models/objects/box.obj"}"')
    return text.replace('mesh = "../environments/wall.obj"\n', env_lines)


def test_task_keys_are_validated(tmp_path):
    wall = REPO / "models/environments/wall.obj"
    cases = {
        'parts = "convx"': "parts must be one of 'single', 'components', 'convex', got 'convx'",
        'parts = "single"\nthreshold = 0.1': "threshold applies only to parts = 'convex'",
        'parts = "convex"\nthreshold = 2.0': "threshold must be in (0, 1]",
        'parts = "convex"\nthreshold = -1': "threshold must be > 0",
        "parts = 3": "parts must be a string",
    }
    for lines, message in cases.items():
        path = tmp_path / "bad.toml"
        path.write_text(_task_text(f'mesh = "{wall}"\n{lines}\n'))
        with pytest.raises(TaskError) as err:
            load_task(path, cache_dir=tmp_path)
        text = str(err.value)
        assert text.startswith("bad.toml: [[environment]] #1 (mesh)") and message in text, text
    with pytest.raises(ValueError, match="threshold"):
        PartsOptions(PartsMode.CONVEX, threshold=0.0)
    with pytest.raises(ValueError, match="mode must be one of"):
        PartsOptions("hulls")


def test_components_from_a_task_file(tmp_path):
    obj = tmp_path / "two_boxes.obj"
    save_obj(two_boxes(), obj)
    # The slab spans x in [0.2, 0.4], top at z = 0.015; the cube rests on it.
    text = _task_text(f'mesh = "{obj}"\nparts = "components"\nposition = [0.3, 0.5, 0.0]\n')
    text = text.replace("position = [0.3, 0.5745, 0.025]", "position = [0.3, 0.5, 0.04]")
    text = text.replace("position = [0.45, 0.5745, 0.025]", "position = [0.32, 0.5, 0.04]")
    path = tmp_path / "components.toml"
    path.write_text(text)
    task = load_task(path, cache_dir=tmp_path)
    assert len(task.problem.environment.contact_parts) == 2
    # One environment part, the whole mesh: the Coal checks and the viewer see the file.
    assert len(task.environment_parts) == 1 and len(task.environment_parts[0].mesh.faces) == 24


# ----------------------------------------------------------------------------- (c) end to end
def test_box_wall_on_the_fused_wall_with_convex_parts(tmp_path):
    """box_wall on models/environments/wall.obj (floor and wall fused in one mesh) split
    with parts = "convex": a success (the independent check, incl. the Coal mesh check
    against the whole fused mesh), with points in contact with floor and wall at once."""
    wall = REPO / "models/environments/wall.obj"
    path = tmp_path / "box_wall_convex.toml"
    path.write_text(_task_text(f'mesh = "{wall}"\nparts = "convex"\n'))
    task = load_task(path)  # default cache: the wall's grid is box_wall's
    parts = task.problem.environment.contact_parts
    assert len(parts) == 2
    result = solve_task(task)
    assert result.success, result.message
    assert "mesh_penetration" in result.verification  # the Coal mesh-level check ran
    assert result.verification["mesh_penetration"] <= 1e-4
    multi = []
    for t, (idx, part) in enumerate(zip(result.contact_indices, result.contact_parts)):
        idx, part = np.asarray(idx), np.asarray(part)
        twice = [i for i in np.unique(idx) if len(np.unique(part[idx == i])) == 2]
        if twice:
            multi.append(t)
    assert multi, "no index point was in contact with both parts"
