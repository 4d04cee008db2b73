"""Contact-selection oracles of STOCS (the paper's Alg. 2 and its variants).

Index sets are per-time-step integer arrays of indices into the object's point cloud
``P`` (object frame). They only grow: an oracle returns the old indices followed by the
new ones, which is what :meth:`stocs_pin.mpcc.InnerMPCC.transfer` relies on.

=========================  ==================================================================
oracle                     adds to ``Y_t``
=========================  ==================================================================
``MVO``                    the closest / deepest point of every step, at every step
``TAMVO``                  the closest point of step t, at t only
``TAMVO_SD``               also the closest points of ``X_t`` perturbed by ``+-n_s`` along
                           the 6 tangent directions (12 perturbations per magnitude)
``TAMVO_TS``               the closest points of the steps ``t' in [t - n_t, t + n_t]``
``TAMVO_SD_TS``            both (the paper's default and ours)
``ALL``                    every point of P at every step (plain CITO)
=========================  ==================================================================

A point is a candidate only if its signed distance is below ``d_max``, and it is not added
to ``Y_t`` if it lies within ``uniqueness`` (object frame) of a point already there.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from scipy.spatial import cKDTree

from .geometry.sdf import SignedDistanceField, exact_minima


# Plain CITO (the ALL oracle) on more points than this per step is refused: the MPCC
# would have millions of variables.
ALL_POINTS_LIMIT = 2000


class OracleKind(enum.Enum):
    """Which oracle; see the module docstring for the maths."""

    MVO = "MVO"
    TAMVO = "TAMVO"
    TAMVO_SD = "TAMVO+SD"
    TAMVO_TS = "TAMVO+TS"
    TAMVO_SD_TS = "TAMVO+SD+TS"
    ALL = "ALL"

    @classmethod
    def parse(cls, text: str) -> OracleKind:
        key = text.strip().upper().replace("_", "+").replace("-", "+")
        for kind in cls:
            if kind.value == key:
                return kind
        raise ValueError(f"unknown oracle {text!r}; choose one of {[k.value for k in cls]}")

    @property
    def spatial_disturbance(self) -> bool:
        return self in (OracleKind.TAMVO_SD, OracleKind.TAMVO_SD_TS)

    @property
    def time_smoothing(self) -> bool:
        return self in (OracleKind.TAMVO_TS, OracleKind.TAMVO_SD_TS)


@dataclass(frozen=True)
class OracleOptions:
    """Parameters of the oracles (defaults: the paper's).

    Attributes:
        kind: which oracle. Default TAMVO+SD+TS.
        d_max: largest signed distance of a candidate point, m. Default 1e-2.
        uniqueness: points closer than this to an index point are not added, m. Default 1e-3.
        time_smoothing: ``n_t``, steps on each side shared by TS. Default 1.
        spatial_disturbances: magnitudes ``N_s`` of the SD perturbations (m for
            translations, rad for rotations). Default (1e-2,).
    """

    kind: OracleKind = OracleKind.TAMVO_SD_TS
    d_max: float = 1e-2
    uniqueness: float = 1e-3
    time_smoothing: int = 1
    spatial_disturbances: tuple[float, ...] = field(default_factory=lambda: (1e-2,))

    def __post_init__(self):
        if isinstance(self.kind, str):
            object.__setattr__(self, "kind", OracleKind.parse(self.kind))
        if not np.isfinite(self.d_max):
            raise ValueError(f"d_max must be finite, got {self.d_max}")
        if not self.uniqueness >= 0:
            raise ValueError(f"uniqueness must be >= 0, got {self.uniqueness}")
        if int(self.time_smoothing) != self.time_smoothing or self.time_smoothing < 0:
            raise ValueError(f"time_smoothing must be an integer >= 0, got {self.time_smoothing}")
        disturbances = tuple(float(v) for v in self.spatial_disturbances)
        if any(not (np.isfinite(v) and v > 0) for v in disturbances):
            raise ValueError(f"spatial_disturbances must be positive, got {disturbances}")
        object.__setattr__(self, "spatial_disturbances", disturbances)


class ClosestPoints:
    """Closest / deepest cloud point for batches of poses: exact, vectorised.

    Uses the geometry layer's pruned query when available, else a chunked brute force.
    """

    def __init__(self, cloud: np.ndarray, environment: SignedDistanceField):
        self.cloud = np.ascontiguousarray(cloud, dtype=np.float64)
        self.environment = environment
        self._query = None
        # The loop's convergence test and the result ask for the same iterate's penetration:
        # the last answer is kept, keyed by the exact bytes of the poses.
        self._last_penetration: tuple[bytes, float] | None = None
        try:  # the pruned hierarchy of the geometry layer
            from .geometry.query import ClosestPointQuery

            self._query = ClosestPointQuery(self.cloud, environment)
        except ImportError:
            self._query = None

    def __call__(self, rotations: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``(min_phi (B,), argmin index (B,))`` for poses ``R (B,3,3)``, ``x (B,3)``."""
        if self._query is not None:
            res = self._query.query((rotations, positions))
            return np.asarray(res.phi), np.asarray(res.index)
        B, n = len(positions), len(self.cloud)
        chunk = max(1, int(2_000_000 // max(n, 1)))
        dist = np.empty(B)
        index = np.empty(B, dtype=np.int64)
        for s in range(0, B, chunk):  # chunks of poses bound the memory; no loop over points
            R, x = rotations[s : s + chunk], positions[s : s + chunk]
            world = np.einsum("bij,nj->bni", R, self.cloud) + x[:, None, :]
            phi = self.environment.distance(world.reshape(-1, 3)).reshape(len(x), n)
            index[s : s + chunk] = np.argmin(phi, axis=1)
            dist[s : s + chunk] = phi[np.arange(len(x)), index[s : s + chunk]]
        return dist, index

    def deepest_penetration(self, rotations: np.ndarray, positions: np.ndarray, exact: bool = False) -> float:
        """``max(0, -min phi)`` over the whole cloud and all poses, m; with ``exact``, at
        each pose the broad phase puts into the environment, the exact distances of its
        deepest points decide (:func:`~stocs_pin.geometry.sdf.exact_deepest`)."""
        key = (b"\x01" if exact else b"\x00") + np.ascontiguousarray(rotations, np.float64).tobytes() \
            + np.ascontiguousarray(positions, np.float64).tobytes()
        if self._last_penetration is not None and self._last_penetration[0] == key:
            return self._last_penetration[1]
        value = self._deepest_penetration(rotations, positions, exact)
        self._last_penetration = (key, value)
        return value

    def _deepest_penetration(self, rotations: np.ndarray, positions: np.ndarray, exact: bool) -> float:
        dist, _ = self(rotations, positions)
        if exact and (dist < 0.0).any():
            dist = np.array(dist, dtype=np.float64)  # the query's own array stays as it is
            inside = np.flatnonzero(dist < 0.0)
            if self._query is not None:  # the pruned walk finds the points below zero
                hits = self._query.points_below((rotations[inside], positions[inside]), 0.0)
                world, phi, group = hits.point_world, hits.phi, hits.pose_index
            else:
                world = np.einsum("bij,nj->bni", rotations[inside], self.cloud) + positions[inside][:, None, :]
                phi = self.environment.distance(world.reshape(-1, 3))
                group = np.repeat(np.arange(len(inside)), len(self.cloud))
                below = phi <= 0.0  # as points_below
                world, phi, group = world.reshape(-1, 3)[below], phi[below], group[below]
            exact = exact_minima(self.environment, world, phi, group, len(inside))[0]
            # A pose the walk found no point below zero for keeps the grid's value.
            dist[inside] = np.where(np.isinf(exact), dist[inside], exact)
        return float(np.maximum(0.0, -dist.min()))  # NaN stays NaN


def _disturbed_poses(rotations, positions, magnitudes):
    """The 12 perturbations per magnitude of each pose: +-n along world x, y, z and
    +-n rad about the object's own axes. Returns arrays (T, D, 3, 3), (T, D, 3)."""
    T = len(positions)
    Rs, xs = [], []
    for n in magnitudes:
        for axis in range(3):
            for sign in (1.0, -1.0):
                step = np.zeros(3)
                step[axis] = sign * n
                Rs.append(rotations)
                xs.append(positions + step)
                rot = pin.exp3(step)
                Rs.append(rotations @ rot)
                xs.append(positions)
    D = len(Rs)
    return np.stack(Rs, axis=1).reshape(T, D, 3, 3), np.stack(xs, axis=1).reshape(T, D, 3)


def select(
    options: OracleOptions,
    closest: ClosestPoints,
    rotations: np.ndarray,
    positions: np.ndarray,
    index_sets: list[np.ndarray],
    keep_deeper_than: float | None = None,
) -> list[np.ndarray]:
    """One oracle call: ``index_sets`` (per step, cloud indices) grown by the oracle.

    Args:
        options: oracle kind and parameters.
        closest: closest-point query of the object's cloud against the environment.
        rotations, positions: the current poses, (T, 3, 3) and (T, 3).
        index_sets: the previous index sets Y^{k-1}_t.
        keep_deeper_than: a step's closest point at its own pose that penetrates deeper
            than this (m) is added even within ``uniqueness`` of an index point, which
            evidently does not keep it out. None (the paper's rule): never.
    """
    T = len(positions)
    cloud = closest.cloud
    if options.kind is OracleKind.ALL:
        if len(cloud) > ALL_POINTS_LIMIT:
            raise ValueError(
                f"the ALL oracle puts every point at every step: {len(cloud)} points x {T} steps "
                f"is beyond plain CITO's reach (limit {ALL_POINTS_LIMIT} points); subsample the cloud"
            )
        everything = np.arange(len(cloud))
        return [_append_unique(cloud, old, everything, -1.0) for old in index_sets]
    # Candidates per step (Alg. 2, lines 3-12), all poses in one batched query.
    R_all, x_all = [rotations[:, None]], [positions[:, None]]
    if options.kind.spatial_disturbance:
        Rd, xd = _disturbed_poses(rotations, positions, options.spatial_disturbances)
        R_all.append(Rd)
        x_all.append(xd)
    R_all = np.concatenate(R_all, axis=1)
    x_all = np.concatenate(x_all, axis=1)
    n_per = R_all.shape[1]
    dist, index = closest(R_all.reshape(-1, 3, 3), x_all.reshape(-1, 3))
    dist, index = dist.reshape(T, n_per), index.reshape(T, n_per)
    candidates = [index[t][dist[t] < options.d_max] for t in range(T)]
    # Column 0 is each step's own pose (the disturbed poses follow).
    none = np.zeros(0, dtype=np.int64)
    forced = [index[t, :1][dist[t, :1] < -keep_deeper_than] if keep_deeper_than is not None else none
              for t in range(T)]
    if options.kind is OracleKind.MVO:
        shared = np.concatenate(candidates) if candidates else np.zeros(0, np.int64)
        candidates = [shared] * T
    elif options.kind.time_smoothing:
        n_t = options.time_smoothing
        candidates = [
            np.concatenate(candidates[max(0, t - n_t) : min(T, t + n_t + 1)]) for t in range(T)
        ]
    return [_append_unique(cloud, index_sets[t], candidates[t], options.uniqueness, forced[t])
            for t in range(T)]


def _append_unique(cloud: np.ndarray, old: np.ndarray, new: np.ndarray, eps: float,
                   forced: np.ndarray | None = None) -> np.ndarray:
    """``old`` followed by the points of ``new`` farther than ``eps`` from every kept point
    (first occurrence wins; eps < 0 keeps all distinct indices); points of ``forced`` (a
    subset of ``new``) are kept regardless of ``eps``."""
    old = np.asarray(old, dtype=np.int64)
    new = np.unique(np.asarray(new, dtype=np.int64))
    new = new[~np.isin(new, old)]
    if eps < 0 or len(new) == 0:
        return np.concatenate([old, new])
    forced = np.zeros(0, dtype=np.int64) if forced is None else np.asarray(forced, dtype=np.int64)
    kept = list(old)
    kept_pts = cloud[old] if len(old) else np.zeros((0, 3))
    for i in new:  # a handful of candidates per step: not a hot loop over the cloud
        p = cloud[i]
        if len(kept_pts) and np.min(np.linalg.norm(kept_pts - p, axis=1)) <= eps and i not in forced:
            continue
        kept.append(i)
        kept_pts = np.vstack([kept_pts, p])
    return np.asarray(kept, dtype=np.int64)


def cancel_rate(v: np.ndarray, normals: np.ndarray, friction: float) -> np.ndarray:
    """``max over unit F in the friction cone of -F . v``, per row: (n, 3) -> (n,).

    The cone has axis ``normals`` (any length) and half-angle ``atan(friction)``; for a
    direction ``-v`` at angle ``a`` from the axis the best unit force is at angle
    ``max(0, a - atan mu)`` from ``-v``.
    """
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    v_norm = np.linalg.norm(v, axis=1)
    cos_a = -np.einsum("ij,ij->i", v, n) / np.maximum(v_norm, 1e-300)
    angle = np.arccos(np.clip(cos_a, -1.0, 1.0))
    return v_norm * np.cos(np.maximum(0.0, angle - np.arctan(friction)))


def support_points(
    closest: ClosestPoints,
    rotations: np.ndarray,
    positions: np.ndarray,
    index_sets: list[np.ndarray],
    net_force: np.ndarray,
    net_torque: np.ndarray,
    com: np.ndarray,
    friction: float,
    force_scale: float,
    length_scale: float,
    d_max: float,
    uniqueness: float,
    per_step: int = 1,
    tolerance: float = 1e-6,
) -> list[np.ndarray]:
    """Index sets grown by the points that best cancel the unbalanced wrench.

    When the inner MPCC is locally infeasible, the balance rows keep a residual wrench
    ``(f_t, tau_t)`` at the steps whose index points cannot hold the object, and if
    nothing penetrates, the oracles above find nothing new. This is the pricing step of
    column generation: a contact force ``F`` at world offset ``b`` from the centre of mass
    changes the scaled residual by ``F . v`` with ``v = f/W + (tau/(W L)) x b / L``, so
    the best force in a point's friction cone (normal ``n``, half-angle ``atan mu``)
    reduces it at the rate ``|v| cos(max(0, angle(-v, n) - atan mu))``. At every step
    whose scaled residual exceeds ``tolerance``, the ``per_step`` cloud points with the
    largest positive rate are added, among those within ``d_max`` of the environment and
    farther than ``uniqueness`` from the step's index points.

    Args:
        closest: the cloud and environment.
        rotations, positions: the poses, (T, 3, 3) and (T, 3).
        index_sets: current index sets (cloud indices per step).
        net_force, net_torque: balance residuals, (T, 3), N and N m (world frame, torque
            about the centre of mass), e.g. from :meth:`InnerMPCC.balance_residuals`.
        com: centre of mass in the object frame.
        friction: environment friction coefficient.
        force_scale, length_scale: the weight m g (N) and object size (m) scaling the rows.
        d_max, uniqueness: as in :class:`OracleOptions`.
        per_step: points added per unbalanced step.
        tolerance: scaled residual below which a step counts as balanced.
    """
    cloud, env = closest.cloud, closest.environment
    f_s = net_force / force_scale
    tau_s = net_torque / (force_scale * length_scale)
    out = []
    for t, old in enumerate(index_sets):  # loop over time steps; points are vectorised
        old = np.asarray(old, dtype=np.int64)
        if max(np.abs(f_s[t]).max(), np.abs(tau_s[t]).max()) <= tolerance:
            out.append(old)
            continue
        R, x = rotations[t], positions[t]
        world = cloud @ R.T + x
        phi, grad = env.evaluate(world)
        near = np.flatnonzero(phi < d_max)
        if len(old) and len(near):
            gap, _ = cKDTree(cloud[old]).query(cloud[near])
            near = near[gap > uniqueness]
        b = (cloud[near] - com) @ R.T
        v = f_s[t] + np.cross(tau_s[t], b) / length_scale
        rate = cancel_rate(v, grad[near], friction)
        best = np.argsort(-rate)
        best = near[best[rate[best] > 0.0]]
        chosen: list[int] = []
        while len(best) and len(chosen) < per_step:  # per_step picks, each vectorised
            chosen.append(int(best[0]))
            best = best[np.linalg.norm(cloud[best] - cloud[best[0]], axis=1) > uniqueness]
        out.append(np.concatenate([old, np.asarray(chosen, dtype=np.int64)]))
    return out
