r"""Constraint blocks of the inner MPCC, and the row layout the SQP reads.

The inner problem's constraints are a list of blocks, in the spirit of aligator's
residual -> stage -> problem: each :class:`ConstraintBlock` owns its rows' values, their
Jacobian, their scale (what makes a row dimensionless) and their :class:`RowKind`. The
model (:class:`~stocs_pin.mpcc.InnerMPCC`) stacks them into a :class:`RowLayout`, and the
SQP, its elastic mode and its row ordering read that layout (``layout["balance"]``,
``layout.complementarity_rows``) instead of conventions about which rows come first.

=====================  ==========  =====================================================
block                  kind        rows
=====================  ==========  =====================================================
``balance``            equality    quasi-dynamic Newton-Euler, 6 per step (force, torque)
``backward_euler``     equality    ``x_t - x_{t-1} - dt v_t``, ``log3(R_t R_{t-1}^T) - dt w_t``,
                                   6 per step t >= 1
``distance_slack``     equality    ``s_phi - phi(x_t + R_t y)``, one per index point
``cone_slack``         equality    ``s_cone - (mu lam_n - sum lam_f)``, one per point
``slip_slack``         equality    ``s_slip_k - (gamma + d_k . v_p)``, k per point (sliding)
``complementarity``    compl.      ``a * b <= eps * s_ab`` for the pairs of ``complementarity_pairs``
``robot_cone``         inequality  ``mu_r u_n - sum u_f >= 0``, one per robot contact and step
``start_rotation``     inequality  ``|log3(R_start^T R_0)|_inf <= tol`` (3 rows)
``goal_rotation``      inequality  the same at the last step
=====================  ==========  =====================================================

Blocks are stateless: what the solver changes between linearisations (contact frames,
pinned pairs) lives in the workspace (:class:`~stocs_pin.mpcc.MPCCWorkspace`), passed
explicitly, as Pinocchio separates ``Model`` and ``Data``.
"""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import scipy.sparse as sp

INF = 1e20  # proxsuite's "no bound"

# Per-step block of the variable vector: pose step, then twist (see VariableLayout).
DX, OMEGA, VEL, ANG = 0, 3, 6, 9


def skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrices: (..., 3) -> (..., 3, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


class RowKind(enum.Enum):
    """How a block's rows enter the QP."""

    EQUALITY = "equality"
    """``c(z) = 0``."""
    INEQUALITY = "inequality"
    """``l <= c(z) <= u``."""
    COMPLEMENTARITY = "complementarity"
    """``a * b <= eps`` (Scholtes relaxation; ``a, b >= 0`` are variable bounds). Elastic
    mode relaxes these rows and the equalities."""


@dataclass(frozen=True)
class BlockRows:
    """Where a block's rows are: ``start:stop`` among the equality rows (equality blocks)
    or among the inequality rows (the others)."""

    name: str
    kind: RowKind
    start: int
    stop: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)

    @property
    def indices(self) -> np.ndarray:
        return np.arange(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class RowLayout:
    """The rows of the stacked blocks: equality rows, then (separately) inequality rows."""

    blocks: tuple[BlockRows, ...]
    n_eq: int
    n_in: int

    def __getitem__(self, name: str) -> BlockRows:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(f"no constraint block {name!r}; blocks: {[b.name for b in self.blocks]}")

    def __contains__(self, name: str) -> bool:
        return any(b.name == name for b in self.blocks)

    @property
    def complementarity_rows(self) -> np.ndarray:
        """Inequality-row indices of every complementarity block."""
        parts = [b.indices for b in self.blocks if b.kind is RowKind.COMPLEMENTARITY]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


@dataclass
class BlockValues:
    """A block's rows at an iterate: values, bounds (inequalities) and row scales."""

    values: np.ndarray
    scale: np.ndarray
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None


class Triplets:
    """COO accumulator for a sparse Jacobian."""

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


class Quantities:
    """What several blocks need at one iterate, computed once per assembly."""

    def __init__(self, model, ws, it, eps: float):
        L = model.layout
        self.model, self.ws, self.it, self.eps = model, ws, it, eps
        self.z = it.values
        self.R_t = it.rotations
        self.v_t, self.w_t = self.z[L.step(VEL)], self.z[L.step(ANG)]
        if L.n_points:
            self.R, self.Ry = model.point_quantities(it)
        self._phi = None

    def exact_distances(self):
        """``(phi, grad)`` of the index points (exact where the environment knows how).
        ``grad`` is the contact normal, as the frames are, unless the model's
        ``distance_gradient`` is ``"exact"`` or this is the face-normal pass
        (``ws.face_normals``): then it is the gradient of the distance, the nearest face's
        normal for a touching point (within ``exact.FACE_BLEND`` outside a mesh) and the
        direction from the nearest point farther out. On a face both are the face's normal,
        where the smoothed one near a rounded edge is not (box_ledge: 0.68 rad off, and the
        pass crept at 0.8 per QP)."""
        if self._phi is None:
            own = self.ws.face_normals or self.model.distance_gradient == "exact"
            self._phi = self.model.contact_distances(self.model.world_points(self.it), own)
        return self._phi


class ConstraintBlock(abc.ABC):
    """Rows of one kind of constraint: values, Jacobian, scales."""

    name: str
    kind: RowKind

    @abc.abstractmethod
    def n_rows(self, model) -> int:
        """Number of rows for ``model`` (an :class:`~stocs_pin.mpcc.InnerMPCC`)."""

    @abc.abstractmethod
    def assemble(self, q: Quantities, rows: np.ndarray, jac: Triplets | None) -> BlockValues:
        """Values at ``q.it``; with ``jac``, add the Jacobian at the global ``rows``."""


class Balance(ConstraintBlock):
    """Quasi-dynamic Newton-Euler balance about the centre of mass, world frame:
    ``sum f + m g - m v_t/dt = 0`` and ``sum (p - c) x f - R I R^T w_t/dt = 0`` (static at
    t = 0). Rows of step t: ``6t .. 6t+2`` force, ``6t+3 .. 6t+5`` torque."""

    name, kind = "balance", RowKind.EQUALITY

    def n_rows(self, model) -> int:
        return 6 * model.layout.n_steps

    def assemble(self, q, rows, jac):
        model, ws = q.model, q.ws
        L, pb = model.layout, model.problem
        T, N, nr = L.n_steps, L.n_points, L.n_robot
        z, R_t, v_t, w_t = q.z, q.R_t, q.v_t, q.w_t
        m, I_b, c_b, dt = pb.body.mass, pb.body.inertia, pb.body.com, pb.dt
        dyn = np.arange(T) > 0 if pb.quasi_dynamic else np.zeros(T, dtype=bool)
        force = np.tile(m * pb.gravity, (T, 1)) - (m / dt) * v_t * dyn[:, None]
        I_w = R_t @ I_b @ np.swapaxes(R_t, 1, 2)
        torque = -np.einsum("tij,tj->ti", I_w, w_t) / dt * dyn[:, None]
        dforce_domega = np.zeros((T, 3, 3))
        dtorque_domega = np.zeros((T, 3, 3))
        if nr:
            u = z[L.robot()]  # (T, nr, k+1)
            a = np.einsum("tjk,jkd->tjd", u, model.robot_dirs)  # object frame
            mom = np.cross(model.robot_arm[None], a)
            a_sum, mom_sum = a.sum(axis=1), mom.sum(axis=1)
            force += np.einsum("tij,tj->ti", R_t, a_sum)
            torque += np.einsum("tij,tj->ti", R_t, mom_sum)
            dforce_domega += -R_t @ skew(a_sum)
            dtorque_domega += -R_t @ skew(mom_sum)
        if N:
            R, Ry = q.R, q.Ry
            b_w = Ry - np.einsum("nij,j->ni", R, c_b)  # R (y - c)
            F = model.contact_forces(ws, q.it)
            np.add.at(force, L.point_step, F)
            np.add.at(torque, L.point_step, np.cross(b_w, F))
            # d(R b x F)/domega = [F]x R [b]x (F frozen in world)
            yb = model.points - c_b
            np.add.at(dtorque_domega, L.point_step, skew(F) @ R @ skew(yb))
        u_b = np.einsum("tji,tj->ti", R_t, w_t)  # R^T w
        dIw = R_t @ (I_b @ skew(u_b) - skew(u_b @ I_b.T))
        dtorque_domega -= dIw / dt * dyn[:, None, None]
        values = np.concatenate([force, torque], axis=1).ravel()
        scale = np.repeat([[1 / model.force_scale] * 3 + [1 / (model.force_scale * model.length_scale)] * 3],
                          T, axis=0).ravel()
        if jac is not None:
            bal_rows = rows.reshape(T, 6)
            fr, tr = bal_rows[:, :3], bal_rows[:, 3:]
            jac.add(fr, L.step(OMEGA), dforce_domega)
            jac.add(tr, L.step(OMEGA), dtorque_domega)
            jac.add(fr, L.step(VEL), -(m / dt) * np.eye(3)[None] * dyn[:, None, None])
            jac.add(tr, L.step(ANG), -I_w / dt * dyn[:, None, None])
            if nr:
                ridx = L.robot()  # (T, nr, k+1)
                # World directions R_t @ dirs as (T, nr, 3, k+1) blocks.
                dirs_w = np.einsum("tid,jkd->tjik", R_t, model.robot_dirs)
                mdirs_w = np.einsum("tid,jkd->tjik", R_t, model.robot_moment_dirs)
                jac.add(np.repeat(fr[:, None, :], nr, axis=1), ridx, dirs_w)
                jac.add(np.repeat(tr[:, None, :], nr, axis=1), ridx, mdirs_w)
            if N:
                pidx = np.concatenate([L.point(L.LAM_N)[:, None], L.point(L.LAM_F)], axis=1)
                dirs = np.concatenate([ws.normals[:, None, :], ws.edges], axis=1)  # (N, k+1, 3)
                jac.add(fr[L.point_step], pidx, np.swapaxes(dirs, 1, 2))
                mdirs = np.cross(b_w[:, None, :], dirs)
                jac.add(tr[L.point_step], pidx, np.swapaxes(mdirs, 1, 2))
            if N and model.frame_derivatives:
                # The contact frames turn with the points: dF/dp, chained through
                # dp/ddx = I and dp/domega = -R [y]x.
                dF_dp = z[L.point(L.LAM_N)][:, None, None] * ws.dnormals + np.einsum(
                    "nk,nkij->nij", z[L.point(L.LAM_F)], ws.dedges)
                dp_dom = -R @ skew(model.points)
                jac.add(fr[L.point_step], L.step(DX)[L.point_step], dF_dp)
                jac.add(fr[L.point_step], L.step(OMEGA)[L.point_step], dF_dp @ dp_dom)
                dM_dp = skew(b_w) @ dF_dp
                jac.add(tr[L.point_step], L.step(DX)[L.point_step], dM_dp)
                jac.add(tr[L.point_step], L.step(OMEGA)[L.point_step], dM_dp @ dp_dom)
        return BlockValues(values, scale)


class BackwardEuler(ConstraintBlock):
    """``x_t = x_{t-1} + dt v_t`` and ``R_t = exp3(dt w_t) R_{t-1}`` for t >= 1, as
    ``log3(R_t R_{t-1}^T) - dt w_t = 0``; 6 rows per step (position, rotation)."""

    name, kind = "backward_euler", RowKind.EQUALITY

    def n_rows(self, model) -> int:
        return 6 * (model.layout.n_steps - 1)

    def assemble(self, q, rows, jac):
        model = q.model
        L, dt = model.layout, model.problem.dt
        T = L.n_steps
        x, R_t, v_t, w_t = q.it.positions, q.R_t, q.v_t, q.w_t
        res_x = x[1:] - x[:-1] - dt * v_t[1:]
        res_r = np.zeros((T - 1, 3))
        jl = np.zeros((T - 1, 3, 3))
        for t in range(1, T):  # loop over time steps (T small), pin.log3 per step
            E = R_t[t] @ R_t[t - 1].T
            res_r[t - 1] = pin.log3(E) - dt * w_t[t]
            if jac is not None:
                jl[t - 1] = pin.Jlog3(E) @ R_t[t - 1]
        values = np.concatenate([res_x, res_r], axis=1).ravel()
        scale = np.concatenate([np.full((T - 1, 3), 1 / model.length_scale), np.ones((T - 1, 3))], axis=1).ravel()
        if jac is not None:
            eu_rows = rows.reshape(T - 1, 6)
            xr, rr = eu_rows[:, :3], eu_rows[:, 3:]
            eye = np.broadcast_to(np.eye(3), (T - 1, 3, 3))
            jac.add(xr, L.step(DX)[1:], eye)
            jac.add(xr, L.step(DX)[:-1], -eye)
            jac.add(xr, L.step(VEL)[1:], -dt * eye)
            jac.add(rr, L.step(OMEGA)[1:], jl)
            jac.add(rr, L.step(OMEGA)[:-1], -jl)
            jac.add(rr, L.step(ANG)[1:], -dt * eye)
        return BlockValues(values, scale)


class DistanceSlack(ConstraintBlock):
    """``s_phi - phi(x_t + R_t y) = 0`` per index point (``s_phi >= 0`` is a bound)."""

    name, kind = "distance_slack", RowKind.EQUALITY

    def n_rows(self, model) -> int:
        return model.layout.n_points

    def assemble(self, q, rows, jac):
        model = q.model
        L = model.layout
        N = L.n_points
        phi, grad = q.exact_distances()
        values = q.z[L.point(L.S_PHI)] - phi
        scale = np.full(N, 1 / model.length_scale)
        if jac is not None:
            R = q.R
            jac.add(rows[:, None], L.point(L.S_PHI)[:, None], np.ones((N, 1, 1)))
            jac.add(rows[:, None], L.step(DX)[L.point_step], -grad[:, None, :])
            Rtg = np.einsum("nji,nj->ni", R, grad)
            jac.add(rows[:, None], L.step(OMEGA)[L.point_step], -np.cross(model.points, Rtg)[:, None, :])
        return BlockValues(values, scale)


class ConeSlack(ConstraintBlock):
    """``s_cone - (mu lam_n - sum lam_f) = 0`` per index point (the friction pyramid is
    ``s_cone >= 0``)."""

    name, kind = "cone_slack", RowKind.EQUALITY

    def n_rows(self, model) -> int:
        return model.layout.n_points

    def assemble(self, q, rows, jac):
        model = q.model
        L, pb = model.layout, model.problem
        N, k = L.n_points, L.n_edges
        cone_def = pb.friction * q.z[L.point(L.LAM_N)] - q.z[L.point(L.LAM_F)].sum(axis=1)
        values = q.z[L.point(L.S_CONE)] - cone_def
        scale = np.full(N, 1 / model.force_scale)
        if jac is not None:
            one = np.ones((N, 1, 1))
            jac.add(rows[:, None], L.point(L.S_CONE)[:, None], one)
            jac.add(rows[:, None], L.point(L.LAM_N)[:, None], -pb.friction * one)
            jac.add(rows[:, None], L.point(L.LAM_F), np.ones((N, 1, k)))
        return BlockValues(values, scale)


class SlipSlack(ConstraintBlock):
    """``s_slip_k - (gamma + d_k . (v_t + w_t x R_t y)) = 0``, k rows per index point
    (maximal dissipation; only with sliding friction)."""

    name, kind = "slip_slack", RowKind.EQUALITY

    def n_rows(self, model) -> int:
        return model.layout.n_points * model.layout.n_edges

    def assemble(self, q, rows, jac):
        model, ws = q.model, q.ws
        L = model.layout
        N, k = L.n_points, L.n_edges
        z, R, Ry, w_t, v_t = q.z, q.R, q.Ry, q.w_t, q.v_t
        slip_def = model.slip_definitions(ws, q.it)
        values = (z[L.point(L.S_SLIP)] - slip_def).ravel()
        scale = np.full(N * k, 1 / model.speed_scale)
        if jac is not None:
            rows_slip = rows.reshape(N, k)
            w_p = w_t[L.point_step]
            eye_k = np.broadcast_to(np.eye(k), (N, k, k))
            jac.add(rows_slip, L.point(L.S_SLIP), eye_k)
            jac.add(rows_slip, L.point(L.GAMMA)[:, None], -np.ones((N, k, 1)))
            jac.add(rows_slip, L.step(VEL)[L.point_step], -ws.edges)
            jac.add(rows_slip, L.step(ANG)[L.point_step], -np.cross(Ry[:, None, :], ws.edges))
            a_vec = np.einsum("nji,nkj->nki", R, np.cross(ws.edges, w_p[:, None, :]))
            jac.add(rows_slip, L.step(OMEGA)[L.point_step], np.cross(a_vec, model.points[:, None, :]))
            if model.frame_derivatives:
                # Edges turning with the point: -(v_p . dd_k/dp) dp/d(dx, omega).
                v_p = v_t[L.point_step] + np.cross(w_p, Ry)
                dslip_dp = -np.einsum("nj,nkji->nki", v_p, ws.dedges)
                jac.add(rows_slip, L.step(DX)[L.point_step], dslip_dp)
                jac.add(rows_slip, L.step(OMEGA)[L.point_step], dslip_dp @ (-R @ skew(model.points)))
        return BlockValues(values, scale)


class Complementarity(ConstraintBlock):
    """Scholtes-relaxed complementarity ``a * b <= eps * s_ab`` for every pair of
    :meth:`~stocs_pin.mpcc.InnerMPCC.complementarity_pairs`.

    ``eps`` is dimensionless; ``s_ab`` (:meth:`pair_scale`) is the pair's unit: weight x
    object size ``W L`` (N m) for ``(lam_n, s_phi)``, weight x speed scale ``W L / dt``
    (N m/s) for the sliding pairs ``(lam_f_k, s_slip_k)`` and ``(gamma, s_cone)``. Rows are
    divided by ``s_ab``, so one eps means the same relative slack for every task and pair.
    """

    name, kind = "complementarity", RowKind.COMPLEMENTARITY

    def n_rows(self, model) -> int:
        return len(model.complementarity_pairs()[0])

    @staticmethod
    def pair_scale(model) -> np.ndarray:
        """``s_ab`` of each pair, in the order of ``complementarity_pairs`` (N m or N m/s)."""
        return np.where(model.distance_pair_mask(), model.force_scale * model.length_scale,
                        model.force_scale * model.speed_scale)

    def assemble(self, q, rows, jac):
        model = q.model
        ca, cb = model.complementarity_pairs()
        n = len(ca)
        values = q.z[ca] * q.z[cb]
        if jac is not None:
            jac.add(rows[:, None], ca[:, None], q.z[cb][:, None, None])
            jac.add(rows[:, None], cb[:, None], q.z[ca][:, None, None])
        scale = self.pair_scale(model)
        upper = q.eps * scale
        pinned = q.ws.fixed_zero
        if pinned is not None:
            # A pair with a member pinned at 0 (polishing) is exact. Its linearised row
            # would tie the other member to the pinned one's current value (b0 da + a0 db
            # <= eps - a0 b0 with da = -a0 leaves a0 db <= eps: a contact whose force is
            # being removed could not open), so it is dropped.
            upper = np.where(pinned[ca] | pinned[cb], INF, upper)
        return BlockValues(values, 1.0 / scale, np.full(n, -INF), upper)


class RobotCone(ConstraintBlock):
    """The robot's friction pyramids ``mu_r u_n - sum u_f >= 0``, per contact and step."""

    name, kind = "robot_cone", RowKind.INEQUALITY

    def n_rows(self, model) -> int:
        return model.layout.n_steps * model.layout.n_robot

    def assemble(self, q, rows, jac):
        model = q.model
        L, pb = model.layout, model.problem
        T, nr, k = L.n_steps, L.n_robot, L.n_edges
        u = q.z[L.robot()]
        mu_r = pb.robot.friction
        values = (mu_r * u[..., 0] - u[..., 1:].sum(axis=-1)).ravel()
        if jac is not None:
            coef = np.concatenate([[mu_r], -np.ones(k)])
            jac.add(rows[:, None], L.robot().reshape(T * nr, k + 1), np.broadcast_to(coef, (T * nr, 1, k + 1)))
        return BlockValues(values, np.full(T * nr, 1 / model.force_scale), np.zeros(T * nr), np.full(T * nr, INF))


class RotationRelaxation(ConstraintBlock):
    """``|log3(R_ref^T R_t)|_inf <= tol`` at the first (start) or last (goal) step; the
    position relaxations are bounds on the pose steps (``InnerMPCC.step_bounds``)."""

    kind = RowKind.INEQUALITY

    def __init__(self, goal: bool):
        self.goal = bool(goal)
        self.name = "goal_rotation" if goal else "start_rotation"

    def n_rows(self, model) -> int:
        return 3

    def assemble(self, q, rows, jac):
        model = q.model
        pb, L = model.problem, model.layout
        t, ref, tol = ((L.n_steps - 1, pb.goal, pb.goal_tolerance) if self.goal
                       else (0, pb.start, pb.start_tolerance))
        E = ref.rotation.T @ q.R_t[t]
        if jac is not None:
            jac.add(rows, L.step(OMEGA)[t], pin.Jlog3(E))
        return BlockValues(pin.log3(E), np.ones(3), np.full(3, -tol), np.full(3, tol))


def default_blocks(sliding: bool, has_points: bool, has_robot: bool, n_steps: int) -> tuple[ConstraintBlock, ...]:
    """The blocks of the inner problem, in row order (equalities, then inequalities)."""
    blocks: list[ConstraintBlock] = [Balance()]
    if n_steps > 1:
        blocks.append(BackwardEuler())
    if has_points:
        blocks += [DistanceSlack(), ConeSlack()]
        if sliding:
            blocks.append(SlipSlack())
        blocks.append(Complementarity())
    if has_robot:
        blocks.append(RobotCone())
    blocks += [RotationRelaxation(goal=False), RotationRelaxation(goal=True)]
    return tuple(blocks)


def row_layout(blocks, model) -> RowLayout:
    """Stack ``blocks`` for ``model``: equality rows and inequality rows numbered apart."""
    out, n_eq, n_in = [], 0, 0
    for b in blocks:
        n = b.n_rows(model)
        if b.kind is RowKind.EQUALITY:
            out.append(BlockRows(b.name, b.kind, n_eq, n_eq + n))
            n_eq += n
        else:
            out.append(BlockRows(b.name, b.kind, n_in, n_in + n))
            n_in += n
    return RowLayout(tuple(out), n_eq, n_in)


def assemble(blocks, rows: RowLayout, q: Quantities, jacobian: bool):
    """Values (and Jacobians) of all blocks: ``(c_eq, (c_in, l_in, u_in), (J_eq, J_in) | None,
    (eq_scale, in_scale))``, rows unscaled."""
    Jeq, Jin = (Triplets(), Triplets()) if jacobian else (None, None)
    eq_vals, eq_scale, in_vals, in_lo, in_hi, in_scale = [], [], [], [], [], []
    for block, where in zip(blocks, rows.blocks):
        equality = block.kind is RowKind.EQUALITY
        out = block.assemble(q, where.indices, (Jeq if equality else Jin) if jacobian else None)
        if equality:
            eq_vals.append(out.values)
            eq_scale.append(out.scale)
        else:
            in_vals.append(out.values)
            in_scale.append(out.scale)
            in_lo.append(out.lower)
            in_hi.append(out.upper)
    size = q.model.layout.size
    eq = np.concatenate(eq_vals)
    ineq = (np.concatenate(in_vals), np.concatenate(in_lo), np.concatenate(in_hi))
    jac = (Jeq.matrix((rows.n_eq, size)), Jin.matrix((rows.n_in, size))) if jacobian else None
    return eq, ineq, jac, (np.concatenate(eq_scale), np.concatenate(in_scale))
