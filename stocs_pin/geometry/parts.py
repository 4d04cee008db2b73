"""Contact parts of ONE environment mesh: connected components or near-convex patches.

A scanned scene is often a single mesh file: a floor and a wall fused at a concave edge,
or a table with a box lying on it. As one part, its exact distance picks the nearer face,
and a box edge in the concave corner gets one contact. Split into parts, a point within
``StocsOptions.second_contact_reach`` of several parts gets one contact (distance, force,
pyramid, complementarity) per part (:attr:`SignedDistanceField.contact_parts`).

Modes (``parts = ...`` in a task's mesh ``[[environment]]`` table, :class:`PartsMode`):

==============  =========================================================================
``single``      the mesh is one part (default)
``components``  one part per connected component (faces sharing a vertex), each baked
                as its own :class:`~stocs_pin.geometry.grid.GridSDF` with exact distances
                attached; the environment is their :class:`~stocs_pin.geometry.sdf.Union`
``convex``      the mesh's faces are split into near-convex patches by an approximate
                convex decomposition (CoACD); each patch is a :class:`MeshPatch`
==============  =========================================================================

Why patches and not CoACD's convex hulls: the hulls CoACD returns are not the mesh. On the
built-in ``wall.obj`` (floor z = 0, wall from y = 0.6) its cut lies at z = 1.2e-4 m instead
of 0 and the floor hull's top tilts from -5e-6 to +9.3e-5 m (``tools/bench_parts.py``):
0.1 mm, twice the loaded-gap tolerance of the independent check. The hulls' cut faces,
inside the solid, are no contact surfaces either. So CoACD only *labels* the mesh's faces
(each face goes to the hull its centroid is deepest in), and a part is the patch of the
mesh's own faces with that label: distances are exact to the real surface, and the min over
the patches is the exact distance to the whole mesh (every face is in a patch).

The environment field of a convex-split mesh is a :class:`MeshPartition`: the whole mesh's
baked grid (with exact distances) answers every query, the oracle's broad phase, the
whole-cloud penetration test and ``evaluate_exact``; only ``contact_parts`` are the patches,
which the inner problem asks for its index points (a few hundred).

The decomposition takes 0.3 s to seconds; it is cached on disk next to the grid cache
(``coacd_<hash>.npz``, keyed by a SHA-256 of the mesh's vertex and face bytes, the CoACD
settings, the CoACD version and :data:`DECOMPOSITION_VERSION`; written atomically, no
pickle).
"""

from __future__ import annotations

import enum
import hashlib
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fileio import atomic_write
from .sdf import SignedDistanceField, as_points

__all__ = [
    "DECOMPOSITION_VERSION",
    "ConvexDecomposition",
    "MeshPartition",
    "MeshPatch",
    "PartsMode",
    "PartsOptions",
    "component_labels",
    "convex_decomposition",
    "patch_labels",
]

#: Bump whenever the cached decomposition's content changes: old entries are then ignored.
DECOMPOSITION_VERSION = 1


class PartsMode(enum.Enum):
    """How one environment mesh is split into contact parts (see the module docstring)."""

    SINGLE = "single"  #: the mesh is one part
    COMPONENTS = "components"  #: one part per connected component (shared vertices)
    CONVEX = "convex"  #: one part per near-convex patch (CoACD labels the faces)


@dataclass(frozen=True)
class PartsOptions:
    """Settings of the split of one environment mesh into contact parts.

    Attributes:
        mode: :class:`PartsMode` (or its string value); default ``SINGLE``.
        threshold: CoACD's concavity threshold (``convex`` only), in (0, 1], relative to
            the mesh's size; smaller gives more, smaller pieces. Default 0.05 (CoACD's).
        seed: CoACD's random seed (``convex`` only), int >= 0; default 0 (deterministic).
    """

    mode: PartsMode = PartsMode.SINGLE
    threshold: float = 0.05
    seed: int = 0

    def __post_init__(self):
        try:
            object.__setattr__(self, "mode", PartsMode(self.mode))
        except ValueError:
            allowed = ", ".join(repr(m.value) for m in PartsMode)
            raise ValueError(f"mode must be one of {allowed}, got {self.mode!r}") from None
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, (int, float)) \
                or not (0.0 < float(self.threshold) <= 1.0):
            raise ValueError(f"threshold must be a number in (0, 1], got {self.threshold!r}")
        object.__setattr__(self, "threshold", float(self.threshold))
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")


# =========================================================================== components
def component_labels(faces: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """(m,) connected-component label of each face, faces being connected when they share
    a vertex (bipartite face-vertex graph, ``scipy.sparse.csgraph.connected_components``).
    Labels are 0..k-1 in order of each component's first face."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    m = len(faces)
    n = int(faces.max()) + 1 if n_vertices is None else int(n_vertices)
    rows = np.repeat(np.arange(m), 3)
    graph = coo_matrix((np.ones(3 * m), (rows, m + faces.reshape(-1))), shape=(m + n, m + n))
    _, labels = connected_components(graph, directed=False)
    labels = labels[:m]
    # Renumber by first appearance, so that the file's face order fixes the part order.
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse]


def submesh(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray, source: str):
    """The :class:`~stocs_pin.geometry.mesh.TriangleMesh` of the faces ``keep`` (a boolean
    mask), with only the vertices they use."""
    from .mesh import TriangleMesh

    f = np.asarray(faces)[keep]
    used, inverse = np.unique(f.reshape(-1), return_inverse=True)
    return TriangleMesh(np.asarray(vertices)[used], inverse.reshape(-1, 3), source=source)


# =========================================================================== CoACD
@dataclass(frozen=True)
class ConvexDecomposition:
    """CoACD's pieces of a mesh (world frame, m): each a closed convex hull mesh.

    Attributes:
        pieces: tuple of ``(vertices (n_k, 3), faces (m_k, 3))``.
        seconds: wall time of the decomposition (of the original run for a cache hit).
        from_cache: whether it was read from the disk cache.
        cache_path: the cache file, or None.
    """

    pieces: tuple[tuple[np.ndarray, np.ndarray], ...]
    seconds: float
    from_cache: bool = False
    cache_path: str | None = None


def _coacd():
    try:
        import coacd
    except ImportError as exc:  # pragma: no cover - coacd is a dependency
        raise ValueError(f"parts = 'convex' needs the coacd package (pip install coacd): {exc}") from None
    return coacd


def _decomposition_key(vertices, faces, options: PartsOptions, coacd_version: str) -> str:
    digest = hashlib.sha256()
    digest.update(f"stocs_pin.coacd v{DECOMPOSITION_VERSION} coacd {coacd_version}\n".encode())
    for arr in (np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)):
        digest.update(str(arr.shape).encode())
        digest.update(arr.tobytes())
    digest.update(np.array([options.threshold, options.seed], dtype=np.float64).tobytes())
    return digest.hexdigest()


def convex_decomposition(vertices, faces, options: PartsOptions, *, source: str = "<mesh>",
                         cache_dir: str | os.PathLike | None = None,
                         use_cache: bool = True) -> ConvexDecomposition:
    """Run CoACD (``coacd.run_coacd(coacd.Mesh(vertices, faces), threshold=..., seed=...)``)
    on a mesh, or read its result from the disk cache (see the module docstring)."""
    import time
    from importlib.metadata import PackageNotFoundError, version

    from .grid import cache_file

    coacd = _coacd()
    try:
        coacd_version = version("coacd")
    except PackageNotFoundError:  # pragma: no cover
        coacd_version = "unknown"
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    key = _decomposition_key(V, F, options, coacd_version)
    path = None
    if use_cache:
        path = cache_file("coacd", key, cache_dir)
        hit = _read_decomposition(path, key)
        if hit is not None:
            return hit
    start = time.perf_counter()
    coacd.set_log_level("error")
    try:
        raw = coacd.run_coacd(coacd.Mesh(V, F.astype(np.int32)), threshold=options.threshold,
                              seed=int(options.seed))
    except Exception as exc:  # the C++ library reports failures as exceptions of its own
        raise ValueError(f"mesh '{source}': CoACD failed ({type(exc).__name__}: {exc})") from None
    pieces = tuple((np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in raw if len(f))
    if not pieces:
        raise ValueError(f"mesh '{source}': CoACD returned no pieces")
    result = ConvexDecomposition(pieces, time.perf_counter() - start, False,
                                 str(path) if path else None)
    if path is not None:
        arrays = {
            "key": np.array(key),
            "version": np.array(DECOMPOSITION_VERSION),
            "seconds": np.array(result.seconds),
            "vertex_counts": np.array([len(v) for v, _ in pieces], dtype=np.int64),
            "face_counts": np.array([len(f) for _, f in pieces], dtype=np.int64),
            "vertices": np.concatenate([v for v, _ in pieces]),
            "faces": np.concatenate([f for _, f in pieces]),
        }
        try:
            atomic_write(path, lambda handle: np.savez(handle, **arrays))
        except OSError as exc:
            warnings.warn(f"convex decomposition: could not write the cache file '{path}' ({exc})",
                          stacklevel=2)
            result = ConvexDecomposition(pieces, result.seconds)
    return result


def _read_decomposition(path: Path, key: str) -> ConvexDecomposition | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or int(data["version"]) != DECOMPOSITION_VERSION:
                return None
            vc, fc = data["vertex_counts"], data["face_counts"]
            vs = np.split(data["vertices"], np.cumsum(vc)[:-1])
            fs = np.split(data["faces"], np.cumsum(fc)[:-1])
            return ConvexDecomposition(tuple(zip(vs, fs)), float(data["seconds"]), True, str(path))
    except (OSError, ValueError, KeyError, EOFError) as exc:
        warnings.warn(f"convex decomposition: ignoring unreadable cache file '{path}' ({exc})",
                      stacklevel=3)
        return None


def _hull_planes(vertices: np.ndarray) -> np.ndarray:
    """(k, 4) outward unit planes ``n . x + d <= 0`` of the convex hull of ``vertices``."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(vertices).equations
    except (QhullError, ValueError):  # a flat piece: no volume, no planes to sort faces by
        return np.zeros((0, 4))


def patch_labels(vertices: np.ndarray, faces: np.ndarray, pieces) -> np.ndarray:
    """(m,) piece index of each face: the convex piece its centroid lies deepest in (the
    largest plane-based depth ``-max_j (n_j . c + d_j)``; ties to the first piece)."""
    tri = np.asarray(vertices)[np.asarray(faces)]
    centroid = tri.mean(axis=1)
    depth = np.full((len(pieces), len(centroid)), -np.inf)
    for k, (v, _) in enumerate(pieces):  # a handful of pieces, each vectorised over faces
        planes = _hull_planes(v)
        if len(planes):
            depth[k] = -(centroid @ planes[:, :3].T + planes[:, 3]).max(axis=1)
    return depth.argmax(axis=0)


# =========================================================================== fields
class MeshPatch(SignedDistanceField):
    """Signed distance to a patch (a subset of the faces) of a closed environment mesh.

    ``|phi|`` is the exact distance to the patch's faces (Coal, through
    :class:`~stocs_pin.geometry.exact.MeshDistance`), so it is exact to the real surface
    the patch covers and >= the whole mesh's distance, with equality on the patch that
    holds the nearest point: the min over all patches of a mesh is its exact distance.
    The sign is + where the whole mesh's exact signed distance is > 0 (outside the solid);
    inside the solid it is that of the nearest patch feature's angle-weighted
    pseudo-normal, so that a point inside the wall is *outside* the floor patch (no sign
    jump across the wall's surface). Inside the solid the value is measured to this patch
    only, and under another patch's footprint (a point inside the floor, under the wall)
    the sign can be either: only the whole mesh's depth is meaningful there. The gradient is the direction from the nearest patch
    point, blended near the surface into the feature normal as in ``MeshDistance.signed``;
    a patch's boundary edges (where it meets another patch, e.g. the foot of a wall) are
    not rounded, so the floor keeps +z and the wall its own normal there.

    ``evaluate``, ``distance`` and ``evaluate_exact`` are the same exact query (two Coal
    queries per point, the patch's and the whole mesh's, ~12 us per point together): a
    part is only asked about index points.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, whole, label: str = "patch"):
        from .exact import MeshDistance

        self.distance_to_patch = MeshDistance(vertices, faces)
        self.whole = whole  # the whole mesh's GridSDF: sign far outside
        self.label = label
        self.resolution = float(getattr(whole, "resolution", 0.0))
        self.hessian_step = 1e-6

    def evaluate(self, points, face_normals: bool = False):
        p = as_points(points)
        if not len(p):
            return np.zeros(0), np.zeros((0, 3))
        # Outside the whole mesh (its exact signed distance) the sign is +; inside it comes
        # from the patch's own pseudo-normals (grid gradient zero: no re-orientation).
        outside = self.whole.evaluate_exact(p)[0] > 0.0
        forced = np.where(outside, 1.0, 0.0)
        return self.distance_to_patch.signed(p, forced, np.zeros_like(p), 0.5, face_normals)

    def evaluate_exact(self, points, face_normals: bool = False):
        return self.evaluate(points, face_normals)

    @property
    def smoothed_normals(self) -> bool:
        return True

    def distance(self, points):
        return self.evaluate(points)[0]

    def __repr__(self) -> str:
        return f"MeshPatch({self.label!r}, {len(self.distance_to_patch.faces)} faces)"


class MeshPartition(SignedDistanceField):
    """One environment mesh answered as a whole, with contact parts of its own.

    ``evaluate``, ``distance``, ``evaluate_exact``, ``hessian``, ``lipschitz`` and
    ``resolution`` are the ``whole`` field's (a baked grid with exact distances attached);
    :attr:`contact_parts` are ``parts`` (e.g. :class:`MeshPatch` es whose min is the whole
    mesh's distance).
    """

    def __init__(self, whole: SignedDistanceField, parts, label: str = "mesh"):
        parts = tuple(parts)
        if not parts or not all(isinstance(q, SignedDistanceField) for q in parts):
            raise ValueError(f"MeshPartition '{label}' needs one or more SignedDistanceField parts")
        self.whole = whole
        self.parts = parts
        self.label = label
        self.resolution = float(getattr(whole, "resolution", 0.0))
        self.reliable_depth = whole.reliable_depth
        self.hessian_step = whole.hessian_step

    def evaluate(self, points):
        return self.whole.evaluate(points)

    def distance(self, points):
        return self.whole.distance(points)

    def evaluate_exact(self, points, face_normals: bool = False):
        return self.whole.evaluate_exact(points, face_normals)

    @property
    def smoothed_normals(self) -> bool:
        return self.whole.smoothed_normals or any(part.smoothed_normals for part in self.parts)

    def hessian(self, points):
        return self.whole.hessian(points)

    @property
    def lipschitz(self) -> float:
        return self.whole.lipschitz

    @property
    def contact_parts(self):
        return self.parts

    def __repr__(self) -> str:
        return f"MeshPartition({self.label!r}, {len(self.parts)} parts)"


# =========================================================================== building
@dataclass(frozen=True)
class PartsInfo:
    """What a split produced: the mode, the part count, face counts per part, and for
    ``convex`` the decomposition (CoACD pieces, seconds, cache hit)."""

    mode: PartsMode
    n_parts: int
    faces_per_part: tuple[int, ...]
    decomposition: ConvexDecomposition | None = None


def mesh_environment(mesh, resolution: float, options: PartsOptions, *, margin=None, bounds=None,
                     cache_dir=None, use_cache: bool = True):
    """``(field, PartsInfo)`` of a world-frame environment ``mesh`` split as ``options`` say.

    ``single``: the mesh's :class:`~stocs_pin.geometry.grid.GridSDF` (exact distances
    attached). ``components``: a :class:`~stocs_pin.geometry.sdf.Union` of one such grid
    per connected component (a single component: the plain grid). ``convex``: a
    :class:`MeshPartition` of the whole mesh's grid and one :class:`MeshPatch` per CoACD
    piece that received faces (a single patch: the plain grid). Raises ``ValueError``.
    """
    from .grid import GridSDF, _orient_parts, _weld
    from .sdf import Union

    source = str(getattr(mesh, "source", None) or "<mesh>")

    def bake(m):
        grid = GridSDF.from_mesh(m, resolution, margin=margin, bounds=bounds, cache_dir=cache_dir,
                                 use_cache=use_cache)
        return grid.attach_mesh(m.vertices, m.faces)

    if options.mode is PartsMode.SINGLE:
        return bake(mesh), PartsInfo(options.mode, 1, (len(mesh.faces),))
    if options.mode is PartsMode.COMPONENTS:
        labels = component_labels(mesh.faces, len(mesh.vertices))
        k = int(labels.max()) + 1
        if k == 1:
            return bake(mesh), PartsInfo(options.mode, 1, (len(mesh.faces),))
        grids = [bake(submesh(mesh.vertices, mesh.faces, labels == j, f"{source} component {j}"))
                 for j in range(k)]  # a handful of components
        counts = tuple(int(c) for c in np.bincount(labels, minlength=k))
        return Union(grids), PartsInfo(options.mode, k, counts)
    # convex
    whole = bake(mesh)
    vertices, faces = _weld(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    faces, _ = _orient_parts(vertices, faces)  # outward faces: the patches' pseudo-normals
    decomposition = convex_decomposition(vertices, faces, options, source=source,
                                         cache_dir=cache_dir, use_cache=use_cache)
    labels = patch_labels(vertices, faces, decomposition.pieces)
    used = np.unique(labels)
    if len(used) == 1:
        return whole, PartsInfo(options.mode, 1, (len(faces),), decomposition)
    patches = [MeshPatch(vertices, faces[labels == j], whole, f"{source} piece {j}") for j in used]
    counts = tuple(int(np.count_nonzero(labels == j)) for j in used)
    return MeshPartition(whole, patches, source), PartsInfo(options.mode, len(used), counts, decomposition)
