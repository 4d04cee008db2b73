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

from . import constraints
from .constraints import ANG, DX, INF, OMEGA, VEL, RowLayout, skew
from .geometry.sdf import exact_by_part
from .problem import TrajectoryProblem

__all__ = ["DISTANCE_GRADIENTS", "INF", "InnerMPCC", "Iterate", "MPCCWorkspace", "VariableLayout",
           "check_distance_gradient", "helper_axes", "pyramid_edges", "skew", "tangent_basis"]

STEP_HEADER = 12  # per-step block: pose step (dx, omega), then twist (v, w)

#: The linearisations of the distance rows (:class:`InnerMPCC`'s ``distance_gradient``).
DISTANCE_GRADIENTS = ("contact", "exact")


def check_distance_gradient(value) -> str:
    """``value`` if it is one of :data:`DISTANCE_GRADIENTS`, else a ValueError naming it."""
    if value not in DISTANCE_GRADIENTS:
        raise ValueError(f"distance_gradient must be one of {', '.join(map(repr, DISTANCE_GRADIENTS))}, "
                         f"got {value!r}")
    return value


#: Added to ``|n|`` before choosing a tangent basis's helper axis (the world axis least
#: aligned with the normal). Axis-aligned normals, the common case of floors, walls and
#: shelf boards, tie between two axes; a baked grid's gradient breaks such ties by its
#: rounding noise (1e-14), differently for every point and iterate, and the pyramid edges
#: then turned by 90 deg between linearisations (the board A/B: a box on a flat mesh board
#: failed to balance, on the same board as a primitive it solved). The bias breaks them
#: the same way always and moves the switch to normals far from any axis.
HELPER_BIAS = np.array([0.0, 0.1, 0.2])
#: A point keeps its helper axis while the normal stays this far from it (|n . h| below):
#: the edges then turn continuously with the normal within an inner solve, on curved
#: environments too.
HELPER_KEEP = 0.8


def helper_axes(normals: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Index (0, 1, 2) of the world helper axis of each normal's tangent basis, (n,) int.

    ``previous`` (n,) holds each point's earlier choice (-1: none); it is kept while
    ``|n . e_previous| < HELPER_KEEP``, so that a point's pyramid edges never jump between
    linearisations. A fresh choice is the axis least aligned with n, ties broken by
    :data:`HELPER_BIAS`.
    """
    n = np.asarray(normals)
    choice = np.argmin(np.abs(n) + HELPER_BIAS, axis=1)
    if previous is not None and len(previous):
        prev = np.asarray(previous, dtype=np.int64)
        safe = np.clip(prev, 0, 2)
        keep = (prev >= 0) & (np.abs(n[np.arange(n.shape[0]), safe]) < HELPER_KEEP)
        choice = np.where(keep, prev, choice)
    return choice


def _helper_vectors(normals: np.ndarray, helper: np.ndarray | None) -> np.ndarray:
    axes = helper_axes(normals) if helper is None else np.asarray(helper, dtype=np.int64)
    out = np.zeros_like(normals)
    out[np.arange(normals.shape[0]), axes] = 1.0
    return out


def tangent_basis(normals: np.ndarray, helper: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents ``(t1, t2)`` with ``(t1, t2, n)`` right-handed, for (n, 3) normals.

    ``t1 = normalise(h x n)`` with ``h`` the world axis of :func:`helper_axes` (or the
    given ``helper`` indices), so the basis is smooth as long as the helper is held.
    """
    n = normals
    t1 = np.cross(_helper_vectors(n, helper), n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def frame_derivatives(normals: np.ndarray, grad_norm: np.ndarray, hessian: np.ndarray,
                      n_edges: int, helper: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How the unit normal and the pyramid edges turn with the contact point.

    With ``n = g / |g|``: ``dn/dp = (I - n n^T) H / |g|``; the edges follow through the
    tangent basis of :func:`tangent_basis` (helper axis held fixed). Returns ``dn/dp``
    (N, 3, 3) and ``dd_k/dp`` (N, k, 3, 3).
    """
    n = normals
    eye = np.eye(3)
    dn = (eye - n[:, :, None] * n[:, None, :]) @ hessian / grad_norm[:, None, None]
    helper = _helper_vectors(n, helper)
    u = np.cross(helper, n)
    nu = np.linalg.norm(u, axis=1)
    t1 = u / nu[:, None]
    dt1 = (eye - t1[:, :, None] * t1[:, None, :]) / nu[:, None, None] @ skew(helper)
    dt2 = -skew(t1) + skew(n) @ dt1
    angles = 2.0 * np.pi * np.arange(n_edges) / n_edges
    dd_dn = np.cos(angles)[None, :, None, None] * dt1[:, None] + np.sin(angles)[None, :, None, None] * dt2[:, None]
    return dn, dd_dn @ dn[:, None]


def pyramid_edges(normals: np.ndarray, n_edges: int, helper: np.ndarray | None = None) -> np.ndarray:
    """Unit friction-pyramid edge directions, evenly spaced in the tangent plane: (n, k, 3).

    ``helper``: the helper axes of :func:`tangent_basis` (default: chosen afresh)."""
    t1, t2 = tangent_basis(normals, helper)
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


@dataclass
class MPCCWorkspace:
    """What the solver changes while it works on one :class:`InnerMPCC` (Pinocchio's
    ``Data`` to the model's ``Model``): created by :meth:`InnerMPCC.new_workspace`,
    passed explicitly to every method that linearises.

    Attributes:
        normals: (N, 3) unit contact normal of each index point at the last frame refresh.
        edges: (N, k, 3) its friction-pyramid edges.
        helper_axis: (N,) tangent-basis helper axis of each point (:func:`helper_axes`),
            -1 before its first refresh; held across refreshes.
        dnormals, dedges: (N, 3, 3), (N, k, 3, 3) how they turn with the point (only with
            ``frame_derivatives``).
        fixed_zero: boolean mask over the variables pinned at 0 while polishing, or None.
        eq_scale, in_scale: the row scales of the last assembly.
        face_normals: refresh the frames about the nearest mesh face's normal (beyond
            ``exact.FACE_BLEND`` outside, the distance's gradient) instead of the smoothed
            contact normal (the solver's final pass,
            :attr:`~stocs_pin.sqp.ScholtesOptions.face_normal_pass`).
    """

    normals: np.ndarray
    edges: np.ndarray
    helper_axis: np.ndarray
    dnormals: np.ndarray
    dedges: np.ndarray
    fixed_zero: np.ndarray | None = None
    eq_scale: np.ndarray | None = None
    in_scale: np.ndarray | None = None
    face_normals: bool = False


class InnerMPCC:
    """The finite MPCC ``P(Y)`` for index sets ``Y_t`` (object-frame points, per step).

    The model is immutable after construction: problem, index points, the variable layout
    (:class:`VariableLayout`) and the constraint blocks with their row layout
    (:mod:`stocs_pin.constraints`, :attr:`rows`). Everything a solve changes lives in an
    :class:`MPCCWorkspace`.

    Args:
        problem: the trajectory problem.
        index_points: list of T arrays (n_t, 3) of object-frame index points; ``n_t`` may be 0.
        frame_derivatives: include how contact normals and friction edges turn with the
            points in the Jacobians (exact for the problem whose frames follow the points).
            Off by default: on baked grid SDFs the interpolated gradient jumps from cell to
            cell, which makes that problem nonsmooth, and the SQP converges more reliably on
            the frozen-frame model refreshed every iteration.
        parts: per step, the environment part (an index into
            ``problem.environment.contact_parts``) each index point is in contact with
            (default None: every point with the whole environment, the union's minimum
            distance). The same object point may appear once per part: a box edge
            in a corner pushes on the floor and on the wall, each contact with its own
            non-penetration constraint, force, friction pyramid and complementarity.
        distance_gradient: how the distance rows are linearised on a mesh (the values are
            the exact distances either way; the two differ only within about 1 mm of the
            surface, ``exact.MeshDistance.signed``): ``"contact"`` (default) with the
            gradient blended into the contact normal, the frames' normal, interpolated
            across smooth edges and rounded at convex creases; ``"exact"`` with the
            gradient of the distance itself (blended into the nearest face's normal only
            within ``exact.FACE_BLEND`` outside), which the face-normal pass always uses
            (:attr:`StocsOptions.distance_gradient <stocs_pin.stocs.StocsOptions>`).
    """

    def __init__(self, problem: TrajectoryProblem, index_points: list[np.ndarray],
                 frame_derivatives: bool = False, parts: list[np.ndarray] | None = None,
                 distance_gradient: str = "contact"):
        check_distance_gradient(distance_gradient)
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
        self.distance_gradient = distance_gradient
        self.index_points = pts
        self.layout = VariableLayout(
            [p.shape[0] for p in pts], problem.n_robot, problem.friction_edges, problem.sliding
        )
        self.points = np.concatenate(pts, axis=0) if pts else np.zeros((0, 3))
        self.environment_parts = problem.environment.contact_parts
        n_parts = len(self.environment_parts)
        self.part: np.ndarray | None = None
        if parts is not None:
            if len(parts) != len(pts) or any(len(q) != len(p) for q, p in zip(parts, pts)):
                raise ValueError("parts must give one environment part per index point and step")
            self.part = np.concatenate([np.asarray(q, dtype=np.int64).reshape(-1) for q in parts]) \
                if len(self.points) else np.zeros(0, dtype=np.int64)
            if len(self.part) and (self.part.min() < 0 or self.part.max() >= n_parts):
                raise ValueError(f"environment part indices must lie in [0, {n_parts}), got "
                                 f"{self.part.min()}..{self.part.max()}")
        k = problem.friction_edges
        if problem.robot is not None:
            self.robot_edges = pyramid_edges(problem.robot.normals, k)  # (n_r, k, 3) object frame
            # Object-frame force directions of [u_n, u_f...]: (n_r, k+1, 3).
            self.robot_dirs = np.concatenate([problem.robot.normals[:, None, :], self.robot_edges], axis=1)
            self.robot_arm = problem.robot.points - problem.body.com  # (n_r, 3)
            self.robot_moment_dirs = np.cross(self.robot_arm[:, None, :], self.robot_dirs)
        self._scales()
        self.blocks = constraints.default_blocks(
            problem.sliding, self.layout.n_points > 0, self.layout.n_robot > 0, self.layout.n_steps)
        #: Where each constraint block's rows are (what the SQP reads).
        self.rows: RowLayout = constraints.row_layout(self.blocks, self)

    def new_workspace(self) -> MPCCWorkspace:
        """A fresh workspace: frames not yet evaluated (normals +z), nothing pinned."""
        n, k = self.layout.n_points, self.problem.friction_edges
        normals = np.zeros((n, 3))
        normals[:, 2] = 1.0
        return MPCCWorkspace(
            normals=normals, edges=pyramid_edges(normals, k),
            helper_axis=np.full(n, -1, dtype=np.int64),
            dnormals=np.zeros((n, 3, 3)), dedges=np.zeros((n, k, 3, 3)),
        )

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

    def bounds(self, ws: MPCCWorkspace | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds on the Euclidean variables (pose slots: +-INF); with the
        variables that ``ws.fixed_zero`` pins held at 0."""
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
        if ws is not None and ws.fixed_zero is not None:  # polishing: one member of each pair at 0
            hi[ws.fixed_zero] = 0.0
            lo[ws.fixed_zero] = np.minimum(lo[ws.fixed_zero], 0.0)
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

    def distance_pair_mask(self) -> np.ndarray:
        """Which complementarity pairs (in the order of :meth:`complementarity_pairs`) are
        distance pairs ``(lam_n, s_phi)``; the others are the sliding pairs."""
        a, _ = self.complementarity_pairs()
        L = self.layout
        normal = np.zeros(L.size, dtype=bool)
        if L.n_points:
            normal[L.point(L.LAM_N)] = True
        return normal[a]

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
    def initial_iterate(self, ws: MPCCWorkspace | None = None, positions=None, rotations=None) -> Iterate:
        """Poses (default: interpolation start -> goal), zero forces and consistent slacks;
        refreshes the frames in ``ws`` (default: a scratch workspace; a new workspace
        refreshed at the same iterate has the same frames)."""
        pb = self.problem
        ws = self.new_workspace() if ws is None else ws
        if positions is None or rotations is None:
            positions, rotations = interpolate_poses(pb.start, pb.goal, pb.n_steps)
        it = Iterate(np.array(positions, float), np.array(rotations, float), np.zeros(self.layout.size))
        self.set_twists_from_poses(it)
        self.refresh_frames(ws, it)
        self.reset_slacks(ws, it, np.arange(self.layout.n_points))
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

    def transfer(self, old: InnerMPCC, old_ws: MPCCWorkspace, it: Iterate) -> tuple[Iterate, MPCCWorkspace]:
        """Map an iterate of ``old`` (a subset index set, extended by appending) to this one.

        Existing variables keep their values, and existing points their tangent-basis
        helper axes. New points start with zero force, except at a step that had no point
        before: there the new points share the weight ``m g`` equally as normal force.
        Slacks are set consistently with the current poses. Returns the iterate and a
        workspace of this model with its frames refreshed.
        """
        L, Lo = self.layout, old.layout
        if L.n_steps != Lo.n_steps or np.any(L.points_per_step < Lo.points_per_step):
            raise ValueError("index sets may only grow between inner problems")
        ws = self.new_workspace()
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
            same_parts = (self.part is None and old.part is None) or (
                self.part is not None and old.part is not None and np.array_equal(self.part[mapped], old.part))
            if not np.allclose(self.points[mapped], old.points) or not same_parts:
                raise ValueError("the new index set must extend the old one by appending points")
            rng = np.arange(Lo.point_size)
            new.values[L.point_base[mapped][:, None] + rng] = it.values[Lo.point_base[:, None] + rng]
            ws.helper_axis[mapped] = old_ws.helper_axis
        fresh = np.setdiff1d(np.arange(L.n_points), mapped)
        # At a step without any contact force yet, the fresh points share the weight. With
        # lambda = 0 and a gap phi > 0, the linearised complementarity lambda phi <= eps
        # would forbid both closing the gap and raising the force, and the first QPs of a
        # solve would be infeasible linearisations.
        # Every point of a bare step is fresh, so the share is m g / points_per_step.
        bare_fresh = fresh[Lo.points_per_step[L.point_step[fresh]] == 0]
        new.values[L.point(L.LAM_N)[bare_fresh]] = self.force_scale / L.points_per_step[L.point_step[bare_fresh]]
        self.refresh_frames(ws, new)
        self.reset_slacks(ws, new, fresh)
        return new, ws

    def world_points(self, it: Iterate) -> np.ndarray:
        L = self.layout
        R = it.rotations[L.point_step]
        return it.positions[L.point_step] + np.einsum("nij,nj->ni", R, self.points)

    def contact_distances(self, world: np.ndarray, face_normals: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``(phi, grad)`` of each index point (world positions ``world``) to its own
        environment part, exact where the part knows how (``evaluate_exact``; with
        ``face_normals`` the gradient at a mesh is its nearest face's normal)."""
        if self.part is None:
            return self.problem.environment.evaluate_exact(world, face_normals)
        return exact_by_part(self.environment_parts, world, self.part, face_normals)

    def index_penetration(self, it: Iterate) -> float:
        """Deepest penetration of the index points into the environment at ``it``, m
        (``max(0, -min phi)``; 0 without index points)."""
        if not self.layout.n_points:
            return 0.0
        return max(0.0, -float(self.contact_distances(self.world_points(it))[0].min()))

    def refresh_frames(self, ws: MPCCWorkspace, it: Iterate) -> None:
        """Re-evaluate each index point's contact normal and pyramid edges at ``it``, in ``ws``
        (about the nearest face's normal if ``ws.face_normals``)."""
        if not self.layout.n_points:
            return
        env = self.problem.environment
        world = self.world_points(it)
        _, grad = self.contact_distances(world, ws.face_normals)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        bad = norm[:, 0] < 1e-12
        grad = np.where(bad[:, None], np.array([0.0, 0.0, 1.0]), grad / np.maximum(norm, 1e-12))
        ws.normals = grad
        ws.helper_axis = helper_axes(grad, ws.helper_axis)
        ws.edges = pyramid_edges(grad, self.problem.friction_edges, ws.helper_axis)
        if self.frame_derivatives:
            if self.part is None:
                hess = env.hessian(world)
            else:
                hess = np.zeros((len(world), 3, 3))
                for j, part in enumerate(self.environment_parts):  # a handful of parts
                    rows = np.flatnonzero(self.part == j)
                    if len(rows):
                        hess[rows] = part.hessian(world[rows])
            hess[bad] = 0.0
            ws.dnormals, ws.dedges = frame_derivatives(grad, np.maximum(norm[:, 0], 1e-12), hess,
                                                       self.problem.friction_edges, ws.helper_axis)

    def reset_slacks(self, ws: MPCCWorkspace, it: Iterate, which: np.ndarray) -> None:
        """Set the slacks of points ``which`` to their defining expressions, clipped at 0."""
        if len(which) == 0:
            return
        L = self.layout
        if L.sliding:
            # gamma = the largest slip speed against an edge, so that every slip slack is
            # >= 0 and the edge opposing the motion has slack 0 (maximal dissipation).
            it.values[L.point(L.GAMMA)[which]] = 0.0
            slip0 = self.slip_definitions(ws, it)
            it.values[L.point(L.GAMMA)[which]] = np.maximum(0.0, -slip0[which].min(axis=1))
        phi, cone, slip = self._slack_definitions(ws, it)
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
    def point_quantities(self, it: Iterate):
        """Rotation of each index point's step and its rotated body vector ``R y``."""
        L = self.layout
        R = it.rotations[L.point_step]  # (N, 3, 3)
        Ry = np.einsum("nij,nj->ni", R, self.points)
        return R, Ry

    def slip_definitions(self, ws: MPCCWorkspace, it: Iterate) -> np.ndarray:
        """``gamma + d_k . (v + w x R y)`` per index point and edge, (N, k) (sliding only)."""
        L = self.layout
        z = it.values
        _, Ry = self.point_quantities(it)
        v = z[L.step(VEL)][L.point_step]
        w = z[L.step(ANG)][L.point_step]
        vp = v + np.cross(w, Ry)
        return z[L.point(L.GAMMA)][:, None] + np.einsum("nkj,nj->nk", ws.edges, vp)

    def _slack_definitions(self, ws: MPCCWorkspace, it: Iterate):
        """Values the slacks must equal: ``(phi, mu lam_n - sum lam_f, gamma + d_k . v_p)``;
        the last is None without sliding."""
        L, pb = self.layout, self.problem
        z = it.values
        phi = self.contact_distances(self.world_points(it))[0]
        cone = pb.friction * z[L.point(L.LAM_N)] - z[L.point(L.LAM_F)].sum(axis=1)
        slip = self.slip_definitions(ws, it) if L.sliding else None
        return phi, cone, slip

    def contact_forces(self, ws: MPCCWorkspace, it: Iterate) -> np.ndarray:
        """World environment force at each index point: (N, 3)."""
        L = self.layout
        z = it.values
        return z[L.point(L.LAM_N)][:, None] * ws.normals + np.einsum(
            "nk,nkj->nj", z[L.point(L.LAM_F)], ws.edges
        )

    def robot_forces(self, it: Iterate) -> np.ndarray:
        """Object-frame robot force at each contact and step: (T, n_r, 3)."""
        if not self.layout.n_robot:
            return np.zeros((self.layout.n_steps, 0, 3))
        u = it.values[self.layout.robot()]  # (T, n_r, k+1)
        return np.einsum("tjk,jkd->tjd", u, self.robot_dirs)

    def evaluate(self, ws: MPCCWorkspace, it: Iterate, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Constraint values: ``(c_eq, c_in, l_in, u_in)``, rows unscaled, in :attr:`rows` order.

        The equality residual ``c_eq`` should be 0; the inequality rows must satisfy
        ``l_in <= c_in <= u_in``. Variable bounds are not included (they are kept satisfied).
        """
        eq, ineq, _ = self._assemble(ws, it, eps, jacobian=False)
        return eq, ineq[0], ineq[1], ineq[2]

    def balance_residuals(self, ws: MPCCWorkspace, it: Iterate) -> tuple[np.ndarray, np.ndarray]:
        """Net force (N) and torque about the centre of mass (N m) on the object at each
        step, world frame, (T, 3) each: the residual of the balance rows (0 when balanced).
        Adding a contact force ``F`` at world offset ``b`` from the centre of mass changes
        them by ``F`` and ``b x F``."""
        q = constraints.Quantities(self, ws, it, 0.0)
        bal = constraints.Balance().assemble(q, self.rows["balance"].indices, None).values.reshape(-1, 6)
        return bal[:, :3].copy(), bal[:, 3:].copy()

    def linearize(self, ws: MPCCWorkspace, it: Iterate, eps: float) -> tuple:
        """``(c_eq, J_eq, c_in, J_in, l_in, u_in)`` at ``it`` (unscaled rows, CSC Jacobians)."""
        eq, ineq, jac = self._assemble(ws, it, eps, jacobian=True)
        return eq, jac[0], ineq[0], jac[1], ineq[1], ineq[2]

    def row_scales(self, ws: MPCCWorkspace) -> tuple[np.ndarray, np.ndarray]:
        """Scale factors making every equality/inequality row dimensionless (~1), as of the
        last assembly with ``ws``."""
        return ws.eq_scale, ws.in_scale

    def _assemble(self, ws: MPCCWorkspace, it: Iterate, eps: float, jacobian: bool):
        q = constraints.Quantities(self, ws, it, eps)
        eq, ineq, jac, (ws.eq_scale, ws.in_scale) = constraints.assemble(self.blocks, self.rows, q, jacobian)
        return eq, ineq, jac

    # ------------------------------------------------------------------ bounds of a step
    def step_bounds(self, ws: MPCCWorkspace, it: Iterate, max_translation: float, max_rotation: float):
        """Box on the step ``d`` keeping variable bounds, position bounds, start/goal
        position relaxations, and the pose trust region."""
        L, pb = self.layout, self.problem
        lo, hi = self.bounds(ws)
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
