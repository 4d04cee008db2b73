"""Triangle meshes: an immutable container, loaders (OBJ, STL, OFF, DAE) and an OBJ writer.

Units are metres. Vertices are expressed in the mesh's own (object) frame; faces are
counter-clockwise seen from outside, so face normals ``(b - a) x (c - a)`` point outwards.

Loading back-ends
-----------------
- OBJ and OFF are read by a small numpy parser in this module. Coal's loader (assimp) is
  not used for them because assimp post-processes the data: on the YCB mustard bottle it
  silently drops two faces and one vertex. Our parser keeps every polygon of the file
  (polygons are fan-triangulated), so counts match the file.
- STL (ASCII and binary), DAE and any other format assimp knows go through
  ``coal.MeshLoader``. Assimp welds the per-facet vertices of STL files into a shared
  vertex list, which is what makes an STL mesh watertight by index. For DAE, Coal applies
  the scene's node transforms but ignores ``<unit meter=...>`` and ``<up_axis>`` (checked
  with coal 3.0.3): pass the unit conversion as ``scale``.

Coal 3.0.3 quirk: ``BVHModel.vertices()`` returns all vertices as one array, but the
triangles are exposed only one at a time through ``tri_indices(i)``; the loop that collects
them runs once per load (about 1.5 microseconds per triangle) and never on a hot path.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

__all__ = ["MESH_SUFFIXES", "MeshError", "TriangleMesh", "load_mesh", "save_obj"]

#: File suffixes ``load_mesh`` accepts (lower case). Other suffixes are passed to Coal.
MESH_SUFFIXES = (".obj", ".stl", ".off", ".dae")

PathLike = str | os.PathLike


class MeshError(ValueError):
    """A mesh (or point-cloud) file or array is missing, unreadable or geometrically invalid.

    The message always names the file (or the ``source`` label of an in-memory mesh).
    """


def _label(source: str | None) -> str:
    return f"'{source}'" if source else "<in-memory mesh>"


@dataclass(frozen=True, eq=False)
class TriangleMesh:
    """An immutable triangle mesh.

    Attributes
    ----------
    vertices:
        (n, 3) float64 vertex positions in metres, object frame. Stored read-only.
    faces:
        (m, 3) int64 vertex indices, counter-clockwise seen from outside. Stored read-only.
    source:
        The file the mesh came from (or a descriptive label); used in error messages.

    The constructor validates shapes, finiteness and index ranges and raises
    :class:`MeshError` naming ``source``; it never modifies the data (cleaning happens in
    :func:`load_mesh`). Derived quantities are computed lazily and cached.
    """

    vertices: np.ndarray
    faces: np.ndarray
    source: str | None = None

    def __post_init__(self) -> None:
        label = _label(self.source)
        try:
            vertices = np.array(self.vertices, dtype=np.float64, order="C")
            faces = np.array(self.faces, dtype=np.int64, order="C")
        except (TypeError, ValueError) as exc:
            raise MeshError(
                f"mesh {label}: vertices/faces are not numeric arrays ({exc})"
            ) from None
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise MeshError(f"mesh {label}: vertices must have shape (n, 3), got {vertices.shape}")
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise MeshError(f"mesh {label}: faces must have shape (m, 3), got {faces.shape}")
        if not np.all(np.isfinite(vertices)):
            bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
            raise MeshError(f"mesh {label}: {bad} vertices are NaN or infinite")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise MeshError(
                f"mesh {label}: face indices out of range [0, {len(vertices)}): "
                f"min {faces.min()}, max {faces.max()}"
            )
        vertices.setflags(write=False)
        faces.setflags(write=False)
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)

    # ------------------------------------------------------------------ basic geometry
    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def triangles(self) -> np.ndarray:
        """(m, 3, 3) corner positions of every face, metres."""
        tri = self.vertices[self.faces]
        tri.setflags(write=False)
        return tri

    @cached_property
    def _face_cross(self) -> np.ndarray:
        # (b - a) x (c - a): direction = outward normal, norm = twice the face area.
        tri = self.triangles
        return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) face areas in m^2."""
        areas = 0.5 * np.linalg.norm(self._face_cross, axis=1)
        areas.setflags(write=False)
        return areas

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) outward unit face normals (object frame); zero rows for zero-area faces."""
        cross = self._face_cross
        norm = np.linalg.norm(cross, axis=1, keepdims=True)
        normals = np.divide(cross, norm, out=np.zeros_like(cross), where=norm > 0)
        normals.setflags(write=False)
        return normals

    @cached_property
    def area(self) -> float:
        """Total surface area in m^2."""
        return float(self.face_areas.sum())

    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounding box ``[min, max]`` of the vertices, metres."""
        if self.n_vertices == 0:
            raise MeshError(f"mesh {_label(self.source)} has no vertices: bounds undefined")
        box = np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])
        box.setflags(write=False)
        return box

    @property
    def extents(self) -> np.ndarray:
        """(3,) bounding-box side lengths, metres."""
        return self.bounds[1] - self.bounds[0]

    @cached_property
    def signed_volume(self) -> float:
        """Enclosed volume in m^3 by the divergence theorem (positive for outward faces).

        Meaningful only for a closed mesh; see :func:`stocs_pin.geometry.mass_properties`
        for the full mass properties with checks.
        """
        tri = self.triangles
        return float(np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0)

    # ------------------------------------------------------------------ topology
    def _directed_edge_codes(self) -> tuple[np.ndarray, np.ndarray]:
        f = self.faces
        tails = f.reshape(-1)
        heads = f[:, [1, 2, 0]].reshape(-1)
        n = np.int64(max(self.n_vertices, 1))
        return tails * n + heads, heads * n + tails

    def is_watertight(self) -> bool:
        """True if every edge is shared by exactly two faces with opposite orientation.

        Equivalently: each directed edge ``a -> b`` occurs exactly once and its reverse
        ``b -> a`` also occurs. Faces with a repeated vertex index make the mesh not
        watertight. An empty mesh is not watertight. This is a topological test: it does not
        detect self-intersections, and it does not say whether normals point outwards (a
        positive :attr:`signed_volume` does).
        """
        if self.n_faces == 0:
            return False
        f = self.faces
        if np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
            return False
        codes, reversed_codes = self._directed_edge_codes()
        codes_sorted = np.sort(codes)
        if np.any(codes_sorted[1:] == codes_sorted[:-1]):
            return False
        # Every directed edge unique + every reverse present => each undirected edge is used
        # by exactly two faces, once in each direction.
        position = np.searchsorted(codes_sorted, reversed_codes)
        position = np.minimum(position, len(codes_sorted) - 1)
        return bool(np.all(codes_sorted[position] == reversed_codes))

    def boundary_edge_count(self) -> int:
        """Number of directed edges whose reverse is missing (0 for a watertight mesh)."""
        codes, reversed_codes = self._directed_edge_codes()
        return int(np.count_nonzero(~np.isin(reversed_codes, codes)))

    # ------------------------------------------------------------------ transforms
    def transformed(self, rotation, translation=None) -> TriangleMesh:
        """Return the mesh with vertices ``R v + t`` (a rigid motion; ``R`` a rotation).

        ``rotation`` may also be a ``pin.SE3`` (then ``translation`` must be None). An
        improper orthogonal ``R`` (det -1, a reflection) is accepted and the face winding is
        reversed so the normals keep pointing outwards.
        """
        if hasattr(rotation, "rotation") and hasattr(rotation, "translation"):
            if translation is not None:
                raise ValueError("pass either a pin.SE3 or (rotation, translation), not both")
            rotation, translation = rotation.rotation, rotation.translation
        R = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        t = np.zeros(3) if translation is None else np.asarray(translation, np.float64).reshape(3)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9):
            raise ValueError("rotation must be orthogonal (use scaled() for scaling)")
        faces = self.faces if np.linalg.det(R) > 0 else self.faces[:, ::-1]
        return TriangleMesh(self.vertices @ R.T + t, faces, self.source)

    def scaled(self, scale) -> TriangleMesh:
        """Return the mesh scaled about the object-frame origin (scalar or per-axis (3,)).

        A negative product of the scale factors mirrors the mesh; the winding is then
        reversed so the normals keep pointing outwards. Zero or non-finite factors raise.
        """
        s = _as_scale(scale, self.source)
        faces = self.faces if np.prod(s) > 0 else self.faces[:, ::-1]
        return TriangleMesh(self.vertices * s, faces, self.source)

    def cleaned(self) -> TriangleMesh:
        """Drop index-degenerate faces and unreferenced vertices (both clearly safe).

        Index-degenerate faces (a vertex index repeated) have no area and no proper edge,
        so removing them never opens a hole. Unreferenced vertices carry no surface.
        Geometrically degenerate faces with three distinct indices (collinear corners) are
        *kept*: they share edges with their neighbours, and removing them would open the
        surface. They have zero area, so they get no samples and contribute no volume.
        """
        f = self.faces
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
        f = f[keep]
        used = np.zeros(self.n_vertices, dtype=bool)
        used[f.reshape(-1)] = True
        if keep.all() and used.all():
            return self
        new_index = np.cumsum(used) - 1
        return TriangleMesh(self.vertices[used], new_index[f], self.source)

    def __repr__(self) -> str:
        return (
            f"TriangleMesh({self.n_vertices} vertices, {self.n_faces} faces, "
            f"source={self.source!r})"
        )


# ---------------------------------------------------------------------------- loading
def _as_scale(scale, source: str | None) -> np.ndarray:
    s = np.asarray(scale, dtype=np.float64)
    if s.ndim == 0:
        s = np.full(3, float(s))
    if s.shape != (3,):
        raise MeshError(f"mesh {_label(source)}: scale must be a scalar or (3,), got {s.shape}")
    if not np.all(np.isfinite(s)) or np.any(s == 0):
        raise MeshError(f"mesh {_label(source)}: scale must be finite and non-zero, got {s}")
    return s


def _fan_triangulate(polygons_flat: np.ndarray, sizes: np.ndarray, label: str) -> np.ndarray:
    """Fan-triangulate polygons given as one flat index array and per-polygon sizes."""
    if len(sizes) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if np.any(sizes < 3):
        raise MeshError(f"mesh {label}: a face has fewer than 3 vertices")
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    n_tri = sizes - 2
    total = int(n_tri.sum())
    # For each output triangle: which polygon it comes from and its fan index k = 1..size-2.
    polygon_of_tri = np.repeat(np.arange(len(sizes)), n_tri)
    first_tri_of_polygon = np.concatenate([[0], np.cumsum(n_tri)[:-1]])
    k = np.arange(total) - first_tri_of_polygon[polygon_of_tri] + 1
    base = starts[polygon_of_tri]
    return np.stack(
        [polygons_flat[base], polygons_flat[base + k], polygons_flat[base + k + 1]], axis=1
    )


def _floats(lines: list[str], label: str, what: str) -> np.ndarray:
    """Parse whitespace-separated numbers of many lines in one numpy call."""
    if not lines:
        return np.zeros(0)
    try:
        return np.array(" ".join(lines).split(), dtype=np.float64)
    except ValueError:
        raise MeshError(f"mesh {label}: unreadable {what} (non-numeric value)") from None


def _parse_obj(text: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    lines = [ln.lstrip() for ln in text.splitlines()]
    v_rows = [ln[2:] for ln in lines if ln.startswith("v ") or ln.startswith("v\t")]
    tokens_per_row = np.fromiter(
        (len(r.split()) for r in v_rows), dtype=np.int64, count=len(v_rows)
    )
    if len(v_rows) and np.all(tokens_per_row == tokens_per_row[0]) and tokens_per_row[0] >= 3:
        # Common case: one numpy parse; extra columns (w or vertex colours) are dropped.
        vertices = _floats(v_rows, label, "vertex").reshape(len(v_rows), -1)[:, :3]
    else:
        if len(v_rows) and tokens_per_row.min() < 3:
            raise MeshError(f"mesh {label}: a vertex line has fewer than 3 coordinates")
        vertices = _floats([" ".join(r.split()[:3]) for r in v_rows], label, "vertex")
        vertices = vertices.reshape(-1, 3)

    is_face = [ln.startswith("f ") or ln.startswith("f\t") for ln in lines]
    face_rows = [ln[2:] for ln, face in zip(lines, is_face, strict=True) if face]
    if not face_rows:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    # Keep only the position index of "v/vt/vn" tokens (one regex pass over all faces).
    stripped = re.sub(r"/\S*", "", "\n".join(face_rows)).split("\n")
    sizes = np.fromiter((len(r.split()) for r in stripped), dtype=np.int64, count=len(stripped))
    try:
        flat = np.array(" ".join(stripped).split(), dtype=np.int64)
    except ValueError:
        raise MeshError(f"mesh {label}: unreadable face line (non-integer index)") from None
    if np.any(flat == 0):
        raise MeshError(f"mesh {label}: OBJ face index 0 is invalid (indices start at 1)")
    if np.any(flat < 0):
        # Negative indices are relative to the vertices defined so far in the file.
        is_vertex = np.fromiter(
            (ln.startswith("v ") or ln.startswith("v\t") for ln in lines), dtype=bool
        )
        vertices_before = np.cumsum(is_vertex)[np.flatnonzero(is_face)]
        per_index = np.repeat(vertices_before, sizes)
        flat = np.where(flat < 0, per_index + flat + 1, flat)
    flat = flat - 1
    return vertices, _fan_triangulate(flat, sizes, label)


def _parse_off(text: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    # Strip comments and blank lines; the header may carry the counts on the same line.
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not re.match(r"^[A-Z]*OFF", lines[0]):
        raise MeshError(f"mesh {label}: not an OFF file (missing 'OFF' header)")
    header = lines[0].split()
    body = lines[1:]
    counts = header[1:] if len(header) > 1 else (body.pop(0).split() if body else [])
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshError(f"mesh {label}: OFF header has no vertex/face counts") from None
    if len(body) < n_vertices + n_faces:
        raise MeshError(
            f"mesh {label}: OFF file is truncated ({len(body)} data lines for "
            f"{n_vertices} vertices and {n_faces} faces)"
        )
    v_rows = body[:n_vertices]
    v_split = [r.split()[:3] for r in v_rows]
    if any(len(r) < 3 for r in v_split):
        raise MeshError(f"mesh {label}: an OFF vertex line has fewer than 3 coordinates")
    vertices = _floats([" ".join(r) for r in v_split], label, "vertex").reshape(-1, 3)
    # Face lines are "k i_1 ... i_k [colour...]": split all tokens at once, then pick the k
    # indices after each line's leading count with index arithmetic (no per-face loop).
    if n_faces == 0:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    f_rows = body[n_vertices : n_vertices + n_faces]
    token_array = np.array(" ".join(f_rows).split(), dtype=object)
    tokens_per_row = np.fromiter((len(r.split()) for r in f_rows), dtype=np.int64, count=n_faces)
    row_starts = np.concatenate([[0], np.cumsum(tokens_per_row)[:-1]]).astype(np.int64)
    try:
        sizes = token_array[row_starts].astype(np.int64)
    except (ValueError, TypeError):
        raise MeshError(f"mesh {label}: unreadable OFF face line (bad vertex count)") from None
    if np.any(sizes < 0) or np.any(sizes + 1 > tokens_per_row):
        raise MeshError(f"mesh {label}: an OFF face line lists fewer indices than its count")
    row_of_index = np.repeat(np.arange(n_faces), sizes)
    offset = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
    try:
        flat = token_array[row_starts[row_of_index] + 1 + offset].astype(np.int64)
    except (ValueError, TypeError):
        raise MeshError(f"mesh {label}: unreadable OFF face line (non-integer index)") from None
    return vertices, _fan_triangulate(flat, sizes, label)


def _load_with_coal(path: Path, label: str) -> tuple[np.ndarray, np.ndarray]:
    import coal  # imported lazily: the numpy parsers do not need it

    try:
        bvh = coal.MeshLoader().load(str(path), np.ones(3))
    except Exception as exc:  # Coal raises ValueError (assimp's message) or RuntimeError
        message = " ".join(str(exc).split())
        # Keep assimp's own words, not the C++ source location Coal prefixes them with.
        message = message.split("message: ", 1)[-1]
        raise MeshError(f"mesh {label}: Coal/assimp could not load it ({message})") from None
    vertices = np.array(bvh.vertices(), dtype=np.float64).reshape(-1, 3)
    n_tris = int(bvh.num_tris)
    # Coal 3.0.3 exposes triangles one at a time only (see module docstring).
    tri_indices = bvh.tri_indices
    faces = np.fromiter(
        (index for i in range(n_tris) for index in _triangle_tuple(tri_indices(i))),
        dtype=np.int64,
        count=3 * n_tris,
    ).reshape(n_tris, 3)
    return vertices, faces


def _triangle_tuple(triangle) -> tuple[int, int, int]:
    return triangle[0], triangle[1], triangle[2]


def load_mesh(
    path: PathLike,
    scale: float | np.ndarray = 1.0,
    *,
    backend: str = "auto",
    clean: bool = True,
) -> TriangleMesh:
    """Load a triangle mesh from OBJ, STL (ASCII or binary), OFF or DAE, scaled.

    Parameters
    ----------
    path:
        Mesh file. Units in the file are taken as metres before scaling.
    scale:
        Scalar or per-axis (3,) factor applied to the file's coordinates (about the file's
        origin). A mirroring scale (negative product) reverses the winding.
    backend:
        ``"auto"`` (numpy parser for OBJ/OFF, Coal for everything else), ``"numpy"`` or
        ``"coal"`` to force one.
    clean:
        Drop index-degenerate faces (a repeated vertex index) and vertices no face uses; see
        :meth:`TriangleMesh.cleaned`. Zero-area faces with distinct indices are kept, since
        removing them would open a closed surface. Coincident vertices are not merged (STL
        files are welded by assimp).

    Raises
    ------
    MeshError
        If the file is missing, empty or unreadable, has NaN/infinite vertices, out-of-range
        face indices, no faces, or zero total area. The message names the file.
    """
    path = Path(path)
    label = str(path)
    if not path.is_file():
        raise MeshError(f"mesh file '{label}' does not exist or is not a file")
    if path.stat().st_size == 0:
        raise MeshError(f"mesh file '{label}' is empty")
    suffix = path.suffix.lower()
    if backend not in ("auto", "numpy", "coal"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'coal', got {backend!r}")
    use_numpy = backend == "numpy" or (backend == "auto" and suffix in (".obj", ".off"))
    if use_numpy:
        if suffix not in (".obj", ".off"):
            raise MeshError(f"mesh '{label}': the numpy backend reads only OBJ and OFF files")
        try:
            text = path.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            raise MeshError(f"mesh file '{label}' cannot be read ({exc})") from None
        parser = _parse_obj if suffix == ".obj" else _parse_off
        vertices, faces = parser(text, f"'{label}'")
    else:
        vertices, faces = _load_with_coal(path, f"'{label}'")

    if len(vertices) == 0 or len(faces) == 0:
        raise MeshError(f"mesh '{label}' has no {'vertices' if len(vertices) == 0 else 'faces'}")
    mesh = TriangleMesh(vertices, faces, label)  # validates NaN and index range
    if clean:
        mesh = mesh.cleaned()
    s = _as_scale(scale, label)
    if not np.all(s == 1.0):
        mesh = mesh.scaled(s)
    if not mesh.area > 0.0:
        raise MeshError(f"mesh '{label}' has zero total surface area")
    return mesh


# ---------------------------------------------------------------------------- writing
def save_obj(mesh: TriangleMesh, path: PathLike, header: str | None = None) -> None:
    """Write ``mesh`` as a plain OBJ (``v`` and ``f`` lines only), byte-for-byte deterministic.

    Coordinates are written with 9 significant digits (sub-micrometre for objects under
    1 km); ``header`` lines become ``#`` comments at the top.
    """
    lines: list[str] = []
    if header:
        lines += [f"# {ln}".rstrip() for ln in header.splitlines()]
    lines.append(f"# {mesh.n_vertices} vertices, {mesh.n_faces} faces, units: metres")
    # %.9g of -0.0 prints "-0": normalise so equal geometry gives equal bytes.
    vertices = np.where(mesh.vertices == 0.0, 0.0, mesh.vertices)
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices.tolist()]
    lines += [f"f {a} {b} {c}" for a, b, c in (mesh.faces + 1).tolist()]
    Path(path).write_text("\n".join(lines) + "\n", encoding="ascii")
