r"""The inner MPCC of STOCS for a fixed index set, with analytic sparse Jacobians.

Symbols (per time step t = 0..T-1, per index point y in Y_t, per robot contact j)

=================  ==========================================================================
``x_t, R_t``       object pose ``oMb_t`` (translation in world, rotation world <- object)
``v_t, w_t``       linear velocity of the object origin and angular velocity, world frame
``lam_n, lam_f``   environment normal force and k friction-pyramid edge forces (>= 0, N)
``gamma``          slip-speed multiplier of maximal dissipation (>= 0, m/s)
``s_phi``          slack ``= phi(x_t + R_t y)`` (>= 0 is non-penetration)
``s_cone``         slack ``= mu lam_n - sum(lam_f)`` (>= 0 is the friction pyramid)
``s_slip``         slacks ``= gamma + d_k . (v_t + w_t x R_t y)`` (>= 0), one per edge
``u_n, u_f``       robot normal and k edge forces on contact j, object frame (>= 0, N)
=================  ==========================================================================

Constraints: backward Euler ``x_t = x_{t-1} + dt v_t``, ``R_t = exp3(dt w_t) R_{t-1}``;
quasi-dynamic Newton-Euler balance about the centre of mass
``sum f + m g - m v_t/dt = 0`` and ``sum (p - c) x f - R I R^T w_t / dt = 0`` (static at
t = 0, where ``v_0 = w_0 = 0``); the slack definitions above; complementarity pairs
``(lam_n, s_phi)``, ``(lam_f_k, s_slip_k)``, ``(gamma, s_cone)`` relaxed Scholtes-style as
``a * b <= eps``; the robot pyramids; start/goal relaxations; box bounds.

Steps live in the tangent space of R^3 x SO(3): ``x <- x + dx`` (world) and
``R <- R exp3(omega)`` (object frame). Derivatives of a body point ``p = x + R y`` are
then ``dp/ddx = I`` and ``dp/domega = -R [y]_x``.

**Contact frames.** The normal ``n = grad phi / |grad phi|`` and the pyramid edges ``d_k``
of each index point are evaluated from the SDF at the iterate
(:meth:`InnerMPCC.refresh_frames`). By default they are *parameters* of each
linearisation, refreshed at every SQP iteration: the Jacobians are exact for the problem
with frozen frames (what the default finite-difference tests check) and neglect only how
friction directions turn with the point on curved environments. With
``frame_derivatives=True`` they also include ``dn/dp = (I - n n^T) H / |grad phi|`` (``H``
the SDF's Hessian) and ``dd_k/dp`` through the tangent basis, exact for the problem whose
frames follow the points (tested by re-evaluating the frames at every perturbation). That
model is nonsmooth on baked grids, whose interpolated gradient jumps between cells, so it
is off by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.sparse as sp

from .problem import TrajectoryProblem

INF = 1e20  # proxsuite's "no bound"

# Per-step block: pose step, then twist.
DX, OMEGA, VEL, ANG = 0, 3, 6, 9
STEP_HEADER = 12


def skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrices: (..., 3) -> (..., 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def tangent_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents ``(t1, t2)`` with ``(t1, t2, n)`` right-handed, for (n, 3) normals.

    The helper axis is the world axis least aligned with n, so the basis is smooth except
    where that choice switches.
    """
    n = normals
    helper = np.zeros_like(n)
    helper[np.arange(n.shape[0]), np.argmin(np.abs(n), axis=1)] = 1.0
    t1 = np.cross(helper, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def frame_derivatives(normals: np.ndarray, grad_norm: np.ndarray, hessian: np.ndarray,
                      n_edges: int) -> tuple[np.ndarray, np.ndarray]:
    """How the unit normal and the pyramid edges turn with the contact point.

    With ``n = g / |g|``: ``dn/dp = (I - n n^T) H / |g|``; the edges follow through the
    tangent basis of :func:`tangent_basis` (helper axis held fixed). Returns ``dn/dp``
    (N, 3, 3) and ``dd_k/dp`` (N, k, 3, 3).
    """
    n = normals
    eye = np.eye(3)
    dn = (eye - n[:, :, None] * n[:, None, :]) @ hessian / grad_norm[:, None, None]
    helper = np.zeros_like(n)
    helper[np.arange(n.shape[0]), np.argmin(np.abs(n), axis=1)] = 1.0
    u = np.cross(helper, n)
    nu = np.linalg.norm(u, axis=1)
    t1 = u / nu[:, None]
    dt1 = (eye - t1[:, :, None] * t1[:, None, :]) / nu[:, None, None] @ skew(helper)
    dt2 = -skew(t1) + skew(n) @ dt1
    angles = 2.0 * np.pi * np.arange(n_edges) / n_edges
    dd_dn = np.cos(angles)[None, :, None, None] * dt1[:, None] + np.sin(angles)[None, :, None, None] * dt2[:, None]
    return dn, dd_dn @ dn[:, None]


def pyramid_edges(normals: np.ndarray, n_edges: int) -> np.ndarray:
    """Unit friction-pyramid edge directions, evenly spaced in the tangent plane: (n, k, 3)."""
    t1, t2 = tangent_basis(normals)
    angles = 2.0 * np.pi * np.arange(n_edges) / n_edges
    return np.cos(angles)[None, :, None] * t1[:, None, :] + np.sin(angles)[None, :, None] * t2[:, None, :]


class VariableLayout:
    """Index map of the inner problem's variables.

    The vector is ordered by time step (block-banded structure): for step t,
    ``[dx(3), omega(3), v(3), w(3), robot (n_r, k+1), points (n_t, P)]``. The first six
    slots of each step hold the pose *step* in a QP; in an iterate's value vector they are
    unused zeros (the poses themselves are kept as arrays).

    Per-point fields (offsets into a point block of size P): ``LAM_N``, ``LAM_F`` (k),
    ``S_PHI``, ``S_CONE`` and, with sliding, ``GAMMA`` and ``S_SLIP`` (k).
    """

    def __init__(self, points_per_step: list[int], n_robot: int, n_edges: int, sliding: bool):
        self.n_steps = len(points_per_step)
        self.points_per_step = np.asarray(points_per_step, dtype=np.int64)
        self.n_robot = int(n_robot)
        self.n_edges = k = int(n_edges)
        self.sliding = bool(sliding)
        self.LAM_N = 0
        self.LAM_F = 1 + np.arange(k)
        self.S_PHI = k + 1
        self.S_CONE = k + 2
        self.GAMMA = k + 3
        self.S_SLIP = k + 4 + np.arange(k)
        self.point_size = 2 * k + 4 if sliding else k + 3
        self.robot_size = k + 1
        step_sizes = STEP_HEADER + self.n_robot * self.robot_size + self.points_per_step * self.point_size
        self.step_base = np.concatenate([[0], np.cumsum(step_sizes)[:-1]]).astype(np.int64)
        self.size = int(step_sizes.sum())
        # Flattened index points: step of each and base index of its block.
        self.point_step = np.repeat(np.arange(self.n_steps), self.points_per_step)
        first = np.concatenate([[0], np.cumsum(self.points_per_step)[:-1]])
        local = np.arange(self.n_points) - first[self.point_step]
        self.point_base = (
            self.step_base[self.point_step]
            + STEP_HEADER
            + self.n_robot * self.robot_size
            + local * self.point_size
        )
        # Robot blocks, (T, n_r).
        self.robot_base = (
            self.step_base[:, None] + STEP_HEADER + np.arange(self.n_robot)[None, :] * self.robot_size
        )

    @property
    def n_points(self) -> int:
        return int(self.points_per_step.sum())

    def step(self, field_offset: int) -> np.ndarray:
        """Index of a 3-vector header field (DX, OMEGA, VEL, ANG) for every step: (T, 3)."""
        return self.step_base[:, None] + field_offset + np.arange(3)[None, :]

    def point(self, offset) -> np.ndarray:
        """Index of a per-point field for every index point: (N,) or (N, len(offset))."""
        offset = np.asarray(offset)
        if offset.ndim == 0:
            return self.point_base + int(offset)
        return self.point_base[:, None] + offset[None, :]

    def robot(self) -> np.ndarray:
        """Index of the robot forces ``[u_n, u_f...]``: (T, n_r, k+1)."""
        return self.robot_base[:, :, None] + np.arange(self.robot_size)[None, None, :]

    def slack_mask(self) -> np.ndarray:
        """True for the slack variables (s_phi, s_cone, s_slip)."""
        mask = np.zeros(self.size, dtype=bool)
        if self.n_points:
            mask[self.point(self.S_PHI)] = True
            mask[self.point(self.S_CONE)] = True
            if self.sliding:
                mask[self.point(self.S_SLIP).ravel()] = True
        return mask

    def pose_mask(self) -> np.ndarray:
        mask = np.zeros(self.size, dtype=bool)
        mask[self.step(DX).ravel()] = True
        mask[self.step(OMEGA).ravel()] = True
        return mask


@dataclass
class Iterate:
    """A point of the inner problem: poses as arrays plus the Euclidean variable vector.

    Attributes:
        positions: (T, 3) world positions of the object origin.
        rotations: (T, 3, 3) rotation matrices world <- object.
        values: (layout.size,) Euclidean variables; the pose-step slots are zero.
    """

    positions: np.ndarray
    rotations: np.ndarray
    values: np.ndarray

    def copy(self) -> Iterate:
        return Iterate(self.positions.copy(), self.rotations.copy(), self.values.copy())

    @property
    def poses(self) -> list[pin.SE3]:
        return [pin.SE3(R, x) for R, x in zip(self.rotations, self.positions)]


def interpolate_poses(start: pin.SE3, goal: pin.SE3, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses interpolated start -> goal on R^3 x SO(3) (linear position, geodesic rotation)."""
    s = np.linspace(0.0, 1.0, n_steps)
    positions = (1 - s)[:, None] * start.translation + s[:, None] * goal.translation
    log_rel = pin.log3(start.rotation.T @ goal.rotation)
    rotations = np.array([start.rotation @ pin.exp3(si * log_rel) for si in s])
    return positions, rotations


@dataclass
class Linearization:
    """Linearised constraints in the step ``d``: ``A d = b``, ``l <= C d <= u``.

    ``A``, ``C`` are CSC matrices with rows already scaled; ``eq_scale`` and ``in_scale``
    give those row scales for reporting.
    """

    A: sp.csc_matrix
    b: np.ndarray
    C: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray


class _Triplets:
    """Accumulates COO triplets from dense blocks (vectorised, no per-row Python loop)."""

    def __init__(self):
        self.rows, self.cols, self.vals = [], [], []

    def add(self, rows, cols, vals):
        rows, cols, vals = np.broadcast_arrays(
            np.asarray(rows)[..., :, None], np.asarray(cols)[..., None, :], np.asarray(vals, dtype=float)
        )
        self.rows.append(rows.ravel())
        self.cols.append(cols.ravel())
        self.vals.append(vals.ravel())

    def matrix(self, shape) -> sp.csc_matrix:
        if not self.rows:
            return sp.csc_matrix(shape)
        return sp.csc_matrix(
            (np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
            shape=shape,
        )


class InnerMPCC:
    """The finite MPCC ``P(Y)`` for index sets ``Y_t`` (object-frame points, per step).

    Args:
        problem: the trajectory problem.
        index_points: list of T arrays (n_t, 3) of object-frame index points; ``n_t`` may be 0.
        frame_derivatives: include how contact normals and friction edges turn with the
            points in the Jacobians (exact for the problem whose frames follow the points).
            Off by default: on baked grid SDFs the interpolated gradient jumps from cell to
            cell, which makes that problem nonsmooth, and the SQP converges more reliably on
            the frozen-frame model refreshed every iteration.
    """

    def __init__(self, problem: TrajectoryProblem, index_points: list[np.ndarray],
                 frame_derivatives: bool = False):
        if len(index_points) != problem.n_steps:
            raise ValueError(
                f"index_points must have one entry per time step ({problem.n_steps}), "
                f"got {len(index_points)}"
            )
        pts = []
        for t, p in enumerate(index_points):
            p = np.asarray(p, dtype=np.float64).reshape(-1, 3) if np.size(p) else np.zeros((0, 3))
            if not np.all(np.isfinite(p)):
                raise ValueError(f"index points at step {t} must be finite")
            pts.append(p)
        self.problem = problem
        self.frame_derivatives = bool(frame_derivatives)
        self.index_points = pts
        self.layout = VariableLayout(
            [p.shape[0] for p in pts], problem.n_robot, problem.friction_edges, problem.sliding
        )
        self.points = np.concatenate(pts, axis=0) if pts else np.zeros((0, 3))
        k = problem.friction_edges
        if problem.robot is not None:
            self.robot_edges = pyramid_edges(problem.robot.normals, k)  # (n_r, k, 3) object frame
            # Object-frame force directions of [u_n, u_f...]: (n_r, k+1, 3).
            self.robot_dirs = np.concatenate([problem.robot.normals[:, None, :], self.robot_edges], axis=1)
            self.robot_arm = problem.robot.points - problem.body.com  # (n_r, 3)
            self.robot_moment_dirs = np.cross(self.robot_arm[:, None, :], self.robot_dirs)
        self.fixed_zero: np.ndarray | None = None  # boolean mask, set while polishing
        self.normals = np.zeros((self.layout.n_points, 3))
        self.normals[:, 2] = 1.0
        self.edges = pyramid_edges(self.normals, k)
        self.dnormals = np.zeros((self.layout.n_points, 3, 3))
        self.dedges = np.zeros((self.layout.n_points, k, 3, 3))
        self._scales()

    # ------------------------------------------------------------------ set-up
    def _scales(self):
        pb = self.problem
        weight = max(pb.weight, 1e-9)
        size = pb.body.size
        self.force_scale = weight
        self.length_scale = size
        self.speed_scale = size / pb.dt

    def variable_scale(self) -> np.ndarray:
        """A typical magnitude of each variable, for the proximal weights of the QP."""
        L = self.layout
        s = np.ones(L.size)
        s[L.step(DX).ravel()] = self.length_scale
        s[L.step(OMEGA).ravel()] = 1.0
        s[L.step(VEL).ravel()] = self.speed_scale
        s[L.step(ANG).ravel()] = 1.0 / self.problem.dt
        if L.n_robot:
            s[L.robot().ravel()] = self.force_scale
        if L.n_points:
            s[L.point(L.LAM_N)] = self.force_scale
            s[L.point(L.LAM_F).ravel()] = self.force_scale
            s[L.point(L.S_PHI)] = self.length_scale
            s[L.point(L.S_CONE)] = self.force_scale
            if L.sliding:
                s[L.point(L.GAMMA)] = self.speed_scale
                s[L.point(L.S_SLIP).ravel()] = self.speed_scale
        return s

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds on the Euclidean variables (pose slots: +-INF)."""
        L, pb = self.layout, self.problem
        lo = np.full(L.size, -INF)
        hi = np.full(L.size, INF)
        vel, ang = L.step(VEL), L.step(ANG)
        lo[vel] = pb.bounds.velocity[0]
        hi[vel] = pb.bounds.velocity[1]
        lo[ang] = -pb.bounds.angular_velocity
        hi[ang] = pb.bounds.angular_velocity
        # The object starts at rest: no twist at t = 0.
        lo[vel[0]] = hi[vel[0]] = 0.0
        lo[ang[0]] = hi[ang[0]] = 0.0
        self._force_and_slack_bounds(lo, hi)
        if self.fixed_zero is not None:  # polishing: one member of each pair pinned at 0
            hi[self.fixed_zero] = 0.0
            lo[self.fixed_zero] = np.minimum(lo[self.fixed_zero], 0.0)
        return lo, hi

    def _force_and_slack_bounds(self, lo, hi) -> None:
        """Force boxes and the sign of slacks and slip multipliers, in place."""
        L, pb = self.layout, self.problem
        flo, fhi = pb.bounds.force
        if L.n_robot:
            idx = L.robot().ravel()
            lo[idx], hi[idx] = flo, fhi
            if pb.robot_force_limit is not None:  # per-step cap from the arm (robot.py)
                hi[L.robot()] = np.minimum(fhi, pb.robot_force_limit)[:, None, None]
        if L.n_points:
            forces = np.concatenate([L.point(L.LAM_N), L.point(L.LAM_F).ravel()])
            lo[forces], hi[forces] = flo, fhi
            slacks = [L.point(L.S_PHI), L.point(L.S_CONE)]
            if L.sliding:
                slacks += [L.point(L.GAMMA), L.point(L.S_SLIP).ravel()]
            lo[np.concatenate(slacks)] = 0.0

    def slack_mask(self) -> np.ndarray:
        return self.layout.slack_mask()

    def motion_mask(self) -> np.ndarray:
        """True for pose steps and twists."""
        L = self.layout
        mask = L.pose_mask()
        mask[L.step(VEL).ravel()] = True
        mask[L.step(ANG).ravel()] = True
        return mask

    def complementarity_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Global indices ``(a, b)`` of the complementarity pairs ``0 <= a _|_ b >= 0``."""
        L = self.layout
        if not L.n_points:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        a = [L.point(L.LAM_N)]
        b = [L.point(L.S_PHI)]
        if L.sliding:
            a += [L.point(L.LAM_F).ravel(), L.point(L.GAMMA)]
            b += [L.point(L.S_SLIP).ravel(), L.point(L.S_CONE)]
        return np.concatenate(a), np.concatenate(b)

    # ------------------------------------------------------------------ iterates
    def initial_iterate(self, positions=None, rotations=None) -> Iterate:
        """Poses (default: interpolation start -> goal), zero forces and consistent slacks."""
        pb = self.problem
        if positions is None or rotations is None:
            positions, rotations = interpolate_poses(pb.start, pb.goal, pb.n_steps)
        it = Iterate(np.array(positions, float), np.array(rotations, float), np.zeros(self.layout.size))
        self.set_twists_from_poses(it)
        self.refresh_frames(it)
        self.reset_slacks(it, np.arange(self.layout.n_points))
        return it

    def set_twists_from_poses(self, it: Iterate) -> None:
        """Twists that satisfy backward Euler exactly for the iterate's poses.

        Starting consistent matters: with zero twists every slip multiplier starts at 0 and
        the first linearisation says nothing about sliding friction.
        """
        L, dt = self.layout, self.problem.dt
        v = np.zeros((L.n_steps, 3))
        w = np.zeros((L.n_steps, 3))
        v[1:] = np.diff(it.positions, axis=0) / dt
        for t in range(1, L.n_steps):  # loop over time steps only
            w[t] = pin.log3(it.rotations[t] @ it.rotations[t - 1].T) / dt
        lo, hi = self.bounds()
        it.values[L.step(VEL)] = np.clip(v, lo[L.step(VEL)], hi[L.step(VEL)])
        it.values[L.step(ANG)] = np.clip(w, lo[L.step(ANG)], hi[L.step(ANG)])

    def transfer(self, old: InnerMPCC, it: Iterate) -> Iterate:
        """Map an iterate of ``old`` (a subset index set, extended by appending) to this one.

        Existing variables keep their values. New points start with zero force, except at a
        step that had no point before: there the new points share the weight ``m g``
        equally as normal force. Slacks are set consistently with the current poses.
        """
        L, Lo = self.layout, old.layout
        if L.n_steps != Lo.n_steps or np.any(L.points_per_step < Lo.points_per_step):
            raise ValueError("index sets may only grow between inner problems")
        new = Iterate(it.positions.copy(), it.rotations.copy(), np.zeros(L.size))
        for off in (VEL, ANG):
            new.values[L.step(off)] = it.values[Lo.step(off)]
        if L.n_robot:
            new.values[L.robot()] = it.values[Lo.robot()]
        # Old point j at step t is point j at step t here.
        first_new = np.concatenate([[0], np.cumsum(L.points_per_step)[:-1]])
        first_old = np.concatenate([[0], np.cumsum(Lo.points_per_step)[:-1]])
        local_old = np.arange(Lo.n_points) - first_old[Lo.point_step]
        mapped = first_new[Lo.point_step] + local_old
        if Lo.n_points:
            if not np.allclose(self.points[mapped], old.points):
                raise ValueError("the new index set must extend the old one by appending points")
            rng = np.arange(Lo.point_size)
            new.values[L.point_base[mapped][:, None] + rng] = it.values[Lo.point_base[:, None] + rng]
        fresh = np.setdiff1d(np.arange(L.n_points), mapped)
        # At a step without any contact force yet, the fresh points share the weight. With
        # lambda = 0 and a gap phi > 0, the linearised complementarity lambda phi <= eps
        # would forbid both closing the gap and raising the force, and the first QPs of a
        # solve would be infeasible linearisations.
        # Every point of a bare step is fresh, so the share is m g / points_per_step.
        bare_fresh = fresh[Lo.points_per_step[L.point_step[fresh]] == 0]
        new.values[L.point(L.LAM_N)[bare_fresh]] = self.force_scale / L.points_per_step[L.point_step[bare_fresh]]
        self.refresh_frames(new)
        self.reset_slacks(new, fresh)
        return new

    def world_points(self, it: Iterate) -> np.ndarray:
        L = self.layout
        R = it.rotations[L.point_step]
        return it.positions[L.point_step] + np.einsum("nij,nj->ni", R, self.points)

    def index_penetration(self, it: Iterate) -> float:
        """Deepest penetration of the index points into the environment at ``it``, m
        (``max(0, -min phi)``; 0 without index points)."""
        if not self.layout.n_points:
            return 0.0
        return max(0.0, -float(self.problem.environment.distance(self.world_points(it)).min()))

    def refresh_frames(self, it: Iterate) -> None:
        """Re-evaluate each index point's contact normal and pyramid edges at ``it``."""
        if not self.layout.n_points:
            return
        env = self.problem.environment
        world = self.world_points(it)
        _, grad = env.evaluate(world)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        bad = norm[:, 0] < 1e-12
        grad = np.where(bad[:, None], np.array([0.0, 0.0, 1.0]), grad / np.maximum(norm, 1e-12))
        self.normals = grad
        self.edges = pyramid_edges(grad, self.problem.friction_edges)
        if self.frame_derivatives:
            hess = env.hessian(world)
            hess[bad] = 0.0
            self.dnormals, self.dedges = frame_derivatives(grad, np.maximum(norm[:, 0], 1e-12), hess,
                                                           self.problem.friction_edges)

    def reset_slacks(self, it: Iterate, which: np.ndarray) -> None:
        """Set the slacks of points ``which`` to their defining expressions, clipped at 0."""
        if len(which) == 0:
            return
        L = self.layout
        if L.sliding:
            # gamma = the largest slip speed against an edge, so that every slip slack is
            # >= 0 and the edge opposing the motion has slack 0 (maximal dissipation).
            it.values[L.point(L.GAMMA)[which]] = 0.0
            _, _, slip0 = self._slack_definitions(it)
            it.values[L.point(L.GAMMA)[which]] = np.maximum(0.0, -slip0[which].min(axis=1))
        phi, cone, slip = self._slack_definitions(it)
        pairs = [(L.S_PHI, phi), (L.S_CONE, cone)]
        if L.sliding:
            pairs.append((L.S_SLIP, slip))
        for offset, vals in pairs:
            it.values[L.point(offset)[which]] = np.maximum(vals[which], 0.0)

    def retract(self, it: Iterate, step: np.ndarray, alpha: float) -> Iterate:
        """``x <- x + a dx``, ``R <- R exp3(a omega)``, other variables ``z <- z + a dz``."""
        L = self.layout
        new = it.copy()
        new.positions += alpha * step[L.step(DX)]
        omega = alpha * step[L.step(OMEGA)]
        for t in range(L.n_steps):  # T <= a few tens: a loop over time steps only
            new.rotations[t] = it.rotations[t] @ pin.exp3(omega[t])
        mask = ~L.pose_mask()
        new.values[mask] += alpha * step[mask]
        return new

    # ------------------------------------------------------------------ constraints
    def _point_quantities(self, it: Iterate):
        L = self.layout
        R = it.rotations[L.point_step]  # (N, 3, 3)
        Ry = np.einsum("nij,nj->ni", R, self.points)
        return R, Ry

    def _slack_definitions(self, it: Iterate, phi: np.ndarray | None = None):
        """Values the slacks must equal: ``(phi, mu lam_n - sum lam_f, gamma + d_k . v_p)``;
        the last is None without sliding."""
        L, pb = self.layout, self.problem
        z = it.values
        if phi is None:
            phi = pb.environment.distance(self.world_points(it))
        cone = pb.friction * z[L.point(L.LAM_N)] - z[L.point(L.LAM_F)].sum(axis=1)
        slip = None
        if L.sliding:
            _, Ry = self._point_quantities(it)
            v = z[L.step(VEL)][L.point_step]
            w = z[L.step(ANG)][L.point_step]
            vp = v + np.cross(w, Ry)
            slip = z[L.point(L.GAMMA)][:, None] + np.einsum("nkj,nj->nk", self.edges, vp)
        return phi, cone, slip

    def contact_forces(self, it: Iterate) -> np.ndarray:
        """World environment force at each index point: (N, 3)."""
        L = self.layout
        z = it.values
        return z[L.point(L.LAM_N)][:, None] * self.normals + np.einsum(
            "nk,nkj->nj", z[L.point(L.LAM_F)], self.edges
        )

    def robot_forces(self, it: Iterate) -> np.ndarray:
        """Object-frame robot force at each contact and step: (T, n_r, 3)."""
        if not self.layout.n_robot:
            return np.zeros((self.layout.n_steps, 0, 3))
        u = it.values[self.layout.robot()]  # (T, n_r, k+1)
        return np.einsum("tjk,jkd->tjd", u, self.robot_dirs)

    def evaluate(self, it: Iterate, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Constraint values: ``(c_eq, c_in, l_in, u_in)``, rows unscaled.

        The equality residual ``c_eq`` should be 0; the inequality rows must satisfy
        ``l_in <= c_in <= u_in``. Variable bounds are not included (they are kept satisfied).
        """
        eq, ineq, _ = self._assemble(it, eps, jacobian=False)
        return eq, ineq[0], ineq[1], ineq[2]

    def balance_residuals(self, it: Iterate) -> tuple[np.ndarray, np.ndarray]:
        """Net force (N) and torque about the centre of mass (N m) on the object at each
        step, world frame, (T, 3) each: the residual of the balance rows (0 when balanced).
        Adding a contact force ``F`` at world offset ``b`` from the centre of mass changes
        them by ``F`` and ``b x F``."""
        eq, _, _ = self._assemble(it, 0.0, jacobian=False)
        bal = eq[: 6 * self.layout.n_steps].reshape(-1, 6)
        return bal[:, :3].copy(), bal[:, 3:].copy()

    def linearize(self, it: Iterate, eps: float) -> tuple:
        """``(c_eq, J_eq, c_in, J_in, l_in, u_in)`` at ``it`` (unscaled rows, CSC Jacobians)."""
        eq, ineq, jac = self._assemble(it, eps, jacobian=True)
        return eq, jac[0], ineq[0], jac[1], ineq[1], ineq[2]

    def row_scales(self) -> tuple[np.ndarray, np.ndarray]:
        """Scale factors making every equality/inequality row dimensionless (~1)."""
        return self._eq_scale, self._in_scale

    def _assemble(self, it: Iterate, eps: float, jacobian: bool):
        L, pb = self.layout, self.problem
        T, N, k, nr = L.n_steps, L.n_points, L.n_edges, L.n_robot
        z = it.values
        m, I_b, c_b = pb.body.mass, pb.body.inertia, pb.body.com
        dt = pb.dt
        dyn = np.arange(T) > 0 if pb.quasi_dynamic else np.zeros(T, dtype=bool)
        R_t = it.rotations
        Jeq, Jin = _Triplets(), _Triplets()
        eq_vals, eq_scale, in_vals, in_lo, in_hi, in_scale = [], [], [], [], [], []
        row = 0

        # ---------------- balance (6 per step)
        v_t, w_t = z[L.step(VEL)], z[L.step(ANG)]
        force = np.tile(m * pb.gravity, (T, 1)) - (m / dt) * v_t * dyn[:, None]
        I_w = R_t @ I_b @ np.swapaxes(R_t, 1, 2)
        torque = -np.einsum("tij,tj->ti", I_w, w_t) / dt * dyn[:, None]
        dforce_domega = np.zeros((T, 3, 3))
        dtorque_domega = np.zeros((T, 3, 3))
        if nr:
            u = z[L.robot()]  # (T, nr, k+1)
            a = np.einsum("tjk,jkd->tjd", u, self.robot_dirs)  # object frame
            mom = np.cross(self.robot_arm[None], a)
            a_sum, mom_sum = a.sum(axis=1), mom.sum(axis=1)
            force += np.einsum("tij,tj->ti", R_t, a_sum)
            torque += np.einsum("tij,tj->ti", R_t, mom_sum)
            dforce_domega += -R_t @ skew(a_sum)
            dtorque_domega += -R_t @ skew(mom_sum)
        if N:
            R, Ry = self._point_quantities(it)
            b_w = Ry - np.einsum("nij,j->ni", R, c_b)  # R (y - c)
            F = self.contact_forces(it)
            np.add.at(force, L.point_step, F)
            np.add.at(torque, L.point_step, np.cross(b_w, F))
            # d(R b x F)/domega = [F]x R [b]x (F frozen in world)
            yb = self.points - c_b
            np.add.at(dtorque_domega, L.point_step, skew(F) @ R @ skew(yb))
        u_b = np.einsum("tji,tj->ti", R_t, w_t)  # R^T w
        dIw = R_t @ (I_b @ skew(u_b) - skew(u_b @ I_b.T))
        dtorque_domega -= dIw / dt * dyn[:, None, None]
        # Rows of step t: 6t..6t+2 force, 6t+3..6t+5 torque.
        eq_vals.append(np.concatenate([force, torque], axis=1))
        eq_scale.append(
            np.repeat([[1 / self.force_scale] * 3 + [1 / (self.force_scale * self.length_scale)] * 3], T, axis=0)
        )
        bal_rows = row + 6 * np.arange(T)[:, None] + np.arange(6)[None, :]  # (T, 6)
        row += 6 * T
        if jacobian:
            fr, tr = bal_rows[:, :3], bal_rows[:, 3:]
            Jeq.add(fr, L.step(OMEGA), dforce_domega)
            Jeq.add(tr, L.step(OMEGA), dtorque_domega)
            Jeq.add(fr, L.step(VEL), -(m / dt) * np.eye(3)[None] * dyn[:, None, None])
            Jeq.add(tr, L.step(ANG), -I_w / dt * dyn[:, None, None])
            if nr:
                ridx = L.robot()  # (T, nr, k+1)
                # World directions R_t @ dirs as (T, nr, 3, k+1) blocks.
                dirs_w = np.einsum("tid,jkd->tjik", R_t, self.robot_dirs)
                mdirs_w = np.einsum("tid,jkd->tjik", R_t, self.robot_moment_dirs)
                Jeq.add(np.repeat(fr[:, None, :], nr, axis=1), ridx, dirs_w)
                Jeq.add(np.repeat(tr[:, None, :], nr, axis=1), ridx, mdirs_w)
            if N:
                pidx = np.concatenate([L.point(L.LAM_N)[:, None], L.point(L.LAM_F)], axis=1)
                dirs = np.concatenate([self.normals[:, None, :], self.edges], axis=1)  # (N, k+1, 3)
                Jeq.add(fr[L.point_step], pidx, np.swapaxes(dirs, 1, 2))
                mdirs = np.cross(b_w[:, None, :], dirs)
                Jeq.add(tr[L.point_step], pidx, np.swapaxes(mdirs, 1, 2))
            if N and self.frame_derivatives:
                # The contact frames turn with the points: dF/dp, chained through
                # dp/ddx = I and dp/domega = -R [y]x.
                dF_dp = z[L.point(L.LAM_N)][:, None, None] * self.dnormals + np.einsum(
                    "nk,nkij->nij", z[L.point(L.LAM_F)], self.dedges)
                dp_dom = -R @ skew(self.points)
                Jeq.add(fr[L.point_step], L.step(DX)[L.point_step], dF_dp)
                Jeq.add(fr[L.point_step], L.step(OMEGA)[L.point_step], dF_dp @ dp_dom)
                dM_dp = skew(b_w) @ dF_dp
                Jeq.add(tr[L.point_step], L.step(DX)[L.point_step], dM_dp)
                Jeq.add(tr[L.point_step], L.step(OMEGA)[L.point_step], dM_dp @ dp_dom)

        # ---------------- backward Euler (6 per step t >= 1)
        if T > 1:
            x = it.positions
            res_x = x[1:] - x[:-1] - dt * v_t[1:]
            res_r = np.zeros((T - 1, 3))
            jl = np.zeros((T - 1, 3, 3))
            for t in range(1, T):  # loop over time steps (T small), pin.log3 per step
                E = R_t[t] @ R_t[t - 1].T
                res_r[t - 1] = pin.log3(E) - dt * w_t[t]
                if jacobian:
                    jl[t - 1] = pin.Jlog3(E) @ R_t[t - 1]
            eq_vals.append(np.concatenate([res_x, res_r], axis=1))
            eq_scale.append(
                np.concatenate([np.full((T - 1, 3), 1 / self.length_scale), np.ones((T - 1, 3))], axis=1)
            )
            eu_rows = row + 6 * np.arange(T - 1)[:, None] + np.arange(6)[None, :]
            row += 6 * (T - 1)
            if jacobian:
                xr, rr = eu_rows[:, :3], eu_rows[:, 3:]
                eye = np.broadcast_to(np.eye(3), (T - 1, 3, 3))
                Jeq.add(xr, L.step(DX)[1:], eye)
                Jeq.add(xr, L.step(DX)[:-1], -eye)
                Jeq.add(xr, L.step(VEL)[1:], -dt * eye)
                Jeq.add(rr, L.step(OMEGA)[1:], jl)
                Jeq.add(rr, L.step(OMEGA)[:-1], -jl)
                Jeq.add(rr, L.step(ANG)[1:], -dt * eye)

        # ---------------- slack definitions (per point)
        if N:
            phi, grad = pb.environment.evaluate(self.world_points(it))
            _, cone_def, slip_def = self._slack_definitions(it, phi)
            R, Ry = self._point_quantities(it)
            # s_phi - phi = 0
            rows_phi = row + np.arange(N)
            row += N
            eq_vals.append(z[L.point(L.S_PHI)] - phi)
            eq_scale.append(np.full(N, 1 / self.length_scale))
            # s_cone - (mu lam_n - sum lam_f) = 0
            rows_cone = row + np.arange(N)
            row += N
            eq_vals.append(z[L.point(L.S_CONE)] - cone_def)
            eq_scale.append(np.full(N, 1 / self.force_scale))
            if L.sliding:
                rows_slip = row + np.arange(N * k).reshape(N, k)
                row += N * k
                eq_vals.append((z[L.point(L.S_SLIP)] - slip_def).ravel())
                eq_scale.append(np.full(N * k, 1 / self.speed_scale))
            if jacobian:
                one = np.ones((N, 1, 1))
                Jeq.add(rows_phi[:, None], L.point(L.S_PHI)[:, None], one)
                Jeq.add(rows_phi[:, None], L.step(DX)[L.point_step], -grad[:, None, :])
                Rtg = np.einsum("nji,nj->ni", R, grad)
                Jeq.add(rows_phi[:, None], L.step(OMEGA)[L.point_step], -np.cross(self.points, Rtg)[:, None, :])
                Jeq.add(rows_cone[:, None], L.point(L.S_CONE)[:, None], one)
                Jeq.add(rows_cone[:, None], L.point(L.LAM_N)[:, None], -pb.friction * one)
                Jeq.add(rows_cone[:, None], L.point(L.LAM_F), np.ones((N, 1, k)))
                if L.sliding:
                    w_p = w_t[L.point_step]
                    eye_k = np.broadcast_to(np.eye(k), (N, k, k))
                    Jeq.add(rows_slip, L.point(L.S_SLIP), eye_k)
                    Jeq.add(rows_slip, L.point(L.GAMMA)[:, None], -np.ones((N, k, 1)))
                    Jeq.add(rows_slip, L.step(VEL)[L.point_step], -self.edges)
                    Jeq.add(rows_slip, L.step(ANG)[L.point_step], -np.cross(Ry[:, None, :], self.edges))
                    a_vec = np.einsum("nji,nkj->nki", R, np.cross(self.edges, w_p[:, None, :]))
                    Jeq.add(rows_slip, L.step(OMEGA)[L.point_step], np.cross(a_vec, self.points[:, None, :]))
                if L.sliding and self.frame_derivatives:
                    # Edges turning with the point: -(v_p . dd_k/dp) dp/d(dx, omega).
                    v_p = v_t[L.point_step] + np.cross(w_p, Ry)
                    dslip_dp = -np.einsum("nj,nkji->nki", v_p, self.dedges)
                    Jeq.add(rows_slip, L.step(DX)[L.point_step], dslip_dp)
                    Jeq.add(rows_slip, L.step(OMEGA)[L.point_step], dslip_dp @ (-R @ skew(self.points)))

        n_eq = row
        # ---------------- inequalities
        irow = 0
        # Scholtes-relaxed complementarity a * b <= eps.
        ca, cb = self.complementarity_pairs()
        if len(ca):
            prod = z[ca] * z[cb]
            in_vals.append(prod)
            in_lo.append(np.full(len(ca), -INF))
            in_hi.append(np.full(len(ca), eps))
            in_scale.append(np.full(len(ca), 1.0 / (self.force_scale * self.length_scale)))
            if jacobian:
                r = irow + np.arange(len(ca))
                Jin.add(r[:, None], ca[:, None], z[cb][:, None, None])
                Jin.add(r[:, None], cb[:, None], z[ca][:, None, None])
            irow += len(ca)
        # Robot friction pyramids mu u_n - sum u_f >= 0.
        if nr:
            u = z[L.robot()]
            mu_r = pb.robot.friction
            in_vals.append((mu_r * u[..., 0] - u[..., 1:].sum(axis=-1)).ravel())
            in_lo.append(np.zeros(T * nr))
            in_hi.append(np.full(T * nr, INF))
            in_scale.append(np.full(T * nr, 1 / self.force_scale))
            if jacobian:
                r = irow + np.arange(T * nr)
                coef = np.concatenate([[mu_r], -np.ones(k)])
                Jin.add(r[:, None], L.robot().reshape(T * nr, k + 1), np.broadcast_to(coef, (T * nr, 1, k + 1)))
            irow += T * nr
        # Start and goal rotation relaxations |log3(R_ref^T R)|_inf <= tol.
        for t, ref, tol in ((0, pb.start, pb.start_tolerance), (T - 1, pb.goal, pb.goal_tolerance)):
            E = ref.rotation.T @ R_t[t]
            in_vals.append(pin.log3(E))
            in_lo.append(np.full(3, -tol))
            in_hi.append(np.full(3, tol))
            in_scale.append(np.ones(3))
            if jacobian:
                Jin.add(irow + np.arange(3), L.step(OMEGA)[t], pin.Jlog3(E))
            irow += 3
        n_in = irow

        eq = np.concatenate([np.ravel(v) for v in eq_vals])
        self._eq_scale = np.concatenate([np.ravel(v) for v in eq_scale])
        c_in = np.concatenate(in_vals)
        self._in_scale = np.concatenate(in_scale)
        ineq = (c_in, np.concatenate(in_lo), np.concatenate(in_hi))
        jac = None
        if jacobian:
            jac = (Jeq.matrix((n_eq, L.size)), Jin.matrix((n_in, L.size)))
        return eq, ineq, jac

    # ------------------------------------------------------------------ bounds of a step
    def step_bounds(self, it: Iterate, max_translation: float, max_rotation: float):
        """Box on the step ``d`` keeping variable bounds, position bounds, start/goal
        position relaxations, and the pose trust region."""
        L, pb = self.layout, self.problem
        lo, hi = self.bounds()
        dlo, dhi = lo - it.values, hi - it.values
        dlo = np.where(lo <= -INF, -INF, dlo)
        dhi = np.where(hi >= INF, INF, dhi)
        plo = np.tile(pb.bounds.position[0], (L.n_steps, 1))
        phi_ = np.tile(pb.bounds.position[1], (L.n_steps, 1))
        for t, ref, tol in ((0, pb.start, pb.start_tolerance), (L.n_steps - 1, pb.goal, pb.goal_tolerance)):
            plo[t] = np.maximum(plo[t], ref.translation - tol)
            phi_[t] = np.minimum(phi_[t], ref.translation + tol)
        dx = L.step(DX)
        dlo[dx] = np.maximum(np.maximum(plo - it.positions, -max_translation), -INF)
        dhi[dx] = np.minimum(np.minimum(phi_ - it.positions, max_translation), INF)
        om = L.step(OMEGA)
        dlo[om], dhi[om] = -max_rotation, max_rotation
        return dlo, dhi
