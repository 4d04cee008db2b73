"""Grid signed distance fields: a triangle mesh baked onto a regular grid, read by
trilinear interpolation with its exact (analytic) gradient, and cached on disk.

Grid layout
-----------
Node ``(i, j, k)`` sits at ``origin + h (i, j, k)`` (world frame, metres), ``0 <= i < nx``
etc.; ``values[i, j, k]`` is the signed distance there (negative inside the mesh).

Reading (:meth:`GridSDF.evaluate`)
----------------------------------
Inside the grid box ``[origin, upper]``: trilinear interpolation of the 8 corners of the
cell holding ``p``, and the exact derivative of that interpolant (piecewise multilinear,
so its gradient is discontinuous across cell faces; on a face the cell with the lower index
is used). Outside the box, with ``c`` the point clamped to the box, ``delta = |p - c|``
and ``f = phi_grid(c)``:

- ``f >= 0``: ``phi = sqrt(f^2 + delta^2)``: the distance to the surface point below ``c``
  when the nearest surface is "behind" the box face; it is >= ``f`` and >= ``delta``, so the
  sign is right (the mesh lies inside the box);
- ``f < 0`` (only when the grid was clipped through the solid): ``phi = f + delta``,
  continuous with the first branch at ``f = 0``; points far beyond a clipped face thus
  become "outside" -- clip generously.

Both are continuous across the box surface, and their gradient norm is bounded (see
:attr:`GridSDF.lipschitz`).

Baking (:meth:`GridSDF.from_mesh`)
----------------------------------
Unsigned distance ``d`` at every node, with ``B = band_cells * h``:

1. *Exact band* ``d <= B``. Triangles are split at their longest edge until every piece has
   radius ``R <= h`` (centroid to corner), and the piece centroids go into a k-d tree. A
   node's candidates are the triangles of its k nearest centroids; the exact
   point-triangle distance (Ericson, *Real-Time Collision Detection* 5.1.5, vectorised)
   gives ``u >= d``. No other triangle is closer than ``r_k - R`` (``r_k`` the k-th
   centroid distance), so ``u`` is *certified* exact when ``u <= r_k - R``. Band nodes
   that are not certified are retried with more neighbours and then with every centroid
   within ``u + R``, which is exact by the same argument: every band value is exact (to
   rounding). The band is located first by a Euclidean distance transform (EDT) from the
   nodes nearest to the centroids, so the k-d tree is only asked near the surface (where
   it is fast).
2. *Beyond the band* (``d > B``): each node starts from the triangle of its nearest exact
   band node (EDT with indices), then ``sweeps`` passes let every node try the 3 faces
   across the edges of its current triangle (a descent over the mesh) and the current
   triangles of its 6 grid neighbours (closest-triangle propagation as in Bridson's
   ``makelevelset3``). Each value is an exact distance to some triangle, hence an upper
   bound ``>= d``; it differs from ``d`` only where a node's true closest triangle was
   never propagated to it (near the medial axis). Measured: at most 7e-5 m (0.015 h) over
   1,500 random nodes of the fractal at 5 mm, 0 on the sofa (``tools/bench_geometry.py
   --check``); the tests bound it by 0.05 h on a fine icosphere.

Sign: signed ray crossings along the three axes in both directions (6 rays per node),
accumulated per grid column with a cumulative sum. Each projected edge is evaluated
once in a canonical orientation (lower vertex index first) with a symbolic perturbation
of the ray for exact ties, so a ray through an edge or vertex is counted exactly once: on
a watertight mesh every ray returns the exact winding number and the sign is exact
(overlapping closed parts count as inside). On an open mesh the six winding numbers can
differ, so an open mesh is first *closed*: every boundary loop gets a fan of triangles
about its centroid, and the grid holds the signed distance of the closed mesh (distances
and sign alike, so ``phi`` stays continuous and 1-Lipschitz); a warning names the file.
Meshes made of parts whose holes are covered by touching parts (the paper's sofa) come
out as the solid union; a genuinely open part (the shelf's bottom board, a tray without a
top) becomes the solid its caps close. Every connected part with negative volume is
flipped first (with a warning): the sofa's legs are inside-out in the file.
The node is inside when the mean of its 6 winding numbers exceeds 1/2.

Cache
-----
``from_mesh`` stores the baked grid as ``.npz`` (no pickle) under ``cache_dir`` (default
``$STOCS_PIN_CACHE`` or ``~/.cache/stocs_pin``), keyed by a SHA-256 of the mesh's vertex and
face bytes, the transform, the resolution, every bake option and :data:`BAKE_VERSION`;
written atomically (temporary file + ``os.replace``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..fileio import atomic_write
from .sdf import SignedDistanceField, as_points

__all__ = [
    "BAKE_VERSION",
    "GridBakeInfo",
    "GridSDF",
    "default_cache_dir",
    "point_triangle_distance_squared",
]

#: Bump whenever baking changes the values it produces: old cache entries are then ignored.
#: 2: pieces of 2 cells (below): the same values within the exact band, propagated values
#: beyond it up to 0.23 mm apart at a few hundred nodes.
BAKE_VERSION = 2

#: Pairs (node, triangle) processed per chunk while baking (bounds the memory to ~1 GB).
_CHUNK_PAIRS = 1 << 22
#: Points per chunk when evaluating a grid (keeps the temporaries in the L2 cache).
_EVAL_CHUNK = 16384
#: Triangles are split into pieces of at most this radius (in cells) for the k-d tree.
#: Fewer, larger pieces make the k-d tree smaller and its queries cheaper; the band stays
#: exact (its candidate bound accounts for the radius). Bakes at 5 mm, 2 against 1 cell,
#: alone on this machine: wall.obj 21.4 against 30.9 s, corner.obj 23.2 / 30.5, step.obj
#: 16.4 / 20.8, curve.obj 25.5 / 30.1, bowl.obj 40.8 / 42.7, the paper's sofa 22.5 / 26.5
#: and fractal 40.6 / 39.7 s; 4 cells gave wall.obj no more (21.6 s).
_PIECE_RADIUS_CELLS = 2.0
#: Nearest piece centres tried for band nodes not certified by the first 8.
_K_RETRY = 32


def default_cache_dir() -> Path:
    """``$STOCS_PIN_CACHE`` if set, else ``~/.cache/stocs_pin``."""
    env = os.environ.get("STOCS_PIN_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "stocs_pin"


def cache_file(prefix: str, key: str, cache_dir=None) -> Path:
    """The ``.npz`` cache file of content hash ``key`` for ``prefix`` (``grid_sdf``,
    ``coacd``, ...) in ``cache_dir`` (default :func:`default_cache_dir`)."""
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    return folder / f"{prefix}_{key[:40]}.npz"


@dataclass(frozen=True)
class GridBakeInfo:
    """How a :class:`GridSDF` was made (all lengths in metres).

    Attributes
    ----------
    source: file or label of the mesh.
    watertight: whether the (vertex-welded) input mesh is closed and manifold.
    band: exact-distance band ``B``; nodes with ``|phi| <= band`` are exact.
    bake_seconds: wall time of the bake (of the original bake for a cache hit).
    capped_holes: boundary loops closed by a fan before baking (open meshes).
    flipped_parts: connected parts flipped because their volume was negative.
    from_cache: True if loaded from the disk cache.
    cache_path: the cache file (None if caching was off or failed).
    """

    source: str
    watertight: bool
    band: float
    bake_seconds: float
    capped_holes: int = 0
    flipped_parts: int = 0
    from_cache: bool = False
    cache_path: str | None = None


# =========================================================================== GridSDF
class GridSDF(SignedDistanceField):
    """A signed distance sampled on a regular grid, read by trilinear interpolation.

    Parameters
    ----------
    values:
        (nx, ny, nz) signed distances at the nodes, metres; every ``n >= 2``, finite.
    origin:
        (3,) world position of node (0, 0, 0), metres.
    resolution:
        Node spacing ``h`` in metres (> 0).
    info:
        Optional :class:`GridBakeInfo` describing where the values came from.
    """

    def __init__(self, values, origin, resolution: float, info: GridBakeInfo | None = None):
        vals = np.array(values, dtype=np.float64, order="C")
        if vals.ndim != 3 or min(vals.shape) < 2:
            raise ValueError(
                f"GridSDF values must be a 3-D array with every size >= 2, got shape {vals.shape}"
            )
        if not np.all(np.isfinite(vals)):
            raise ValueError(
                f"GridSDF values contain {np.count_nonzero(~np.isfinite(vals))} NaN/inf entries"
            )
        origin = np.asarray(origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"GridSDF origin must be a finite (3,) vector, got {origin}")
        h = float(resolution)
        if not np.isfinite(h) or h <= 0.0:
            raise ValueError(f"GridSDF resolution must be finite and > 0, got {resolution!r}")
        vals.setflags(write=False)
        self._values = vals
        self._flat = vals.reshape(-1)
        self.origin = origin
        self.resolution = h
        # Differences well inside one cell: the interpolant's gradient jumps across cells.
        self.hessian_step = 1e-3 * h
        self.shape = tuple(int(n) for n in vals.shape)
        self.upper = origin + h * (np.array(self.shape) - 1)
        self._strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.intp)
        self.info = info
        self._lipschitz = _grid_lipschitz(vals, h)
        self.exact = None  # MeshDistance of the baked mesh, set by attach_mesh()

    def attach_mesh(self, vertices, faces) -> GridSDF:
        """Give :meth:`evaluate_exact` the mesh this grid was baked from (world frame).

        Returns self. Without it, :meth:`evaluate_exact` is the interpolation.
        """
        from .exact import MeshDistance

        self.exact = MeshDistance(vertices, faces)
        return self

    def evaluate_exact(self, points, face_normals: bool = False):
        """Exact signed distance to the attached mesh (:mod:`stocs_pin.geometry.exact`),
        with the grid as sign oracle away from the surface; the interpolation if no mesh
        is attached or beyond the grid's box (where the bake's extrapolation applies).
        ``face_normals``: near the surface the gradient is the nearest face's normal, not
        the smoothed contact normal (:meth:`~stocs_pin.geometry.exact.MeshDistance.signed`)."""
        p = as_points(points)
        phi, grad = self._interpolate(p, True)
        if self.exact is None or not len(p):
            return phi, grad
        inside_box = np.all((p >= self.origin) & (p <= self.upper), axis=1)
        if not inside_box.any():
            return phi, grad
        rows = np.flatnonzero(inside_box)
        sure = 2.0 * np.sqrt(3.0) * self.resolution
        ephi, egrad = self.exact.signed(p[rows], phi[rows], grad[rows], sure, face_normals)
        phi, grad = phi.copy(), grad.copy()
        phi[rows], grad[rows] = ephi, egrad
        return phi, grad

    # ------------------------------------------------------------------ properties
    @property
    def smoothed_normals(self) -> bool:
        """True with a mesh attached (:meth:`evaluate_exact` answers with its contact normals)."""
        return self.exact is not None

    @property
    def values(self) -> np.ndarray:
        """(nx, ny, nz) read-only node values, metres."""
        return self._values

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) grid box ``[origin, upper]``, metres."""
        return np.stack([self.origin, self.upper])

    def node_positions(self) -> np.ndarray:
        """(nx*ny*nz, 3) world positions of all nodes, in ``values.reshape(-1)`` order."""
        axes = [self.origin[a] + self.resolution * np.arange(n) for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    @property
    def lipschitz(self) -> float:
        """A true upper bound of ``|grad phi|`` over R^3 (interpolant and extrapolation).

        Inside a cell, ``d phi / dx`` is a convex combination of the 4 x-edge differences
        of the cell divided by ``h`` (same for y, z), so ``|grad| <= |(mx, my, mz)| / h``
        with ``m_a`` the largest ``|difference|`` along the cell's a-edges; the bound is the
        largest over cells. Outside the box the gradient is ``(f g_t + delta n)/phi`` or
        ``g_t + n`` (``g_t`` the gradient tangential to the box at ``c``, ``n`` the unit
        direction from ``c`` to ``p``, orthogonal to ``g_t``), of norm at most
        ``max(1, |g_t|)`` resp. ``sqrt(1 + |g_t|^2)``; ``|g_t|`` is bounded the same way
        from the face values. The result is the largest of these.
        """
        return self._lipschitz

    # ------------------------------------------------------------------ evaluation
    def _interpolate(self, points: np.ndarray, gradient: bool):
        p = as_points(points)
        if len(p) <= _EVAL_CHUNK:
            return self._interpolate_chunk(p, gradient)
        # Chunks keep the ~40 temporaries in cache (2.5x faster than one big pass).
        phi = np.empty(len(p))
        grad = np.empty_like(p) if gradient else None
        for s in range(0, len(p), _EVAL_CHUNK):
            f, g = self._interpolate_chunk(p[s : s + _EVAL_CHUNK], gradient)
            phi[s : s + _EVAL_CHUNK] = f
            if gradient:
                grad[s : s + _EVAL_CHUNK] = g
        return phi, grad

    def _interpolate_chunk(self, p: np.ndarray, gradient: bool):
        inv_h = 1.0 / self.resolution
        sx, sy, _ = (int(v) for v in self._strides)
        # Per-axis 1-D arrays: contiguous, cheaper than (n, 3) fancy arithmetic.
        u_raw = [(p[:, a] - self.origin[a]) * inv_h for a in range(3)]
        u = [np.clip(u_raw[a], 0.0, self.shape[a] - 1.0) for a in range(3)]
        cell = [np.minimum(u[a].astype(np.intp), self.shape[a] - 2) for a in range(3)]
        tx, ty, tz = (u[a] - cell[a] for a in range(3))
        base = cell[0] * sx
        base += cell[1] * sy
        base += cell[2]
        f = self._flat
        v000 = f[base]
        v001 = f[base + 1]
        base += sy
        v010 = f[base]
        v011 = f[base + 1]
        base += sx
        v110 = f[base]
        v111 = f[base + 1]
        base -= sy
        v100 = f[base]
        v101 = f[base + 1]
        # Interpolate along x, then y, then z.
        dx00 = v100 - v000
        dx01 = v101 - v001
        dx10 = v110 - v010
        dx11 = v111 - v011
        c00 = v000 + tx * dx00
        c01 = v001 + tx * dx01
        c10 = v010 + tx * dx10
        c11 = v011 + tx * dx11
        dy0 = c10 - c00
        dy1 = c11 - c01
        c0 = c00 + ty * dy0
        c1 = c01 + ty * dy1
        dz = c1 - c0
        phi = c0 + tz * dz
        clamped = [u[a] != u_raw[a] for a in range(3)]
        outside = np.flatnonzero(clamped[0] | clamped[1] | clamped[2])
        grad = None
        if gradient:
            grad = np.empty_like(p)
            dxa = dx00 + ty * (dx10 - dx00)
            dxb = dx01 + ty * (dx11 - dx01)
            grad[:, 0] = (dxa + tz * (dxb - dxa)) * inv_h
            grad[:, 1] = (dy0 + tz * (dy1 - dy0)) * inv_h
            grad[:, 2] = dz * inv_h
        if outside.size:
            self._extrapolate(p, phi, grad, outside, u, u_raw)
        return phi, grad

    def _extrapolate(self, p, phi, grad, rows, u, u_raw) -> None:
        """Outside the box (in place): ``sqrt(f^2 + delta^2)`` if ``f >= 0`` else ``f + delta``."""
        h = self.resolution
        off = np.stack([(u_raw[a][rows] - u[a][rows]) * h for a in range(3)], axis=1)  # p - c
        delta = np.sqrt(np.einsum("ij,ij->i", off, off))
        fo = phi[rows]
        pos = fo >= 0.0
        val = np.where(pos, np.sqrt(fo * fo + delta * delta), fo + delta)
        phi[rows] = val
        if grad is None:
            return
        # d phi_grid(c(p)) / dp vanishes along the clamped axes (those with an offset).
        g_t = np.where(off != 0.0, 0.0, grad[rows])
        safe = np.where(val > 0.0, val, 1.0)
        g_pos = (fo[:, None] * g_t + off) / safe[:, None]  # (f g_t + delta n) / phi
        g_neg = g_t + off / delta[:, None]
        grad[rows] = np.where(pos[:, None], g_pos, g_neg)

    def evaluate(self, points):
        return self._interpolate(points, gradient=True)

    def distance(self, points):
        return self._interpolate(points, gradient=False)[0]

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the grid to ``path`` (.npz, no pickle), atomically."""
        _atomic_savez(Path(path), self._payload())

    def _payload(self, key: str = "") -> dict[str, np.ndarray]:
        info = self.info
        return {
            "values": self._values,
            "origin": self.origin,
            "resolution": np.array(self.resolution),
            "bake_version": np.array(BAKE_VERSION),
            "key": np.array(key),
            "source": np.array(info.source if info else ""),
            "watertight": np.array(bool(info.watertight) if info else True),
            "band": np.array(info.band if info else np.nan),
            "bake_seconds": np.array(info.bake_seconds if info else np.nan),
            "capped_holes": np.array(info.capped_holes if info else 0),
            "flipped_parts": np.array(info.flipped_parts if info else 0),
        }

    @classmethod
    def load(cls, path: str | os.PathLike) -> GridSDF:
        """Read a grid written by :meth:`save` (or a cache entry); ``allow_pickle=False``."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                fields = {k: data[k] for k in data.files}
        except (OSError, ValueError, EOFError) as exc:
            raise ValueError(f"GridSDF file '{path}' cannot be read ({exc})") from None
        missing = {"values", "origin", "resolution"} - set(fields)
        if missing:
            raise ValueError(f"GridSDF file '{path}' lacks the arrays {sorted(missing)}")
        info = GridBakeInfo(
            source=str(fields.get("source", np.array(""))),
            watertight=bool(fields.get("watertight", np.array(True))),
            band=float(fields.get("band", np.array(np.nan))),
            bake_seconds=float(fields.get("bake_seconds", np.array(np.nan))),
            capped_holes=int(fields.get("capped_holes", np.array(0))),
            flipped_parts=int(fields.get("flipped_parts", np.array(0))),
        )
        return cls(fields["values"], fields["origin"], float(fields["resolution"]), info)

    # ------------------------------------------------------------------ baking
    @classmethod
    def from_mesh(
        cls,
        mesh_or_path,
        resolution: float,
        transform=None,
        *,
        margin: float | None = None,
        bounds=None,
        band_cells: float = 3.0,
        sweeps: int = 2,
        cache_dir: str | os.PathLike | None = None,
        use_cache: bool = True,
        max_nodes: int = 60_000_000,
    ) -> GridSDF:
        """Bake a mesh's signed distance onto a grid (or load it from the disk cache).

        Parameters
        ----------
        mesh_or_path:
            A :class:`~stocs_pin.geometry.mesh.TriangleMesh` (anything with ``vertices``
            (n, 3) and ``faces`` (m, 3)) or a mesh file path (read with ``load_mesh``).
            Faces counter-clockwise seen from outside.
        resolution:
            Node spacing ``h`` in metres (the paper uses 2-5 mm).
        transform:
            Mesh -> world: ``None`` (identity), ``(scale, translation)`` with ``scale`` a
            scalar or (3,) applied first (``v_w = scale * v + translation``), or a
            ``pin.SE3`` (``v_w = R v + t``).
        margin:
            Padding of the grid around the mesh's bounding box, metres (default ``4 h``).
        bounds:
            Optional (2, 3) ``[min, max]`` world box the grid is clipped to (see the module
            docstring for what happens beyond a clipped face).
        band_cells, sweeps:
            Exact band ``B = band_cells h`` and number of propagation sweeps beyond it.
        cache_dir, use_cache:
            Disk cache folder (default :func:`default_cache_dir`) and whether to use it.
        max_nodes:
            Refuse grids with more nodes than this (memory guard).
        """
        h = float(resolution)
        if not np.isfinite(h) or h <= 0.0:
            raise ValueError(
                f"GridSDF resolution must be finite and > 0 (metres), got {resolution!r}"
            )
        if not (np.isfinite(band_cells) and band_cells >= 1.0):
            raise ValueError(f"band_cells must be >= 1, got {band_cells!r}")
        if int(sweeps) != sweeps or sweeps < 0:
            raise ValueError(f"sweeps must be a non-negative integer, got {sweeps!r}")
        vertices, faces, source = _mesh_arrays(mesh_or_path)
        matrix, shift, transform_bytes = _parse_transform(transform, source)
        margin = 4.0 * h if margin is None else float(margin)
        if not np.isfinite(margin) or margin < 0.0:
            raise ValueError(f"margin must be finite and >= 0 (metres), got {margin!r}")
        clip = None
        if bounds is not None:
            clip = np.asarray(bounds, dtype=np.float64)
            if clip.shape != (2, 3) or not np.all(np.isfinite(clip)) or np.any(clip[1] <= clip[0]):
                raise ValueError(
                    f"bounds must be a finite (2, 3) [min, max] box with min < max, got {bounds!r}"
                )

        options = np.array([h, margin, band_cells, sweeps], dtype=np.float64)
        key = _cache_key(vertices, faces, transform_bytes, options, clip)
        cache_path = None
        if use_cache:
            cache_path = cache_file("grid_sdf", key, cache_dir)
            hit = _read_cache(cache_path, key)
            if hit is not None:
                return hit

        start = time.perf_counter()
        world = vertices @ matrix.T + shift
        if np.linalg.det(matrix) < 0.0:  # a mirroring transform flips the winding
            faces = faces[:, ::-1]
        world, faces = _weld(world, faces)
        lo = world.min(axis=0) - margin
        hi = world.max(axis=0) + margin
        if clip is not None:
            lo, hi = np.maximum(lo, clip[0]), np.minimum(hi, clip[1])
            if np.any(hi <= lo):
                raise ValueError(f"bounds {clip.tolist()} do not overlap the mesh '{source}' box")
        shape = tuple(
            int(n) for n in np.maximum(np.ceil((hi - lo) / h - 1e-9).astype(np.int64) + 1, 2)
        )
        if int(np.prod(shape)) > max_nodes:
            raise ValueError(
                f"GridSDF for '{source}' at {h} m would have {shape} = {int(np.prod(shape))} nodes "
                f"(> max_nodes {max_nodes}); use a coarser resolution or clip with bounds"
            )
        values, watertight, n_caps, flipped = _bake(
            world, faces, lo, shape, h, band_cells * h, int(sweeps), source
        )
        info = GridBakeInfo(
            source=source,
            watertight=watertight,
            band=band_cells * h,
            bake_seconds=time.perf_counter() - start,
            capped_holes=n_caps,
            flipped_parts=flipped,
            cache_path=str(cache_path) if cache_path else None,
        )
        grid = cls(values, lo, h, info)
        if cache_path is not None:
            try:
                _atomic_savez(cache_path, grid._payload(key))
            except OSError as exc:
                warnings.warn(
                    f"GridSDF: could not write the cache file '{cache_path}' ({exc})", stacklevel=2
                )
                grid.info = dataclasses.replace(info, cache_path=None)
        return grid

    def __repr__(self) -> str:
        src = self.info.source if self.info else ""
        return (
            f"GridSDF(shape={self.shape}, resolution={self.resolution}, "
            f"origin={self.origin.tolist()}, source={src!r})"
        )


# =========================================================================== Lipschitz
def _cell_edge_max(diff: np.ndarray, axis: int) -> np.ndarray:
    """Per cell, the largest |difference| over the cell's 4 edges along ``axis``."""
    d = np.abs(diff)
    others = [a for a in range(3) if a != axis]
    sl = [slice(None)] * 3

    def shifted(o1: int, o2: int) -> np.ndarray:
        s = list(sl)
        s[others[0]] = slice(o1, d.shape[others[0]] - 1 + o1)
        s[others[1]] = slice(o2, d.shape[others[1]] - 1 + o2)
        return d[tuple(s)]

    return np.maximum(
        np.maximum(shifted(0, 0), shifted(1, 0)), np.maximum(shifted(0, 1), shifted(1, 1))
    )


def _grid_lipschitz(values: np.ndarray, h: float) -> float:
    """The bound documented in :attr:`GridSDF.lipschitz`."""
    interior = 0.0
    nx = values.shape[0]
    step = max(1, 4_000_000 // max(1, values.shape[1] * values.shape[2]))
    # Slabs along x keep the temporaries small on large grids.
    for i0 in range(0, nx - 1, step):
        slab = values[i0 : min(nx, i0 + step + 1)]
        mx = _cell_edge_max(np.diff(slab, axis=0), 0)
        my = _cell_edge_max(np.diff(slab, axis=1), 1)
        mz = _cell_edge_max(np.diff(slab, axis=2), 2)
        interior = max(interior, float(np.sqrt(mx * mx + my * my + mz * mz).max()))
    interior /= h
    exterior = 1.0
    for axis in range(3):
        for face in (values.take(0, axis=axis), values.take(-1, axis=axis)):
            da = np.abs(np.diff(face, axis=0))
            db = np.abs(np.diff(face, axis=1))
            ma = np.maximum(da[:, :-1], da[:, 1:])
            mb = np.maximum(db[:-1, :], db[1:, :])
            gt = np.sqrt(ma * ma + mb * mb) / h
            cell_min = np.minimum(
                np.minimum(face[:-1, :-1], face[1:, :-1]), np.minimum(face[:-1, 1:], face[1:, 1:])
            )
            bound = np.where(cell_min < 0.0, np.sqrt(1.0 + gt * gt), np.maximum(1.0, gt))
            exterior = max(exterior, float(bound.max()))
    return max(interior, exterior)


# =========================================================================== geometry kernels
class _Triangles:
    """Triangles in structure-of-arrays form with the per-triangle dot products cached.

    ``a`` is the first corner, ``ab = b - a``, ``ac = c - a`` (each (3, m), contiguous rows),
    ``abab = |ab|^2``, ``acac = |ac|^2``, ``abac = ab . ac``.
    """

    def __init__(self, tri: np.ndarray):
        tri = np.asarray(tri, dtype=np.float64)
        self.a = np.ascontiguousarray(tri[:, 0].T)
        self.ab = np.ascontiguousarray((tri[:, 1] - tri[:, 0]).T)
        self.ac = np.ascontiguousarray((tri[:, 2] - tri[:, 0]).T)
        self.abab = np.einsum("ij,ij->j", self.ab, self.ab)
        self.acac = np.einsum("ij,ij->j", self.ac, self.ac)
        self.abac = np.einsum("ij,ij->j", self.ab, self.ac)
        self.count = tri.shape[0]

    def distance_squared(self, p: np.ndarray, idx: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
        """Squared distances from points ``p`` (3, n) to triangles ``idx`` (n,), pairwise."""
        out = np.empty(idx.shape[0])
        for s in range(0, idx.shape[0], chunk):
            e = min(idx.shape[0], s + chunk)
            i = idx[s:e]
            out[s:e] = _pt_tri_d2(
                p[:, s:e],
                self.a[:, i],
                self.ab[:, i],
                self.ac[:, i],
                self.abab[i],
                self.acac[i],
                self.abac[i],
            )
        return out


def _pt_tri_d2(p, a, ab, ac, abab, acac, abac) -> np.ndarray:
    """Ericson's Voronoi-region closest point (*Real-Time Collision Detection* 5.1.5).

    Arrays are (3, n) / (n,) structure-of-arrays. With ``ap = p - a``, ``d1 = ab.ap``,
    ``d2 = ac.ap``, the other four dot products of the book follow from the cached ones:
    ``d3 = d1 - |ab|^2``, ``d4 = d2 - ab.ac``, ``d5 = d1 - ab.ac``, ``d6 = d2 - |ac|^2``.
    The closest point is ``a + v ab + w ac``; regions are applied in reverse priority
    of the book's early returns (later assignments win).
    """
    apx, apy, apz = p[0] - a[0], p[1] - a[1], p[2] - a[2]
    abx, aby, abz = ab
    acx, acy, acz = ac
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    d3 = d1 - abab
    d4 = d2 - abac
    d5 = d1 - abac
    d6 = d2 - acac
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = vb / denom
        w = vc / denom
        e43 = d4 - d3
        e56 = d5 - d6
        m = (va <= 0) & (e43 >= 0) & (e56 >= 0)  # edge BC
        if m.any():
            wbc = e43[m] / (e43[m] + e56[m])
            v[m] = 1.0 - wbc
            w[m] = wbc
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge AC
        if m.any():
            v[m] = 0.0
            w[m] = d2[m] / (d2[m] - d6[m])
        m = (d6 >= 0) & (d5 <= d6)  # vertex C
        v[m] = 0.0
        w[m] = 1.0
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge AB
        if m.any():
            v[m] = d1[m] / (d1[m] - d3[m])
            w[m] = 0.0
        m = (d3 >= 0) & (d4 <= d3)  # vertex B
        v[m] = 1.0
        w[m] = 0.0
        m = (d1 <= 0) & (d2 <= 0)  # vertex A
        v[m] = 0.0
        w[m] = 0.0
    dx = apx - v * abx - w * acx
    dy = apy - v * aby - w * acy
    dz = apz - v * abz - w * acz
    out = dx * dx + dy * dy + dz * dz
    bad = ~np.isfinite(out)
    if bad.any():  # zero-area triangle: the nearest of its three edges
        pb, ab_b, ac_b = p[:, bad], ab[:, bad], ac[:, bad]
        ap_b = pb - a[:, bad]
        out[bad] = np.minimum(
            np.minimum(_segment_d2(ap_b, ab_b), _segment_d2(ap_b, ac_b)),
            _segment_d2(ap_b - ab_b, ac_b - ab_b),
        )
    return out


def _segment_d2(ap, ab) -> np.ndarray:
    """Squared distance from ``a + ap`` to the segment ``[a, a + ab]``, (3, n) arrays."""
    L2 = np.einsum("ij,ij->j", ab, ab)
    s = np.clip(np.einsum("ij,ij->j", ap, ab) / np.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    d = ap - s * ab
    return np.einsum("ij,ij->j", d, d)


def point_triangle_distance_squared(p, a, b, c) -> np.ndarray:
    """Exact squared distances between points and triangles, row by row.

    ``p, a, b, c`` are (m, 3) arrays (or broadcastable): point ``p[i]`` against triangle
    ``(a[i], b[i], c[i])``, metres^2. Degenerate triangles fall back to their edges.
    """
    p, a, b, c = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (p, a, b, c)))
    tris = _Triangles(np.stack([a, b, c], axis=1))
    return tris.distance_squared(np.ascontiguousarray(p.T), np.arange(len(p)))


def _bisect(tri: np.ndarray, max_radius: float, max_rounds: int = 64):
    """Split triangles at the midpoint of their longest edge until each piece's radius
    (largest distance from its centroid to its corners) is <= ``max_radius``.

    Longest-edge bisection keeps the pieces well shaped and cuts slivers along their length
    only, so the piece count grows like area / radius^2 plus length / radius.
    Returns (pieces (p, 3, 3), owning triangle (p,), largest piece radius).
    """
    out_t, out_i = [], []
    ids = np.arange(len(tri))
    radius_max = 0.0
    for _ in range(max_rounds):
        centre = tri.mean(axis=1)
        radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
        ok = radius <= max_radius
        out_t.append(tri[ok])
        out_i.append(ids[ok])
        if ok.any():
            radius_max = max(radius_max, float(radius[ok].max()))
        tri, ids = tri[~ok], ids[~ok]
        if not len(tri):
            break
        length = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)
        k = length.argmax(axis=1)
        rows = np.arange(len(tri))
        p, q, r = tri[rows, k], tri[rows, (k + 1) % 3], tri[rows, (k + 2) % 3]
        m = 0.5 * (p + q)
        tri = np.concatenate([np.stack([p, m, r], axis=1), np.stack([m, q, r], axis=1)])
        ids = np.concatenate([ids, ids])
    else:
        raise ValueError("triangle bisection did not converge (non-finite or huge triangles?)")
    return np.concatenate(out_t), np.concatenate(out_i), radius_max


# =========================================================================== baking
def _bake(world, faces, origin, shape, h, band, sweeps, source):
    """Signed distances at the grid nodes; returns (values, watertight, caps, flipped)."""
    from .mesh import TriangleMesh  # local import: mesh.py does not depend on us

    mesh = TriangleMesh(world, faces, source)
    watertight = mesh.is_watertight()
    n_caps = 0
    if not watertight and len(_boundary_edges(faces)):
        n_open = mesh.boundary_edge_count()
        world, faces, n_caps = _cap_holes(world, faces)
        warnings.warn(
            f"GridSDF: mesh '{source}' is not watertight ({n_open} boundary edges); each of its "
            f"{n_caps} boundary loops was closed by a fan of triangles about the loop's "
            "centroid, and the signed distance is that of the closed mesh",
            stacklevel=3,
        )
    faces, flipped = _orient_parts(world, faces)
    if flipped:
        warnings.warn(
            f"GridSDF: mesh '{source}': {flipped} connected part(s) were inside-out (negative "
            "volume) and were flipped",
            stacklevel=3,
        )
    d2 = _unsigned_distance_squared(
        world[faces], _edge_neighbours(faces), origin, shape, h, band, sweeps, label=source
    )
    d = np.sqrt(d2).reshape(shape)
    votes = _winding_votes(world, faces, origin, shape, h, label=source)
    inside = votes > 3.0  # mean of the 6 winding numbers > 1/2 (all 6 agree when closed)
    return np.where(inside, -d, d), watertight, n_caps, flipped


def _boundary_edges(faces):
    """Directed edges ``a -> b`` of ``faces`` whose reverse ``b -> a`` is missing, (k, 2)."""
    tails = faces.reshape(-1)
    heads = faces[:, [1, 2, 0]].reshape(-1)
    n = np.int64(faces.max() + 1)
    present = np.isin(heads * n + tails, tails * n + heads)
    return np.stack([tails[~present], heads[~present]], axis=1)


def _cap_holes(vertices, faces):
    """Close every boundary loop with a fan of triangles about the loop's centroid.

    The loops are traced edge to edge (a Python loop over the boundary edges only, once per
    bake). Each cap triangle ``(b, a, centre)`` uses the boundary edge ``a -> b`` reversed,
    so caps pair with the surface and with each other: the result is closed.
    Returns (vertices, faces, number of loops).
    """
    edges = _boundary_edges(faces)
    if len(edges) == 0:
        return vertices, faces, 0
    by_tail: dict[int, list[int]] = {}
    for e, tail in enumerate(edges[:, 0].tolist()):
        by_tail.setdefault(tail, []).append(e)
    used = np.zeros(len(edges), dtype=bool)
    heads = edges[:, 1].tolist()
    loops = []
    for start in range(len(edges)):
        if used[start]:
            continue
        loop, e = [], start
        while e is not None and not used[e]:
            used[e] = True
            loop.append(e)
            nxt = [x for x in by_tail.get(heads[e], []) if not used[x]]
            e = nxt[0] if nxt else None
        loops.append(np.array(loop))
    new_vertices = [vertices]
    new_faces = [faces]
    for k, loop in enumerate(loops):
        centre_index = len(vertices) + k
        loop_edges = edges[loop]
        new_vertices.append(vertices[loop_edges[:, 0]].mean(axis=0, keepdims=True))
        new_faces.append(
            np.stack([loop_edges[:, 1], loop_edges[:, 0], np.full(len(loop), centre_index)], axis=1)
        )
    return np.concatenate(new_vertices), np.concatenate(new_faces), len(loops)


def _orient_parts(vertices, faces):
    """Flip every vertex-connected part with negative signed volume; (faces, parts flipped)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m, n = len(faces), len(vertices)
    rows = np.repeat(np.arange(m), 3)
    # Bipartite face-vertex graph: faces sharing a vertex end up in one component.
    graph = coo_matrix((np.ones(3 * m), (rows, m + faces.reshape(-1))), shape=(m + n, m + n))
    _, labels = connected_components(graph, directed=False)
    labels = labels[:m]
    tri = vertices[faces]
    volume6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    part_volume = np.bincount(labels, weights=volume6)
    flip = part_volume[labels] < 0.0
    if not flip.any():
        return faces, 0
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces, int(np.count_nonzero(part_volume < 0.0))


def _node_points(nodes: np.ndarray, origin, h, shape) -> np.ndarray:
    """(3, n) world positions of flat node indices."""
    ix, rest = np.divmod(nodes, shape[1] * shape[2])
    iy, iz = np.divmod(rest, shape[2])
    return origin[:, None] + h * np.stack([ix, iy, iz]).astype(np.float64)


def _edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """(m, 3) index of the face across each edge ``(f[k], f[k+1])``, -1 on a boundary."""
    m = len(faces)
    n = np.int64(faces.max() + 1)
    tails = faces.reshape(-1)
    heads = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(tails, heads), np.maximum(tails, heads)
    code = lo * n + hi
    order = np.argsort(code, kind="stable")
    sc = code[order]
    out = np.full(3 * m, -1, dtype=np.int64)
    # Pair consecutive equal codes (a manifold edge appears exactly twice).
    same = np.flatnonzero(sc[1:] == sc[:-1])
    a, b = order[same], order[same + 1]
    out[a] = b // 3
    out[b] = a // 3
    return out.reshape(m, 3)


def _unsigned_distance_squared(
    tri, adjacent, origin, shape, h, band, sweeps, k_near=8, chunk=131_072, label=""
):
    """Squared distance to the surface at every node: exact within ``band``, propagated
    beyond it (see the module docstring)."""
    from scipy import ndimage

    pieces, owners, radius = _bisect(tri, _PIECE_RADIUS_CELLS * h)
    centres = pieces.mean(axis=1)
    tree = cKDTree(centres)
    tris = _Triangles(tri)
    n_nodes = int(np.prod(shape))
    shape_a = np.array(shape)

    # 1. Nodes possibly within the band. Every surface point is within ``radius`` of a piece
    #    centre, whose nearest node is within h sqrt(3)/2 of it: a node at distance <= band
    #    is within band + radius + h sqrt(3)/2 of such a seed node.
    seeds = np.clip(np.rint((centres - origin) / h).astype(np.int64), 0, shape_a - 1)
    not_seed = np.ones(shape, dtype=bool)
    not_seed[seeds[:, 0], seeds[:, 1], seeds[:, 2]] = False
    reach = ndimage.distance_transform_edt(not_seed, sampling=h)
    near = np.flatnonzero(reach.reshape(-1) <= band + radius + h * np.sqrt(3.0) / 2 + 1e-12)
    del reach, not_seed

    best2 = np.full(n_nodes, np.inf)
    best_tri = np.full(n_nodes, -1, dtype=np.int64)
    exact = np.zeros(n_nodes, dtype=bool)
    k0 = min(k_near, tree.n)
    # Neighbours that certify a node at distance <= band on a flat surface (pieces cover
    # >= ~radius^2 each): the k nearest centres must reach beyond u + radius.
    k1 = int(min(tree.n, _K_RETRY))
    from ..progress import bar

    ticks = bar(len(near), f"baking grid SDF {Path(str(label)).name}".rstrip(), "node")
    for s in range(0, len(near), chunk):
        ticks.update(min(chunk, len(near) - s))
        nodes = near[s : s + chunk]
        P = _node_points(nodes, origin, h, shape)
        u2, arg, lower = _candidates_pass(tree, owners, tris, P, k0, radius)
        ok = (lower > 0.0) & (u2 <= lower * lower)
        redo = np.flatnonzero(~ok & (u2 <= band * band))
        if redo.size and k1 > k0:
            u2r, argr, lowr = _candidates_pass(tree, owners, tris, P[:, redo], k1, radius)
            better = u2r < u2[redo]
            u2[redo] = np.where(better, u2r, u2[redo])
            arg[redo] = np.where(better, argr, arg[redo])
            ok[redo] = (lowr > 0.0) & (u2[redo] <= lowr * lowr)
        redo = np.flatnonzero(~ok & (u2 <= band * band))
        if redo.size:
            u2[redo], arg[redo] = _ball_pass(
                tree, owners, tris, P[:, redo], np.sqrt(u2[redo]) + radius
            )
            ok[redo] = True
        best2[nodes], best_tri[nodes] = u2, arg
        exact[nodes] = ok & (u2 <= band * band)
    ticks.close()
    # Propagation: the first pass from the nearest band node, then the sweeps.
    ticks = bar(sweeps + 1, f"baking grid SDF {Path(str(label)).name}: beyond the band", "pass")

    # 2. Beyond the band: start from the triangle of the nearest exact band node (Euclidean
    #    distance transform), then sweep: each node tries its 6 neighbours' triangles.
    if exact.all():
        ticks.close()
        return best2
    if not exact.any():
        ticks.close()
        raise ValueError("GridSDF: no grid node lies within the exact band; grid too coarse?")
    index = ndimage.distance_transform_edt(
        ~exact.reshape(shape), return_distances=False, return_indices=True
    )
    source_node = np.ravel_multi_index(tuple(index), shape).reshape(-1)
    del index
    far = np.flatnonzero(~exact)
    _try_triangles(far, best_tri[source_node[far]], best2, best_tri, tris, origin, h, shape, chunk)
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    for sweep in range(sweeps):
        ticks.update(1)
        # Descend over the mesh: the faces across the edges of the current best face.
        for k in range(3):
            _try_triangles(
                far, adjacent[best_tri[far], k], best2, best_tri, tris, origin, h, shape, chunk
            )
        for axis in range(3):
            coord = (far // strides[axis]) % shape[axis]
            for step in (-1, 1):
                ok = (coord + step >= 0) & (coord + step < shape[axis])
                nodes = far[ok]
                _try_triangles(
                    nodes,
                    best_tri[nodes + step * strides[axis]],
                    best2,
                    best_tri,
                    tris,
                    origin,
                    h,
                    shape,
                    chunk,
                )
    ticks.update(1)
    ticks.close()
    return best2


def _try_triangles(nodes, cand, best2, best_tri, tris, origin, h, shape, chunk):
    """Lower ``best2[nodes]`` to the exact distance to triangle ``cand`` where smaller."""
    keep = (cand >= 0) & (cand != best_tri[nodes])
    nodes, cand = nodes[keep], cand[keep]
    for s in range(0, len(nodes), chunk):
        n, c = nodes[s : s + chunk], cand[s : s + chunk]
        d2 = tris.distance_squared(_node_points(n, origin, h, shape), c)
        better = d2 < best2[n]
        best2[n[better]] = d2[better]
        best_tri[n[better]] = c[better]


def _candidates_pass(tree, owners, tris, P, k, radius):
    """Exact distance to the triangles of the k nearest piece centres.

    Returns (u^2, arg-min triangle, lower) where ``lower = r_k - radius`` bounds the
    distance to every triangle that was not a candidate.
    """
    dist, idx = tree.query(P.T, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    cand = np.sort(owners[idx], axis=1)
    keep = np.ones(cand.shape, dtype=bool)
    keep[:, 1:] = cand[:, 1:] != cand[:, :-1]  # each triangle once per node
    rows = np.broadcast_to(np.arange(cand.shape[0])[:, None], cand.shape)[keep]
    flat_cand = cand[keep]
    d2 = tris.distance_squared(P[:, rows], flat_cand)
    u2, arg = _row_argmin(rows, d2, flat_cand, cand.shape[0])
    if k >= tree.n:  # every piece visited: every triangle was a candidate
        return u2, arg, np.full(len(u2), np.inf)
    return u2, arg, dist[:, -1] - radius


def _row_argmin(rows, values, labels, n_rows):
    """Per row (``rows`` non-decreasing, every row present): the minimum and its label."""
    starts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    mins = np.minimum.reduceat(values, starts)
    sizes = np.diff(np.r_[starts, len(rows)])
    hit = np.flatnonzero(values == np.repeat(mins, sizes))
    first = hit[np.r_[True, rows[hit][1:] != rows[hit][:-1]]]
    out = np.full(n_rows, np.inf)
    lab = np.full(n_rows, -1, dtype=np.int64)
    out[rows[first]] = values[first]
    lab[rows[first]] = labels[first]
    return out, lab


def _ball_pass(tree, owners, tris, P, radius, chunk_nodes=8192):
    """Exact squared distance (and arg-min triangle) using every piece centre within
    ``radius[i]`` of each point ``P[:, i]``; exact when ``radius >= d + piece radius``.

    Pairs come from ``cKDTree.sparse_distance_matrix`` (all in C) on chunks of points
    sorted by radius, so each chunk's common search radius is tight.
    """
    n = P.shape[1]
    order = np.argsort(radius)
    out = np.full(n, np.inf)
    lab = np.full(n, -1, dtype=np.int64)
    for s in range(0, n, chunk_nodes):
        sel = order[s : s + chunk_nodes]
        r = radius[sel]
        pts = cKDTree(P[:, sel].T)
        pairs = pts.sparse_distance_matrix(tree, float(r.max()), output_type="ndarray")
        i, j = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
        keep = pairs["v"] <= r[i]
        code = np.unique(i[keep] * np.int64(tris.count) + owners[j[keep]])  # sorted by row
        rows, tri_idx = np.divmod(code, tris.count)
        d2 = tris.distance_squared(P[:, sel[rows]], tri_idx)
        u2, arg = _row_argmin(rows, d2, tri_idx, len(sel))
        out[sel], lab[sel] = u2, arg
    return out, lab


def _node_ranges(tmin, tmax, pad, origin, h, shape, extra: int = 0):
    """Inclusive node index ranges of boxes grown by ``pad`` (+ ``extra`` nodes); counts >= 0.

    A slack of 1e-9 cells absorbs the rounding of ``(x - origin) / h`` so that a node exactly
    on a box face is never lost.
    """
    n = np.array(shape)
    lo = np.maximum(np.ceil((tmin - pad - origin) / h - 1e-9) - extra, 0).astype(np.int64)
    hi = np.minimum(np.floor((tmax + pad - origin) / h + 1e-9) + extra, n - 1).astype(np.int64)
    return lo, np.maximum(hi - lo + 1, 0)


def _chunks(per: np.ndarray, limit: int):
    """Split indices 0..len(per)-1 into consecutive groups of total size ~limit."""
    cum = np.cumsum(per)
    cuts = np.searchsorted(
        cum, np.arange(limit, int(cum[-1]) if len(cum) else 0, limit), side="right"
    )
    edges = np.unique(np.concatenate([[0], cuts, [len(per)]]))
    return [np.arange(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _edge_sign(du, dv, e):
    """Sign of an edge function with the symbolic perturbation q + (eps, eps^2) at e == 0."""
    tie = np.where(dv != 0.0, -np.sign(dv), np.sign(du))
    return np.where(e != 0.0, np.sign(e), tie)


def _winding_votes(world, faces, origin, shape, h, label=""):
    """Sum (nx, ny, nz) of the 6 axis-ray winding numbers at every node (6 = inside a
    closed mesh, 0 = outside)."""
    from ..progress import bar

    votes = np.zeros(shape, dtype=np.float64)
    ticks = bar(3, f"baking grid SDF {Path(str(label)).name}: inside/outside", "axis")
    for axis in range(3):
        ticks.update(1 if axis else 0)
        below, above = _axis_winding(
            world, faces, origin, shape, h, axis, (axis + 1) % 3, (axis + 2) % 3
        )
        votes += below + above
    ticks.update(1)
    ticks.close()
    return votes


def _axis_winding(world, faces, origin, shape, h, axis, u_ax, v_ax):
    """Winding numbers at all nodes for rays along ``axis`` from -inf and from +inf.

    Edge functions use canonical edges (lower vertex index first) so that the two faces
    sharing an edge compute the same number with opposite signs.
    """
    nu, nv, na = shape[u_ax], shape[v_ax], shape[axis]
    V2 = world[:, [u_ax, v_ax]]
    tri2 = V2[faces]  # (m, 3, 2)
    # One extra column each side: the exact edge tests decide, the box only has to cover.
    lo, cnt = _node_ranges(
        tri2.min(axis=1), tri2.max(axis=1), 0.0, origin[[u_ax, v_ax]], h, (nu, nv), extra=1
    )
    per = cnt.prod(axis=1)
    acc = np.zeros((nu, nv, na + 1), dtype=np.float64)
    edges = [(1, 2), (2, 0), (0, 1)]  # edge k is opposite vertex k
    for sel in _chunks(per, _CHUNK_PAIRS):
        if per[sel].sum() == 0:
            continue
        c = cnt[sel]
        per_s = c.prod(axis=1)
        owner = np.repeat(np.arange(len(sel)), per_s)
        local = np.arange(int(per_s.sum()), dtype=np.int64) - (np.cumsum(per_s) - per_s)[owner]
        iv = local % c[owner, 1] + lo[sel][owner, 1]
        iu = local // c[owner, 1] + lo[sel][owner, 0]
        f = faces[sel][owner]
        qu = origin[u_ax] + h * iu
        qv = origin[v_ax] + h * iv
        signs, values = [], []
        for s_k, t_k in edges:
            s_idx, t_idx = f[:, s_k], f[:, t_k]
            flip = s_idx > t_idx
            lo_i = np.where(flip, t_idx, s_idx)
            hi_i = np.where(flip, s_idx, t_idx)
            p0, p1 = V2[lo_i], V2[hi_i]
            du, dv = p1[:, 0] - p0[:, 0], p1[:, 1] - p0[:, 1]
            e = du * (qv - p0[:, 1]) - dv * (qu - p0[:, 0])
            sg = _edge_sign(du, dv, e)
            signs.append(np.where(flip, -sg, sg))
            values.append(np.where(flip, -e, e))
        s0, s1, s2 = signs
        ccw = (s0 > 0) & (s1 > 0) & (s2 > 0)
        cw = (s0 < 0) & (s1 < 0) & (s2 < 0)
        hit = ccw | cw
        if not hit.any():
            continue
        e0, e1, e2 = (x[hit] for x in values)
        total = e0 + e1 + e2
        fh = f[hit]
        za = world[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (e0 * za[fh[:, 0]] + e1 * za[fh[:, 1]] + e2 * za[fh[:, 2]]) / total
        ok = np.isfinite(z)
        # Crossing sign: +1 where the face normal points along +axis (projected ccw).
        crossing = np.where(ccw[hit], 1.0, -1.0)[ok]
        first_above = np.clip(np.floor((z[ok] - origin[axis]) / h).astype(np.int64) + 1, 0, na)
        flat = (iu[hit][ok] * nv + iv[hit][ok]) * (na + 1) + first_above
        acc.reshape(-1)[:] += np.bincount(flat, weights=-crossing, minlength=acc.size)
    # Ray from -inf: w = -(sum of crossing signs below the node); from +inf: w_below + S.
    below = np.cumsum(acc, axis=2)[:, :, :na]
    above = below - acc.sum(axis=2, keepdims=True)
    order = np.argsort([u_ax, v_ax, axis])  # back to (x, y, z) axis order
    return below.transpose(order), above.transpose(order)


# =========================================================================== input parsing
def _mesh_arrays(mesh_or_path):
    """(vertices float64 (n,3), faces int64 (m,3), source label) from a mesh or a path."""
    if isinstance(mesh_or_path, (str, os.PathLike)):
        from .mesh import load_mesh

        mesh = load_mesh(mesh_or_path)
        return (
            np.asarray(mesh.vertices, np.float64),
            np.asarray(mesh.faces, np.int64),
            str(mesh_or_path),
        )
    if not (hasattr(mesh_or_path, "vertices") and hasattr(mesh_or_path, "faces")):
        raise ValueError(
            f"GridSDF.from_mesh needs a TriangleMesh or a mesh file path, got {type(mesh_or_path).__name__}"
        )
    source = str(getattr(mesh_or_path, "source", None) or "<in-memory mesh>")
    V = np.ascontiguousarray(mesh_or_path.vertices, dtype=np.float64)
    F = np.ascontiguousarray(mesh_or_path.faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0 or not np.all(np.isfinite(V)):
        raise ValueError(
            f"mesh '{source}': vertices must be a finite non-empty (n, 3) array, got shape {V.shape}"
        )
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0 or F.min() < 0 or F.max() >= len(V):
        raise ValueError(
            f"mesh '{source}': faces must be a non-empty (m, 3) array of vertex indices"
        )
    return V, F, source


def _parse_transform(transform, source):
    """(3x3 matrix, translation, canonical bytes for the cache key)."""
    if transform is None:
        M, t = np.eye(3), np.zeros(3)
    elif hasattr(transform, "rotation") and hasattr(transform, "translation"):
        M = np.asarray(transform.rotation, dtype=np.float64).reshape(3, 3)
        t = np.asarray(transform.translation, dtype=np.float64).reshape(3)
        if not np.allclose(M.T @ M, np.eye(3), atol=1e-9):
            raise ValueError(f"transform for '{source}': pin.SE3 rotation is not orthonormal")
    else:
        try:
            scale, t = transform
            s = np.asarray(scale, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            raise ValueError(
                f"transform for '{source}' must be None, (scale, translation) or pin.SE3, got {transform!r}"
            ) from None
        s = np.full(3, float(s)) if s.ndim == 0 else s.reshape(-1)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s == 0):
            raise ValueError(
                f"transform for '{source}': scale must be finite, non-zero, scalar or (3,), got {scale!r}"
            )
        M = np.diag(s)
    if not np.all(np.isfinite(M)) or not np.all(np.isfinite(t)):
        raise ValueError(f"transform for '{source}' must be finite")
    return M, t, np.concatenate([M.reshape(-1), t]).tobytes()


def _weld(vertices, faces):
    """Merge bit-identical vertices and drop faces with a repeated index (exact topology)."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    f = inverse.reshape(-1)[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    return unique, f[keep]


# =========================================================================== cache
def _cache_key(vertices, faces, transform_bytes, options, clip) -> str:
    digest = hashlib.sha256()
    digest.update(f"stocs_pin.GridSDF bake v{BAKE_VERSION}\n".encode())
    for arr in (vertices, faces):
        digest.update(str(arr.shape).encode())
        digest.update(np.ascontiguousarray(arr).tobytes())
    digest.update(transform_bytes)
    digest.update(options.tobytes())
    digest.update(b"none" if clip is None else clip.tobytes())
    return digest.hexdigest()


def _read_cache(path: Path, key: str) -> GridSDF | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or int(data["bake_version"]) != BAKE_VERSION:
                return None
            info = GridBakeInfo(
                source=str(data["source"]),
                watertight=bool(data["watertight"]),
                band=float(data["band"]),
                bake_seconds=float(data["bake_seconds"]),
                capped_holes=int(data["capped_holes"]),
                flipped_parts=int(data["flipped_parts"]),
                from_cache=True,
                cache_path=str(path),
            )
            return GridSDF(data["values"], data["origin"], float(data["resolution"]), info)
    except (OSError, ValueError, KeyError, EOFError) as exc:
        warnings.warn(
            f"GridSDF: ignoring unreadable cache file '{path}' ({exc}); re-baking", stacklevel=3
        )
        return None


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """np.savez to a temporary file in the same folder, then os.replace (atomic on POSIX)."""
    atomic_write(path, lambda handle: np.savez(handle, **arrays))
