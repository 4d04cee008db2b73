"""Point clouds: loading raw clouds (PLY, XYZ, NPY) and sampling contact candidates on meshes.

All points are (n, 3) float64 arrays in metres, in the object frame of the mesh or file.

Sampling density rule
---------------------
``sample_surface(mesh, resolution)`` draws ``n = max(1, round(area / resolution**2))``
points: each point then "owns" on average a ``resolution x resolution`` patch of surface.
Independent ("area") samples cluster, so their mean nearest-neighbour distance is only
about ``0.5 resolution``; blue-noise samples are at least ``0.72 resolution`` apart (mean
about ``0.8 resolution``) for about the same count. Examples: a 0.05 m cube (0.015 m^2)
gives 3750 points at 2 mm and 600 at 5 mm.

Sharp edges
-----------
Surface samples almost never fall on an edge: a typical place on a box's edge is about
``0.5 resolution`` from the nearest sample, so an edge that should touch a wall or sit in
a concave corner is carried, if at all, by whichever sample happens to lie near it.
``sharp_edge_points`` adds points along the mesh's sharp edges (where the normals of the
two faces turn by more than a threshold angle) and at their ends; task files ask for them
with ``sharp_edges = true``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .mesh import MeshError, TriangleMesh

__all__ = [
    "POINT_CLOUD_SUFFIXES",
    "PointCloudError",
    "load_point_cloud",
    "sample_count",
    "sample_surface",
    "sharp_edge_points",
    "surface_points_with_normals",
]

POINT_CLOUD_SUFFIXES = (".ply", ".xyz", ".txt", ".npy")

#: Blue-noise minimum spacing as a fraction of ``resolution``. Calibrated so the pruned set
#: has about ``area / resolution**2`` points like the "area" method: a maximal Poisson-disk
#: subset of 6x oversampled candidates holds ~0.53 points per ``r**2`` of surface
#: (measured on the cube, sphere and shoe), and 0.53 / 0.72**2 ~ 1.0.
BLUE_NOISE_SPACING_FACTOR = 0.72

#: Candidate points drawn per output point before blue-noise pruning (more candidates give
#: a denser, more even packing at a higher k-d tree cost).
BLUE_NOISE_OVERSAMPLING = 6


class PointCloudError(MeshError):
    """A point-cloud file or array is missing, unreadable or invalid; names the file."""


# ---------------------------------------------------------------------------- loading
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _validated_points(points: np.ndarray, label: str) -> np.ndarray:
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"point cloud {label}: expected shape (n, 3), got {points.shape}")
    if points.shape[0] == 0:
        raise PointCloudError(f"point cloud {label} is empty (no points)")
    finite = np.all(np.isfinite(points), axis=1)
    if not finite.all():
        raise PointCloudError(
            f"point cloud {label}: {int(np.count_nonzero(~finite))} points are NaN or infinite"
        )
    return np.ascontiguousarray(points, dtype=np.float64)


def _read_ply(path: Path, label: str) -> np.ndarray:
    data = path.read_bytes()
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if not data.startswith(b"ply") or end is None:
        raise PointCloudError(f"point cloud {label}: not a PLY file (bad or missing header)")
    header = data[: end.start()].decode("ascii", errors="replace").splitlines()
    body = data[end.end() :]
    fmt = None
    elements: list[
        tuple[str, int, list[tuple[str, str]], bool]
    ] = []  # name, count, props, has_list
    for line in header[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else None
        elif words[0] == "element" and len(words) >= 3:
            elements.append((words[1], int(words[2]), [], False))
        elif words[0] == "property" and elements:
            name, count, props, has_list = elements[-1]
            if len(words) >= 2 and words[1] == "list":
                elements[-1] = (name, count, props + [("list", words[-1])], True)
            elif len(words) >= 3 and words[1] in _PLY_TYPES:
                props.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise PointCloudError(f"point cloud {label}: unknown PLY property line '{line}'")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PointCloudError(f"point cloud {label}: unsupported PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PointCloudError(f"point cloud {label}: PLY file has no 'vertex' element")
    vertex_index = names.index("vertex")
    _, n_points, props, has_list = elements[vertex_index]
    prop_names = [p[0] for p in props]
    if has_list or not {"x", "y", "z"} <= set(prop_names):
        raise PointCloudError(f"point cloud {label}: PLY vertex element needs x, y, z scalars")
    if any(e[3] for e in elements[:vertex_index]):
        raise PointCloudError(
            f"point cloud {label}: PLY elements with lists before 'vertex' are not supported"
        )
    if n_points == 0:
        raise PointCloudError(f"point cloud {label} is empty (0 vertices in the PLY header)")

    if fmt == "ascii":
        lines = body.decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vertex_index])
        rows = lines[skip : skip + n_points]
        if len(rows) < n_points:
            raise PointCloudError(f"point cloud {label}: PLY file is truncated")
        try:
            values = np.array(" ".join(rows).split(), dtype=np.float64)
            values = values.reshape(n_points, len(props))
        except ValueError:
            raise PointCloudError(f"point cloud {label}: unreadable PLY vertex data") from None
        columns = [prop_names.index(c) for c in ("x", "y", "z")]
        return values[:, columns]

    byte_order = "<" if fmt == "binary_little_endian" else ">"
    vertex_dtype = np.dtype([(n, byte_order + t) for n, t in props])
    offset = sum(
        e[1] * np.dtype([(n, byte_order + t) for n, t in e[2]]).itemsize
        for e in elements[:vertex_index]
    )
    if len(body) < offset + n_points * vertex_dtype.itemsize:
        raise PointCloudError(f"point cloud {label}: PLY file is truncated")
    records = np.frombuffer(body, dtype=vertex_dtype, count=n_points, offset=offset)
    return np.stack([records[c].astype(np.float64) for c in ("x", "y", "z")], axis=1)


def _read_xyz(path: Path, label: str) -> np.ndarray:
    text = path.read_text(encoding="utf-8", errors="replace")
    rows = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    rows = [r for r in rows if r]
    if not rows:
        raise PointCloudError(f"point cloud {label} is empty (no points)")
    widths = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    if widths.min() < 3:
        line = int(np.argmax(widths < 3))
        raise PointCloudError(
            f"point cloud {label}: every line needs at least 3 columns (x y z); "
            f"data line {line + 1} has {widths[line]}"
        )
    try:
        return np.array([r[:3] for r in rows], dtype=np.float64)
    except ValueError:
        raise PointCloudError(f"point cloud {label}: non-numeric value in XYZ data") from None


def _read_npy(path: Path, label: str) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)  # never unpickle user files
    except ValueError as exc:
        raise PointCloudError(f"point cloud {label}: cannot read NPY ({exc})") from None
    if not isinstance(array, np.ndarray) or not np.issubdtype(array.dtype, np.number):
        raise PointCloudError(f"point cloud {label}: NPY array must be numeric")
    return array.astype(np.float64)


def load_point_cloud(path: str | os.PathLike) -> np.ndarray:
    """Load a raw point cloud as an (n, 3) float64 array (file units, taken as metres).

    Formats, chosen by suffix:
    - ``.ply``: ASCII, binary_little_endian or binary_big_endian; the ``vertex`` element's
      ``x y z`` properties (any scalar type) are read, other properties and elements ignored.
    - ``.xyz`` / ``.txt``: whitespace-separated text, 3 or more columns (x y z first, extra
      columns such as normals or colours ignored), ``#`` comments allowed.
    - ``.npy``: a numeric (n, 3) array; loaded with ``allow_pickle=False``.

    Raises :class:`PointCloudError` (a ``ValueError``) naming the file if it is missing,
    empty, unreadable, has the wrong shape, or holds NaN/infinite values.
    """
    path = Path(path)
    label = f"'{path}'"
    if not path.is_file():
        raise PointCloudError(f"point cloud file {label} does not exist or is not a file")
    if path.stat().st_size == 0:
        raise PointCloudError(f"point cloud file {label} is empty")
    suffix = path.suffix.lower()
    readers = {".ply": _read_ply, ".xyz": _read_xyz, ".txt": _read_xyz, ".npy": _read_npy}
    if suffix not in readers:
        raise PointCloudError(
            f"point cloud file {label}: unsupported suffix {suffix!r} "
            f"(expected one of {', '.join(POINT_CLOUD_SUFFIXES)})"
        )
    try:
        points = readers[suffix](path, label)
    except OSError as exc:
        raise PointCloudError(f"point cloud file {label} cannot be read ({exc})") from None
    return _validated_points(points, label)


# ---------------------------------------------------------------------------- sampling
def sample_count(mesh: TriangleMesh, resolution: float) -> int:
    """Number of points ``sample_surface`` draws: ``max(1, round(area / resolution**2))``."""
    resolution = float(resolution)
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive length in metres, got {resolution}")
    return max(1, int(round(mesh.area / resolution**2)))


def _uniform_on_faces(
    mesh: TriangleMesh, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform points on the surface and the index of the face of each."""
    if not mesh.area > 0:
        raise MeshError(f"mesh {mesh.source!r} has zero area: cannot sample its surface")
    cumulative = np.cumsum(mesh.face_areas)
    # Inverse-CDF face choice: probability proportional to area; zero-area faces never hit.
    face_index = np.searchsorted(cumulative, rng.random(count) * cumulative[-1], side="right")
    face_index = np.minimum(face_index, mesh.n_faces - 1)
    # Uniform barycentric coordinates by the square-root trick (Osada et al. 2002).
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    tri = mesh.triangles[face_index]
    points = (
        (1.0 - r1)[:, None] * tri[:, 0]
        + (r1 * (1.0 - r2))[:, None] * tri[:, 1]
        + (r1 * r2)[:, None] * tri[:, 2]
    )
    return points, face_index


def _poisson_disk_subset(
    points: np.ndarray, min_distance: float, rng: np.random.Generator
) -> np.ndarray:
    """Indices of a maximal subset of ``points`` with pairwise distances >= ``min_distance``.

    Luby's parallel maximal-independent-set algorithm on the conflict graph (pairs closer
    than ``min_distance``, from a k-d tree): each round keeps every live point whose random
    priority beats all its live neighbours, then removes the neighbours of kept points.
    Every round is vectorised; the number of rounds grows like log(n), not like n.
    """
    n = len(points)
    pairs = cKDTree(points).query_pairs(min_distance, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    i, j = pairs[:, 0], pairs[:, 1]
    priority = rng.permutation(n).astype(np.int64)
    alive = np.ones(n, dtype=bool)
    kept = np.zeros(n, dtype=bool)
    while alive.any():
        live_pair = alive[i] & alive[j]
        li, lj = i[live_pair], j[live_pair]
        best_neighbour = np.full(n, -1, dtype=np.int64)
        np.maximum.at(best_neighbour, li, priority[lj])
        np.maximum.at(best_neighbour, lj, priority[li])
        winners = alive & (priority > best_neighbour)
        kept |= winners
        alive &= ~winners
        # Neighbours of winners can no longer be kept.
        knocked_out = np.zeros(n, dtype=bool)
        knocked_out[lj[winners[li]]] = True
        knocked_out[li[winners[lj]]] = True
        alive &= ~knocked_out
    return np.flatnonzero(kept)


def surface_points_with_normals(
    mesh: TriangleMesh,
    resolution: float,
    seed: int | np.random.Generator | None = 0,
    method: str = "area",
    *,
    count: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample points on the surface of ``mesh`` and return them with outward unit normals.

    Parameters
    ----------
    mesh:
        The surface to sample (object frame, metres).
    resolution:
        Target mean spacing in metres; ``n = max(1, round(area / resolution**2))`` points
        (see the module docstring). Ignored for the count if ``count`` is given.
    seed:
        Seed (or ``np.random.Generator``) for ``np.random.default_rng``: equal seeds give
        bit-identical samples.
    method:
        ``"area"``: independent area-weighted uniform samples (may cluster).
        ``"blue_noise"``: Poisson-disk style: ``6 n`` uniform candidates are pruned to a
        maximal subset whose pairwise distances are all at least
        ``BLUE_NOISE_SPACING_FACTOR * resolution`` (0.72 resolution); the count comes out
        close to ``n`` (within a few per cent) but is not exactly ``n``.
    count:
        Exact number of points for ``"area"`` (and the target for ``"blue_noise"``).

    Returns
    -------
    points, normals:
        (k, 3) arrays: positions in metres and the outward unit normal of the face each
        point lies on, both in the mesh frame.
    """
    rng = np.random.default_rng(seed)
    target = sample_count(mesh, resolution) if count is None else int(count)
    if target < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if method == "area":
        points, faces = _uniform_on_faces(mesh, target, rng)
    elif method == "blue_noise":
        candidates, candidate_faces = _uniform_on_faces(mesh, BLUE_NOISE_OVERSAMPLING * target, rng)
        spacing = BLUE_NOISE_SPACING_FACTOR * float(resolution)
        if count is not None:
            spacing = BLUE_NOISE_SPACING_FACTOR * np.sqrt(mesh.area / target)
        keep = _poisson_disk_subset(candidates, spacing, rng)
        points, faces = candidates[keep], candidate_faces[keep]
    else:
        raise ValueError(f"method must be 'area' or 'blue_noise', got {method!r}")
    return points, np.array(mesh.face_normals[faces])


def sample_surface(
    mesh: TriangleMesh,
    resolution: float,
    seed: int | np.random.Generator | None = 0,
    method: str = "area",
    *,
    count: int | None = None,
) -> np.ndarray:
    """Sample an (n, 3) contact-candidate point cloud on ``mesh`` (object frame, metres).

    ``n = max(1, round(area / resolution**2))`` for ``method="area"``; see
    :func:`surface_points_with_normals` for the parameters and the blue-noise variant.
    """
    return surface_points_with_normals(mesh, resolution, seed, method, count=count)[0]


def sharp_edge_points(mesh: TriangleMesh, spacing: float, angle: float = 30.0) -> np.ndarray:
    """Points along the sharp edges of ``mesh``, at most ``spacing`` apart, ends included.

    An edge is sharp where the normals of its two faces differ by more than ``angle``
    degrees (convex or concave). Faces that traverse a shared edge in the same direction
    (an inconsistently oriented mesh) have one normal reversed for the comparison.
    Boundary edges of an open mesh, edges shared by more than two faces and edges of
    zero-area faces are not sampled. Vertices are merged where bit-identical first, so an
    unwelded mesh (an STL) has the same edges as a welded one. The ends of the edges (the
    mesh's corners) appear once.

    Returns:
        (k, 3) points in the mesh frame, m; k = 0 for a mesh without sharp edges (a
        smooth sphere at the default angle).
    """
    from .exact import pseudo_normals

    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be a positive length in metres, got {spacing}")
    angle = float(angle)
    if not 0.0 < angle < 180.0:
        raise ValueError(f"angle must be in (0, 180) degrees, got {angle}")
    vertices, inverse = np.unique(mesh.vertices, axis=0, return_inverse=True)
    welded = TriangleMesh(vertices, inverse.reshape(-1)[mesh.faces], mesh.source).cleaned()
    vertices, faces = welded.vertices, welded.faces
    if not len(faces):
        return np.zeros((0, 3))
    normal, _, _, across, _ = pseudo_normals(vertices, faces)
    tail, head = faces.ravel(), np.roll(faces, -1, axis=1).ravel()  # edge e: corner e -> e + 1
    n = np.int64(len(vertices))
    undirected = np.minimum(tail, head) * n + np.maximum(tail, head)
    _, first, inverse, count = np.unique(undirected, return_index=True, return_inverse=True, return_counts=True)
    # Only edges of exactly two faces are compared (pseudo_normals gives the others their
    # own face "across"). Two faces that traverse their edge the same way (an
    # inconsistently oriented pair) have opposite normals for the same shape.
    manifold = count[inverse] == 2
    consistent = np.isin(head * n + tail, tail * n + head)
    own, other = np.repeat(normal, 3, axis=0), across.reshape(-1, 3)
    cos_between = np.einsum("ij,ij->i", own, other) * np.where(consistent, 1.0, -1.0)
    # A zero-area face has a zero normal: no evidence of an edge.
    defined = (np.einsum("ij,ij->i", own, own) > 0.5) & (np.einsum("ij,ij->i", other, other) > 0.5)
    sharp_edge = manifold & defined & (cos_between < np.cos(np.radians(angle)))
    # One half-edge per undirected edge (the first of its two).
    sharp = first[sharp_edge[first]]
    a, b = vertices[tail[sharp]], vertices[head[sharp]]
    # The 1e-12 keeps an exact multiple of the spacing (0.07 / 0.01 = 7.000000000000001)
    # from getting an extra segment.
    ratio = np.linalg.norm(b - a, axis=1) / spacing
    segments = np.maximum(1, np.ceil(ratio * (1.0 - 1e-12)).astype(np.int64))
    per_edge = segments + 1
    edge = np.repeat(np.arange(len(a)), per_edge)
    step = np.arange(per_edge.sum()) - np.repeat(np.cumsum(per_edge) - per_edge, per_edge)
    t = (step / segments[edge])[:, None]
    # (1 - t) a + t b is a and b exactly at the ends, so shared corners merge exactly.
    points = (1.0 - t) * a[edge] + t * b[edge]
    return np.unique(points, axis=0)
