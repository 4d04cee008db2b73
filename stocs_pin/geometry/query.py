"""Closest / deepest point of an object point cloud against an environment SDF.

For a point cloud ``P`` (n, 3) in the object frame and poses ``oMo_b = (R_b, t_b)`` (object
frame -> world), :meth:`ClosestPointQuery.query` returns per pose

    i*_b = argmin_i phi(R_b p_i + t_b),

the minimum signed distance (negative = deepest penetration), the arg-min point in both
frames and the environment normal ``grad phi`` there. It is the STOCS oracle's workhorse
(called for T x 13 poses per outer iteration) and it is **exact**: the same answer as
evaluating every point, at a fraction of the cost.

How: a k-d tree over ``P`` (median splits along the widest axis, built once per cloud)
groups the points into nodes; each node has a representative point ``c`` (the point
closest to the node's centroid, an actual point of the cloud) and a radius ``r``
(largest distance from ``c`` to the node's points). Rigid motions preserve distances, so
with ``L`` the SDF's Lipschitz constant every point of the node satisfies

    phi(X p) >= phi(X c) - L r                                           (lower bound)

while ``phi(X c)`` itself is an achievable value (upper bound on the minimum). The query
walks the tree breadth-first for all poses at once (arrays of (pose, node) pairs, branching
8 per step), evaluates ``phi`` at the representatives, keeps a per-pose best value, drops
the pairs whose lower bound exceeds it, and finally evaluates every point of the
surviving leaves. Nothing pruned can beat the best point, so the result is exact; ties are
resolved like ``numpy.argmin`` (smallest index).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .sdf import SignedDistanceField, as_points

__all__ = [
    "ClosestPointQuery",
    "ClosestPointResult",
    "PointsBelowResult",
    "as_pose_arrays",
    "brute_force_closest",
    "transform_points",
]


#: Points per chunk in the vectorised kernels (fits the temporaries in the L2 cache).
_CHUNK = 8192


# =========================================================================== poses
def as_pose_arrays(poses) -> tuple[np.ndarray, np.ndarray]:
    """Poses as ``(R (B, 3, 3), t (B, 3))`` float64 arrays.

    Accepts a ``pin.SE3`` (B = 1), a sequence of ``pin.SE3``, a tuple ``(R, t)`` with
    ``R`` (3, 3) or (B, 3, 3) and ``t`` (3,) or (B, 3), or homogeneous matrices (4, 4) /
    (B, 4, 4). Rotations must be orthonormal with det +1 (tolerance 1e-6): the exact
    pruning relies on rigid motions preserving distances.
    """
    if hasattr(poses, "rotation") and hasattr(poses, "translation"):
        R = np.asarray(poses.rotation, dtype=np.float64)[None]
        t = np.asarray(poses.translation, dtype=np.float64).reshape(1, 3)
    elif isinstance(poses, tuple) and len(poses) == 2:
        try:
            R = np.asarray(poses[0], dtype=np.float64)
            t = np.asarray(poses[1], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("poses (R, t) must be numeric arrays") from None
        if R.shape == (3, 3):
            R = R[None]
        if t.shape == (3,):
            t = t[None]
        if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3):
            raise ValueError(
                f"poses (R, t) must have shapes (B, 3, 3) and (B, 3), got {R.shape} and {t.shape}"
            )
    elif isinstance(poses, np.ndarray) and poses.shape[-2:] == (4, 4):
        M = poses.astype(np.float64).reshape(-1, 4, 4)
        R, t = M[:, :3, :3].copy(), M[:, :3, 3].copy()
    else:
        try:
            items = list(poses)
        except TypeError:
            raise ValueError(
                f"poses must be a pin.SE3, a list of them, (R, t) arrays or 4x4 matrices, "
                f"got {type(poses).__name__}"
            ) from None
        if not items or not all(
            hasattr(x, "rotation") and hasattr(x, "translation") for x in items
        ):
            raise ValueError("poses given as a sequence must be a non-empty list of pin.SE3")
        R = np.stack([np.asarray(x.rotation, dtype=np.float64) for x in items])
        t = np.stack([np.asarray(x.translation, dtype=np.float64).reshape(3) for x in items])
    if R.shape[0] == 0:
        raise ValueError("poses must contain at least one pose")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError("poses must be finite")
    err = np.abs(np.einsum("bki,bkj->bij", R, R) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((err > 1e-6) | (np.linalg.det(R) <= 0.0))
    if bad.size:
        raise ValueError(
            f"poses[{int(bad[0])}] rotation is not a rotation matrix (|R^T R - I| = {err[bad[0]]:.2e})"
        )
    return np.ascontiguousarray(R), np.ascontiguousarray(t)


def transform_points(
    R: np.ndarray, t: np.ndarray, points: np.ndarray, pose: np.ndarray | None = None
) -> np.ndarray:
    """World points ``R_k p + t_k`` for object points (m, 3), metres.

    With ``pose`` (m,) the k-th point uses pose ``pose[k]`` of ``R`` (B, 3, 3), ``t``
    (B, 3); without it ``R`` and ``t`` are per point, (m, 3, 3) and (m, 3). Written out
    component-wise (no BLAS, coefficients gathered from small per-pose tables) so that a
    point gets bit-identical world coordinates in whatever batch it is computed; the query
    and :func:`brute_force_closest` share it.
    """
    table = np.ascontiguousarray(np.concatenate([R.reshape(-1, 9), t.reshape(-1, 3)], axis=1).T)
    out = np.empty((len(points), 3))
    # Chunks keep the temporaries in cache (~2.5x faster on 10^5 points).
    for s in range(0, len(points), _CHUNK):
        e = min(len(points), s + _CHUNK)
        coef = table[:, pose[s:e]] if pose is not None else table[:, s:e]
        x, y, z = points[s:e, 0], points[s:e, 1], points[s:e, 2]
        for i in range(3):
            out[s:e, i] = coef[3 * i] * x + coef[3 * i + 1] * y + coef[3 * i + 2] * z + coef[9 + i]
    return out


# =========================================================================== results
@dataclass(frozen=True)
class ClosestPointResult:
    """Per-pose closest (or deepest) point; B = number of poses.

    Attributes
    ----------
    phi: (B,) minimum signed distance over the cloud, metres (negative = penetration).
    index: (B,) arg-min index into the cloud (smallest index among exact ties).
    point_object: (B, 3) that point in the object frame, metres.
    point_world: (B, 3) that point in the world frame, metres.
    normal: (B, 3) ``grad phi`` at ``point_world`` (world frame; unit for exact SDFs).
    n_evaluated: SDF evaluations spent (brute force would spend B * n).
    """

    phi: np.ndarray
    index: np.ndarray
    point_object: np.ndarray
    point_world: np.ndarray
    normal: np.ndarray
    n_evaluated: int

    def __len__(self) -> int:
        return len(self.phi)


@dataclass(frozen=True)
class PointsBelowResult:
    """All (pose, point) pairs with ``phi <= d_max``, sorted by pose then point index.

    Attributes
    ----------
    pose_index: (K,) pose of each hit.
    point_index: (K,) index into the cloud.
    phi: (K,) signed distances, metres.
    point_world: (K, 3) world points, metres.
    normal: (K, 3) ``grad phi`` at the world points.
    counts: (B,) hits per pose.
    n_evaluated: SDF evaluations spent.
    """

    pose_index: np.ndarray
    point_index: np.ndarray
    phi: np.ndarray
    point_world: np.ndarray
    normal: np.ndarray
    counts: np.ndarray
    n_evaluated: int

    def for_pose(self, b: int) -> np.ndarray:
        """Point indices of pose ``b`` (sorted)."""
        return self.point_index[self.pose_index == b]


# =========================================================================== the query
@dataclass(frozen=True)
class _Level:
    """One tree level used by the walk: its nodes are contiguous ranges of the sorted cloud."""

    depth: int  # binary depth; node i covers order[starts[i]:starts[i + 1]]
    starts: np.ndarray  # (2^depth + 1,)
    rep: np.ndarray  # (2^depth,) index (into the sorted cloud) of each node's representative
    radius: np.ndarray  # (2^depth,) max distance from the representative to the node's points


class ClosestPointQuery:
    """Exact closest/deepest-point queries of a fixed point cloud against a fixed SDF.

    Parameters
    ----------
    points:
        (n, 3) object-frame point cloud, metres.
    sdf:
        The environment (world frame); its ``lipschitz`` must bound ``|grad phi|``.
    leaf_size:
        Target number of points per leaf (the tree depth is ``ceil(log2(n / leaf_size))``).
    top_depth, step:
        The walk starts with the ``2^top_depth`` nodes of that depth and descends ``step``
        binary levels at a time (branching ``2^step``).

    Build once per cloud (``O(n log n)``, a few tens of ms for 67k points) and call
    :meth:`query` for every batch of poses.
    """

    def __init__(
        self,
        points: np.ndarray,
        sdf: SignedDistanceField,
        *,
        leaf_size: int = 8,
        top_depth: int = 6,
        step: int = 3,
    ):
        if not isinstance(sdf, SignedDistanceField):
            raise ValueError(f"sdf must be a SignedDistanceField, got {type(sdf).__name__}")
        P = as_points(points, "points")
        if len(P) == 0:
            raise ValueError("points must contain at least one point, got shape (0, 3)")
        if not np.all(np.isfinite(P)):
            raise ValueError(
                f"points contain {int(np.count_nonzero(~np.isfinite(P).all(1)))} NaN/inf rows"
            )
        for name, value, low in (
            ("leaf_size", leaf_size, 1),
            ("top_depth", top_depth, 0),
            ("step", step, 1),
        ):
            if int(value) != value or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        L = float(sdf.lipschitz)
        if not np.isfinite(L) or L <= 0.0:
            raise ValueError(f"sdf.lipschitz must be finite and > 0, got {L!r}")
        self.sdf = sdf
        self.lipschitz = L
        self.points = P
        self.n = len(P)
        depth = max(0, int(np.ceil(np.log2(max(1.0, self.n / leaf_size)))))
        order, starts_by_depth = _kd_order(P, depth)
        self._order = order  # sorted position -> original index
        self._sorted = P[order]
        # Levels walked: top_depth, top_depth + step, ..., always ending at the leaves.
        depths = list(range(min(top_depth, depth), depth, step)) + [depth]
        self._levels = [self._level(d, starts_by_depth[d]) for d in depths]

    def _level(self, depth: int, starts: np.ndarray) -> _Level:
        P = self._sorted
        sizes = np.diff(starts)
        nonempty = sizes > 0
        n_nodes = len(sizes)
        node_of = np.repeat(np.arange(n_nodes), sizes)
        s_ne = starts[:-1][nonempty]
        centroid = np.zeros((n_nodes, 3))
        centroid[nonempty] = np.add.reduceat(P, s_ne, axis=0) / sizes[nonempty, None]
        d2 = np.einsum("ij,ij->i", P - centroid[node_of], P - centroid[node_of])
        # Representative: the node's point closest to its centroid (a real point).
        mins = np.full(n_nodes, np.inf)
        mins[nonempty] = np.minimum.reduceat(d2, s_ne)
        hit = np.flatnonzero(d2 == mins[node_of])
        first = hit[np.r_[True, node_of[hit][1:] != node_of[hit][:-1]]]
        rep = np.zeros(n_nodes, dtype=np.int64)
        rep[node_of[first]] = first
        off = P - P[rep[node_of]]
        r = np.sqrt(np.einsum("ij,ij->i", off, off))
        radius = np.zeros(n_nodes)
        radius[nonempty] = np.maximum.reduceat(r, s_ne)
        # Empty nodes (only when n < 2^depth) get an infinite radius: never pruned, and
        # they expand to nothing.
        radius[~nonempty] = np.inf
        return _Level(depth, starts, rep, radius)

    # ------------------------------------------------------------------ the walk
    def _walk(self, R, t, threshold: float | None):
        """Candidates surviving the tree walk: (pose, sorted point index, phi, n_evals, best)."""
        B = R.shape[0]
        L = self.lipschitz
        top = self._levels[0]
        n_top = len(top.rep)
        pose = np.repeat(np.arange(B), n_top)
        node = np.tile(np.arange(n_top), B)
        best = np.full(B, np.inf)
        n_evals = 0
        for k, level in enumerate(self._levels):
            rep = level.rep[node]
            pw = transform_points(R, t, self._sorted[rep], pose)
            phi = self.sdf.distance(pw)
            n_evals += len(phi)
            np.minimum.at(best, pose, phi)
            lower = phi - L * level.radius[node]
            if threshold is None:
                # Slack for rounding in phi and the bound: never prune a possible minimum.
                bound = best + 1e-9 * (1.0 + np.abs(best))
            else:
                bound = np.full(B, threshold + 1e-9 * (1.0 + abs(threshold)))
            keep = lower <= bound[pose]
            pose, node = pose[keep], node[keep]
            if k + 1 < len(self._levels):
                branch = 1 << (self._levels[k + 1].depth - level.depth)
                pose = np.repeat(pose, branch)
                node = (node[:, None] * branch + np.arange(branch)).reshape(-1)
        # Leaves -> their points.
        leaves = self._levels[-1]
        first = leaves.starts[node]
        count = leaves.starts[node + 1] - first
        pose = np.repeat(pose, count)
        offsets = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
        idx = np.repeat(first, count) + offsets
        pw = transform_points(R, t, self._sorted[idx], pose)
        phi = self.sdf.distance(pw)
        n_evals += len(phi)
        return pose, idx, phi, pw, n_evals

    def query(self, poses) -> ClosestPointResult:
        """Closest/deepest point for each pose (see :func:`as_pose_arrays` for ``poses``)."""
        R, t = as_pose_arrays(poses)
        B = R.shape[0]
        pose, idx, phi, _, n_evals = self._walk(R, t, None)
        original = self._order[idx]
        # Per pose: smallest phi, ties to the smallest original index (numpy.argmin's rule).
        # ``pose`` is non-decreasing (the walk only repeats and filters).
        starts = np.flatnonzero(np.r_[True, pose[1:] != pose[:-1]])
        mins = np.minimum.reduceat(phi, starts)
        sizes = np.diff(np.r_[starts, len(pose)])
        tie = np.flatnonzero(phi == np.repeat(mins, sizes))
        big = np.iinfo(np.int64).max
        cand = np.full(len(pose), big, dtype=np.int64)
        cand[tie] = original[tie]
        best_index = np.minimum.reduceat(cand, starts)
        if len(starts) != B:  # cannot happen: every pose keeps its best node
            raise RuntimeError("ClosestPointQuery lost a pose; please report this bug")
        point_object = self.points[best_index]
        point_world = transform_points(R, t, point_object)
        normal = self.sdf.evaluate(point_world)[1]
        return ClosestPointResult(
            phi=mins,
            index=best_index,
            point_object=point_object,
            point_world=point_world,
            normal=normal,
            n_evaluated=n_evals + B,
        )

    def points_below(self, poses, d_max: float) -> PointsBelowResult:
        """Every (pose, point) with ``phi <= d_max`` (exact: the same set as brute force)."""
        d_max = float(d_max)
        if not np.isfinite(d_max):
            raise ValueError(f"d_max must be finite (metres), got {d_max!r}")
        R, t = as_pose_arrays(poses)
        B = R.shape[0]
        pose, idx, phi, pw, n_evals = self._walk(R, t, d_max)
        hit = phi <= d_max
        pose, original, phi, pw = pose[hit], self._order[idx[hit]], phi[hit], pw[hit]
        order = np.lexsort((original, pose))
        pose, original, phi, pw = pose[order], original[order], phi[order], pw[order]
        normal = self.sdf.evaluate(pw)[1] if len(pw) else np.zeros((0, 3))
        return PointsBelowResult(
            pose_index=pose,
            point_index=original,
            phi=phi,
            point_world=pw,
            normal=normal,
            counts=np.bincount(pose, minlength=B),
            n_evaluated=n_evals + len(pw),
        )

    def __repr__(self) -> str:
        depths = [lv.depth for lv in self._levels]
        return f"ClosestPointQuery(n={self.n}, depths={depths}, lipschitz={self.lipschitz:.3g}, sdf={self.sdf!r})"


def _kd_order(P: np.ndarray, depth: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Permutation of the points into k-d tree order and the node boundaries per depth.

    Depth d has ``2^d`` nodes; node i covers ``order[starts[i]:starts[i+1]]`` and is split
    at its median along its widest axis into nodes ``2i`` and ``2i+1`` of depth ``d+1``.
    Every level is processed at once (one lexsort per level), not node by node.
    """
    n = len(P)
    order = np.arange(n)
    starts = np.array([0, n], dtype=np.int64)
    all_starts = [starts]
    for _ in range(depth):
        sizes = np.diff(starts)
        n_nodes = len(sizes)
        node_of = np.repeat(np.arange(n_nodes), sizes)
        X = P[order]
        nonempty = sizes > 0
        s_ne = starts[:-1][nonempty]
        lo = np.zeros((n_nodes, 3))
        hi = np.zeros((n_nodes, 3))
        lo[nonempty] = np.minimum.reduceat(X, s_ne, axis=0)
        hi[nonempty] = np.maximum.reduceat(X, s_ne, axis=0)
        axis = np.argmax(hi - lo, axis=1)
        key = X[np.arange(n), axis[node_of]]
        order = order[np.lexsort((key, node_of))]
        mid = (starts[:-1] + starts[1:]) // 2
        starts = np.stack([starts[:-1], mid], axis=1).reshape(-1)
        starts = np.append(starts, n)
        all_starts.append(starts)
    return order, all_starts


def brute_force_closest(
    points: np.ndarray, sdf: SignedDistanceField, poses, chunk: int = 1 << 20
) -> ClosestPointResult:
    """Reference implementation: evaluate every point at every pose (for tests/benchmarks)."""
    P = as_points(points, "points")
    R, t = as_pose_arrays(poses)
    B, n = R.shape[0], len(P)
    phi = np.empty(B)
    index = np.empty(B, dtype=np.int64)
    per = max(1, chunk // max(1, n))
    for b0 in range(0, B, per):
        b1 = min(B, b0 + per)
        m = b1 - b0
        pose = np.repeat(np.arange(b0, b1), n)
        pw = transform_points(R, t, np.tile(P, (m, 1)), pose)
        vals = sdf.distance(pw).reshape(m, n)
        index[b0:b1] = vals.argmin(axis=1)
        phi[b0:b1] = vals[np.arange(m), index[b0:b1]]
    point_object = P[index]
    point_world = transform_points(R, t, point_object)
    normal = sdf.evaluate(point_world)[1]
    return ClosestPointResult(phi, index, point_object, point_world, normal, B * n)
