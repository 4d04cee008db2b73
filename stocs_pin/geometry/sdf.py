"""Environment signed distance functions, batched over (n, 3) arrays.

Convention: ``phi(p) < 0`` inside the environment, ``> 0`` outside, and the gradient
``grad phi(p)`` is the outward unit normal of the nearest surface (for exact SDFs) or the
analytic gradient of the interpolant (for grid SDFs). All points are in the world frame,
in metres.

Exact primitives (all with ``lipschitz == 1``):

==============  =====================================================================
``HalfSpace``   ``{p : n.p <= offset}``;  ``phi = n.p - offset``
``Box``         oriented box, placement ``wMb`` (box frame -> world), half extents ``e``
``Sphere``      ``phi = |p - c| - r``
``Capsule``     segment ``[p0, p1]`` swept by a ball of radius ``r``
``Union``       ``phi = min_k phi_k`` with the gradient of the arg-min part
==============  =====================================================================

On the medial axis (points with several nearest surface points: the centre of a sphere,
the axis of a capsule, the diagonal planes inside a box) the exact SDF is not
differentiable; there each primitive returns one of the one-sided gradients (documented
per class), always a unit vector.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence

import numpy as np

__all__ = [
    "Box",
    "Capsule",
    "HalfSpace",
    "SignedDistanceField",
    "Sphere",
    "Union",
    "as_points",
    "exact_by_part",
    "exact_deepest",
    "exact_deepest_per_pose",
    "exact_minima",
]


def exact_by_part(parts, points: np.ndarray, part_of: np.ndarray,
                  face_normals: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(phi (n,), grad (n, 3))`` of each point to its own part: ``parts[part_of[i]]``'s
    ``evaluate_exact`` (one batched call per part; ``face_normals`` as there)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    phi, grad = np.empty(len(points)), np.empty((len(points), 3))
    for j, part in enumerate(parts):  # a handful of parts
        rows = np.flatnonzero(part_of == j)
        if len(rows):
            phi[rows], grad[rows] = part.evaluate_exact(points[rows], face_normals)
    return phi, grad


#: Points per pose whose exact distance :func:`exact_deepest` takes first: the ones the
#: broad phase puts deepest. Then, doubling the batch, every further point that the
#: broad phase puts more than :data:`EXACT_DEEPER_BY` below the smallest exact distance
#: found so far: the grid makes points deepest exactly where it errs (concave edges), and
#: those must not hide a deeper point behind them.
EXACT_DEEPEST_COUNT = 64

#: How much deeper (m) than the exact minimum so far the broad phase must put a point for
#: it to be evaluated exactly too. On a flat face the grid is exact to round-off, so the
#: thousands of touching points of a flat contact stop the search at once.
EXACT_DEEPER_BY = 1e-6


def exact_deepest(environment, world: np.ndarray, phi: np.ndarray | None = None,
                  count: int = EXACT_DEEPEST_COUNT) -> tuple[float, int]:
    """``(phi_min, index)``: the smallest signed distance of the points ``world`` (n, 3),
    m, and the index of its point, exact where the broad phase says they penetrate
    (:func:`exact_minima` over the points that ``environment.distance``, or the given
    ``phi``, puts below zero); the broad phase's minimum if none is (NaN if any distance is
    NaN, with the first NaN point's index; ``(inf, -1)`` for no points). Why: the trilinear
    grid underestimates the distance near concave edges by up to a quarter cell (an 8 mm
    grid: a cube resting in a corner "penetrated" 2.5 mm, and the loop stalled on it). A
    point the grid puts outside is not looked at: where the grid overestimates (convex
    edges), this is as blind as the grid. The one-pose case of
    :func:`exact_deepest_per_pose`."""
    world = as_points(world, "world")
    if phi is not None:
        phi = np.asarray(phi, dtype=np.float64)
        if phi.shape != (len(world),):
            raise ValueError(f"phi must have shape ({len(world)},) (one distance per point), got {phi.shape}")
        phi = phi[None]
    values, index = _exact_deepest_batch(environment, world[None], phi, count)
    return float(values[0]), int(index[0])


def exact_deepest_per_pose(environment, world: np.ndarray, phi: np.ndarray | None = None,
                           count: int = EXACT_DEEPEST_COUNT) -> np.ndarray:
    """:func:`exact_deepest`'s value for each of T poses of the same points at once:
    ``world`` (T, n, 3), ``phi`` its broad-phase distances (T, n) if known. Returns (T,):
    per pose the broad phase's minimum, exact where it puts points inside (one grouped
    :func:`exact_minima` call over the poses, not a loop); NaN where any distance is NaN,
    inf for no points. The same values as a loop of :func:`exact_deepest` (a field whose
    arithmetic depends on the batch, a half-space's BLAS product, may differ in the last
    bit)."""
    world = np.asarray(world, dtype=np.float64)
    if world.ndim != 3 or world.shape[2] != 3:
        raise ValueError(f"world must have shape (T, n, 3), got {world.shape}")
    return _exact_deepest_batch(environment, world, phi, count)[0]


def _exact_deepest_batch(environment, world: np.ndarray, phi: np.ndarray | None,
                         count: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pose of ``world`` (T, n, 3): ``(values (T,), index (T,))``, the exact deepest
    distance and its point as :func:`exact_deepest` defines them, one grouped
    :func:`exact_minima` call over all poses."""
    T, n = world.shape[:2]
    if phi is None:
        phi = environment.distance(world.reshape(-1, 3)).reshape(T, n)
    else:
        phi = np.asarray(phi, dtype=np.float64)
        if phi.shape != (T, n):
            raise ValueError(f"phi must have shape {(T, n)} (one distance per pose and point), got {phi.shape}")
    if n == 0:
        return np.full(T, np.inf), np.full(T, -1, dtype=np.int64)
    nan = np.isnan(phi)
    index = np.where(nan.any(axis=1), np.argmax(nan, axis=1), np.argmin(np.where(nan, np.inf, phi), axis=1))
    lowest = phi.min(axis=1)  # NaN propagates
    below = (phi < 0.0) & ~np.isnan(lowest)[:, None]
    if below.any():
        step, point = np.nonzero(below)
        poses = np.unique(step)
        values, rows = exact_minima(environment, world[step, point], phi[step, point],
                                    np.searchsorted(poses, step), len(poses), count)
        # Exact distances that came out NaN make that pose's value NaN (rows -1), its index
        # the first of the points judged.
        first = point[np.searchsorted(step, poses)]
        lowest[poses] = np.where(rows >= 0, values, np.nan)
        index[poses] = np.where(rows >= 0, point[np.maximum(rows, 0)], first)
    return lowest, index


def exact_minima(environment, world: np.ndarray, phi: np.ndarray, group: np.ndarray, n_groups: int,
                 count: int = EXACT_DEEPEST_COUNT) -> tuple[np.ndarray, np.ndarray]:
    """Per group ``g < n_groups`` (a pose): the smallest exact distance of its points, and
    that point's row in ``world`` (K, 3): ``(values (G,), rows (G,))``, ``(inf, -1)`` for
    an empty group. Points are taken in the order of their broad-phase ``phi``, ``count``
    first, then in doubling batches while the next one's ``phi`` lies more than
    :data:`EXACT_DEEPER_BY` below the group's exact minimum so far. One batched
    ``evaluate_exact`` call per batch; no loop over groups or points."""
    group = np.asarray(group, dtype=np.int64)
    phi = np.asarray(phi, dtype=np.float64)
    order = np.lexsort((phi, group))  # by group, then deepest first
    g = group[order]
    starts = np.searchsorted(g, np.arange(n_groups))
    sizes = np.diff(np.append(starts, len(order)))
    rank = np.arange(len(order)) - starts[g]
    values = np.full(n_groups, np.inf)
    rows = np.full(n_groups, -1, dtype=np.int64)
    open_group = sizes > 0
    first, size = 0, int(count)
    while open_group.any():  # a loop over batches: log2 of the points at most
        take = (rank >= first) & (rank < first + size) & open_group[g]
        keep = order[take]
        exact = environment.evaluate_exact(world[keep])[0]
        np.minimum.at(values, group[keep], exact)
        hit = exact == values[group[keep]]
        rows[group[keep][hit]] = keep[hit]  # any one of equal minima
        first += size
        size *= 2
        # A group goes on while its next point is put clearly deeper than its minimum.
        has_next = open_group & (first < sizes)
        next_phi = np.full(n_groups, np.inf)
        next_phi[has_next] = phi[order[starts[has_next] + first]]
        open_group = has_next & (next_phi < values - EXACT_DEEPER_BY)
    return values, rows


def as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Return ``points`` as a C-contiguous float64 (n, 3) array, or raise naming ``name``."""
    arr = np.ascontiguousarray(points, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {np.shape(points)}")
    return arr


def _vector3(value, name: str) -> np.ndarray:
    """A finite (3,) float64 vector, or ValueError naming ``name`` and the value."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 3-vector of numbers, got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got shape {arr.shape} ({value!r})")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr.copy()


def _positive(value, name: str) -> float:
    """A finite float > 0, or ValueError naming ``name`` and the value."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not np.isfinite(x) or x <= 0.0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return x


#: Points per chunk in the kernels below: keeps the temporaries in the L2 cache, which is
#: 2-3x faster than one pass over 10^5+ points.
_CHUNK = 16384


def _chunked(kernel, p: np.ndarray, gradient: bool):
    """Apply ``kernel(chunk) -> phi`` or ``-> (phi, grad)`` over row chunks of ``p``."""
    if len(p) <= _CHUNK:
        return kernel(p)
    phi = np.empty(len(p))
    grad = np.empty_like(p) if gradient else None
    for s in range(0, len(p), _CHUNK):
        out = kernel(p[s : s + _CHUNK])
        if gradient:
            phi[s : s + _CHUNK], grad[s : s + _CHUNK] = out
        else:
            phi[s : s + _CHUNK] = out
    return (phi, grad) if gradient else phi


def _safe_normalise(v: np.ndarray, norm: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """``v / norm`` row-wise, with ``fallback`` (broadcastable) where ``norm == 0``."""
    out = np.empty_like(v)
    ok = norm > 0.0
    np.divide(v, norm[:, None], out=out, where=ok[:, None])
    if not ok.all():
        out[~ok] = np.broadcast_to(fallback, v.shape)[~ok]
    return out


class SignedDistanceField(abc.ABC):
    """A signed distance ``phi: R^3 -> R`` with gradient, evaluated on batches of points."""

    @abc.abstractmethod
    def evaluate(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(phi, grad)`` with shapes (n,) and (n, 3) for world points (n, 3)."""

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Return ``phi`` only, shape (n,). Subclasses may override with a cheaper path."""
        return self.evaluate(points)[0]

    def evaluate_exact(self, points: np.ndarray, face_normals: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(phi, grad)`` as exact as the field knows its geometry: what the inner problem
        uses for its index points. Primitives are exact already; a baked grid with its mesh
        attached answers with exact point-to-mesh distances
        (:meth:`~stocs_pin.geometry.grid.GridSDF.evaluate_exact`), while :meth:`evaluate`
        stays the fast broad phase over dense clouds. ``face_normals``: on a mesh, the
        gradient at the surface is the nearest face's normal instead of the smoothed
        contact normal (primitives have no other)."""
        return self.evaluate(points)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.distance(points)

    @property
    def smoothed_normals(self) -> bool:
        """Whether the gradient of :meth:`evaluate_exact` near the surface can differ from
        the exact distance's own (``face_normals=True``): a mesh, whose contact normal is
        interpolated across smooth edges and rounded at convex creases. Primitives: False."""
        return False

    @property
    def contact_parts(self) -> tuple[SignedDistanceField, ...]:
        """The parts a contact can be made with, each with its own non-penetration
        constraint, force and friction pyramid (:class:`~stocs_pin.mpcc.InnerMPCC`): the
        field itself, or a union's parts."""
        return (self,)

    #: Step of the central differences in :meth:`hessian`, m.
    hessian_step: float = 1e-6

    def hessian(self, points: np.ndarray) -> np.ndarray:
        """``d(grad phi)/dp`` for world points (n, 3): (n, 3, 3), symmetrised.

        Central differences of the analytic gradient (three vectorised pairs of
        evaluations); the solver uses it for how contact normals turn with the pose.
        Subclasses with a closed form override it.
        """
        p = as_points(points)
        H = np.empty((p.shape[0], 3, 3))
        for axis in range(3):  # three axes, each vectorised over all points
            e = np.zeros(3)
            e[axis] = self.hessian_step
            H[:, :, axis] = (self.evaluate(p + e)[1] - self.evaluate(p - e)[1]) / (2 * self.hessian_step)
        return 0.5 * (H + np.swapaxes(H, 1, 2))

    #: Depth (m) down to which ``-grad phi`` is known to lead back out of the solid the
    #: way a point came in. Past the medial surface of a bounded solid (e.g. halfway
    #: through a thin shelf board) the gradient points out of the *far* side, so contact
    #: normals there push an object through. Conservative default 0; the half-space has
    #: no medial surface (inf).
    reliable_depth: float = 0.0

    @property
    def lipschitz(self) -> float:
        """An upper bound on ``|grad phi|`` (1 for exact SDFs); used for exact pruning.

        Must hold everywhere in R^3 (``|phi(p) - phi(q)| <= L |p - q|``), because
        :class:`stocs_pin.geometry.query.ClosestPointQuery` discards whole clusters of points
        with the bound ``phi(p) >= phi(c) - L |p - c|``.
        """
        return 1.0


class HalfSpace(SignedDistanceField):
    """The solid half-space ``{p : n . p <= offset}``; ``phi(p) = n . p - offset``.

    ``normal`` is normalised on construction, so ``offset`` is the plane's signed distance
    from the world origin along the unit normal (metres): ``HalfSpace((0, 0, 2), 0.5)`` is
    the solid below ``z = 0.5``.
    """

    reliable_depth = float("inf")

    def __init__(self, normal=(0.0, 0.0, 1.0), offset: float = 0.0):
        normal = np.asarray(normal, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(normal)
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError(f"HalfSpace normal must be a non-zero finite vector, got {normal}")
        if not np.isfinite(offset):
            raise ValueError(f"HalfSpace offset must be finite, got {offset}")
        self.normal = normal / norm
        self.offset = float(offset)

    def evaluate(self, points):
        p = as_points(points)
        phi = p @ self.normal - self.offset
        return phi, np.broadcast_to(self.normal, p.shape).copy()

    def distance(self, points):
        return as_points(points) @ self.normal - self.offset

    def hessian(self, points):
        return np.zeros((as_points(points).shape[0], 3, 3))

    def __repr__(self) -> str:
        return f"HalfSpace(normal={self.normal.tolist()}, offset={self.offset})"


class Box(SignedDistanceField):
    """A solid oriented box with exact signed distance.

    Parameters
    ----------
    placement:
        ``wMb``, a ``pin.SE3`` taking box-frame coordinates to world coordinates (the box
        centre is ``wMb.translation``, its axes the columns of ``wMb.rotation``).
    half_extents:
        (3,) half side lengths ``e`` in metres, all > 0.

    Maths, with ``q = R^T (p - t)`` the point in the box frame and ``d = |q| - e``
    (component-wise):

    - outside (``max_i d_i > 0``): ``phi = |max(d, 0)|``, ``grad = R (sign(q) max(d, 0)) / phi``
      (the direction from the nearest box point to ``p``);
    - inside or on the surface: ``phi = max_i d_i``, ``grad = R sign(q_k) e_k`` with
      ``k = argmax_i d_i`` (the outward normal of the nearest face; on the medial planes where
      faces tie the lowest axis index wins, and ``sign(0) = +1``).
    """

    def __init__(self, placement, half_extents):
        if not (hasattr(placement, "rotation") and hasattr(placement, "translation")):
            raise ValueError(
                f"Box placement must be a pin.SE3 (wMb), got {type(placement).__name__}"
            )
        R = np.asarray(placement.rotation, dtype=np.float64).reshape(3, 3)
        t = _vector3(np.asarray(placement.translation).reshape(-1), "Box placement.translation")
        if not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-9):
            raise ValueError(f"Box placement.rotation must be a rotation matrix, got {R.tolist()}")
        if np.linalg.det(R) <= 0.0:
            raise ValueError(f"Box placement.rotation must have det +1, got det {np.linalg.det(R)}")
        e = _vector3(half_extents, "Box half_extents")
        if np.any(e <= 0.0):
            raise ValueError(f"Box half_extents must all be > 0, got {e.tolist()}")
        self.rotation = R
        self.translation = t
        self.half_extents = e

    def _local(self, p: np.ndarray) -> np.ndarray:
        # Row-vector form of q = R^T (p - t).
        return (p - self.translation) @ self.rotation

    def _distance(self, p: np.ndarray) -> np.ndarray:
        q = self._local(p)
        ex, ey, ez = self.half_extents
        dx = np.abs(q[:, 0]) - ex
        dy = np.abs(q[:, 1]) - ey
        dz = np.abs(q[:, 2]) - ez
        ox, oy, oz = np.maximum(dx, 0.0), np.maximum(dy, 0.0), np.maximum(dz, 0.0)
        outside = np.sqrt(ox * ox + oy * oy + oz * oz)
        return outside + np.minimum(np.maximum(np.maximum(dx, dy), dz), 0.0)

    def _evaluate(self, p: np.ndarray):
        q = self._local(p)
        ex, ey, ez = self.half_extents
        qx, qy, qz = q[:, 0], q[:, 1], q[:, 2]
        sx, sy, sz = (np.where(c >= 0.0, 1.0, -1.0) for c in (qx, qy, qz))
        dx, dy, dz = np.abs(qx) - ex, np.abs(qy) - ey, np.abs(qz) - ez
        ox, oy, oz = np.maximum(dx, 0.0), np.maximum(dy, 0.0), np.maximum(dz, 0.0)
        outside = np.sqrt(ox * ox + oy * oy + oz * oz)
        dmax = np.maximum(np.maximum(dx, dy), dz)
        phi = outside + np.minimum(dmax, 0.0)
        # Inside (and exactly on the surface, where ``outside == 0``): the outward normal of
        # the nearest face (first axis on ties).
        kx = dx == dmax
        ky = ~kx & (dy == dmax)
        kz = ~kx & ~ky
        out = outside > 0.0
        inv = 1.0 / np.where(out, outside, 1.0)
        g = np.empty_like(q)
        g[:, 0] = np.where(out, sx * ox * inv, np.where(kx, sx, 0.0))
        g[:, 1] = np.where(out, sy * oy * inv, np.where(ky, sy, 0.0))
        g[:, 2] = np.where(out, sz * oz * inv, np.where(kz, sz, 0.0))
        return phi, g @ self.rotation.T

    def distance(self, points):
        return _chunked(self._distance, as_points(points), False)

    def evaluate(self, points):
        return _chunked(self._evaluate, as_points(points), True)

    def __repr__(self) -> str:
        return (
            f"Box(translation={self.translation.tolist()}, "
            f"half_extents={self.half_extents.tolist()})"
        )


class Sphere(SignedDistanceField):
    """A solid ball: ``phi = |p - c| - r``, ``grad = (p - c) / |p - c|`` (+z at the centre)."""

    def __init__(self, center, radius: float):
        self.center = _vector3(center, "Sphere center")
        self.radius = _positive(radius, "Sphere radius")

    def _distance(self, p: np.ndarray) -> np.ndarray:
        v = p - self.center
        # One formula for distance() and evaluate(): identical phi from both.
        return np.sqrt(np.einsum("ij,ij->i", v, v)) - self.radius

    def _evaluate(self, p: np.ndarray):
        v = p - self.center
        r = np.sqrt(np.einsum("ij,ij->i", v, v))
        return r - self.radius, _safe_normalise(v, r, np.array([0.0, 0.0, 1.0]))

    def distance(self, points):
        return _chunked(self._distance, as_points(points), False)

    def evaluate(self, points):
        return _chunked(self._evaluate, as_points(points), True)

    def __repr__(self) -> str:
        return f"Sphere(center={self.center.tolist()}, radius={self.radius})"


class Capsule(SignedDistanceField):
    """A solid capsule: the segment ``[p0, p1]`` swept by a ball of radius ``r``.

    ``s = clip((p - p0).(p1 - p0) / |p1 - p0|^2, 0, 1)``, ``q = p0 + s (p1 - p0)``,
    ``phi = |p - q| - r``, ``grad = (p - q) / |p - q|``. On the axis (``p == q``) the
    gradient is a fixed unit vector perpendicular to the axis. ``p0 == p1`` is allowed
    (a sphere).
    """

    def __init__(self, p0, p1, radius: float):
        self.p0 = _vector3(p0, "Capsule p0")
        self.p1 = _vector3(p1, "Capsule p1")
        self.radius = _positive(radius, "Capsule radius")
        self._axis = self.p1 - self.p0
        self._axis_sq = float(self._axis @ self._axis)
        # A unit vector perpendicular to the axis: the on-axis gradient fallback.
        a = self._axis if self._axis_sq > 0 else np.array([0.0, 0.0, 1.0])
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        perp = np.cross(a, helper)
        self._perp = perp / np.linalg.norm(perp)

    def _offset(self, p: np.ndarray) -> np.ndarray:
        """``p - q`` with ``q`` the closest point of the segment, shape (n, 3)."""
        v = p - self.p0
        if self._axis_sq == 0.0:
            return v
        s = np.clip(v @ self._axis / self._axis_sq, 0.0, 1.0)
        return v - s[:, None] * self._axis

    def _distance(self, p: np.ndarray) -> np.ndarray:
        w = self._offset(p)
        return np.sqrt(np.einsum("ij,ij->i", w, w)) - self.radius

    def _evaluate(self, p: np.ndarray):
        w = self._offset(p)
        r = np.sqrt(np.einsum("ij,ij->i", w, w))
        return r - self.radius, _safe_normalise(w, r, self._perp)

    def distance(self, points):
        return _chunked(self._distance, as_points(points), False)

    def evaluate(self, points):
        return _chunked(self._evaluate, as_points(points), True)

    def __repr__(self) -> str:
        return f"Capsule(p0={self.p0.tolist()}, p1={self.p1.tolist()}, radius={self.radius})"


class Union(SignedDistanceField):
    """The union of solids: ``phi = min_k phi_k``, ``grad = grad phi_{argmin}``.

    The minimum of signed distances is exact outside the union and wherever the nearest
    surface belongs to one part; inside overlaps it is a lower bound of the true depth.
    Its Lipschitz constant is the largest of the parts'. Ties go to the first part.
    """

    def __init__(self, parts: Sequence[SignedDistanceField]):
        try:
            parts = list(parts)
        except TypeError:
            raise ValueError(f"Union parts must be a sequence of SDFs, got {parts!r}") from None
        if not parts:
            raise ValueError("Union parts must be a non-empty sequence of SDFs, got []")
        for i, part in enumerate(parts):
            if not isinstance(part, SignedDistanceField):
                raise ValueError(
                    f"Union parts[{i}] must be a SignedDistanceField, got {type(part).__name__}"
                )
        self.parts = tuple(parts)

    def distance(self, points):
        p = as_points(points)
        return np.min(np.stack([part.distance(p) for part in self.parts]), axis=0)

    def evaluate(self, points):
        return self._min_of(points, exact=False)

    def evaluate_exact(self, points, face_normals: bool = False):
        return self._min_of(points, exact=True, face_normals=face_normals)

    def _min_of(self, points, exact: bool, face_normals: bool = False):
        p = as_points(points)
        results = [part.evaluate_exact(p, face_normals) if exact else part.evaluate(p) for part in self.parts]
        phis = np.stack([r[0] for r in results])  # (k, n)
        grads = np.stack([r[1] for r in results])  # (k, n, 3)
        k = phis.argmin(axis=0)
        rows = np.arange(len(p))
        return phis[k, rows], grads[k, rows]

    @property
    def lipschitz(self) -> float:
        return max(part.lipschitz for part in self.parts)

    @property
    def smoothed_normals(self) -> bool:
        return any(part.smoothed_normals for part in self.parts)

    @property
    def resolution(self) -> float:
        """The coarsest grid spacing among the parts, m (0 when none is a grid): the
        cell size the Coal mesh check's sign test allows for (``verify``)."""
        return max(float(getattr(part, "resolution", 0.0)) for part in self.parts)

    @property
    def contact_parts(self) -> tuple[SignedDistanceField, ...]:
        """Every part of the union (nested unions flattened): a point near a floor and a
        wall gets a contact with each."""
        return tuple(q for part in self.parts for q in part.contact_parts)

    def __repr__(self) -> str:
        return f"Union({list(self.parts)!r})"
