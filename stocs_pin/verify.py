"""Independent physics check of a planned trajectory.

Everything here is recomputed from a :class:`~stocs_pin.stocs.StocsResult` and the problem
alone -- poses, world forces and the environment SDF -- never from the solver's constraint
functions: velocities come from finite differences of the poses (backward Euler), the
whole point cloud is checked for penetration by brute force, and each contact force is
checked against its friction cone and its distance to the environment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .problem import TrajectoryProblem


@dataclass(frozen=True)
class PhysicsCheck:
    """Residuals of a trajectory (all >= 0; units in brackets).

    Attributes:
        penetration: deepest penetration of any cloud point at any step [m].
        balance_force, balance_torque: largest Newton-Euler residual [N], [N m].
        friction_cone: largest excess ``|f_t| - mu f_n`` (or pull ``-f_n``) over the
            environment and robot forces [N]; 0 when every force is inside its cone.
        complementarity: largest ``f_n * max(phi, 0)`` over the contact points [N m].
        start_error, goal_error: infinity norms of the position [m] and rotation [rad]
            errors to the start and goal, the larger of the two.
    """

    penetration: float
    balance_force: float
    balance_torque: float
    friction_cone: float
    complementarity: float
    start_error: float
    goal_error: float

    def passes(self, problem: TrajectoryProblem, penetration=1e-3, balance=1e-6, complementarity=1e-4,
               cone=1e-6) -> bool:
        """True if every residual is within the given tolerances and the relaxations.

        Tolerances: penetration [m], balance [N and N m], complementarity [N m], cone [N].
        The cone tolerance equals the balance one: a force outside its cone by less than
        the balance residual is below what the check can resolve (1e-9 N failed a
        solution on rounding).
        """
        return (
            self.penetration <= penetration
            and self.balance_force <= balance
            and self.balance_torque <= balance
            and self.friction_cone <= cone
            and self.complementarity <= complementarity
            and self.start_error <= problem.start_tolerance + 1e-9
            and self.goal_error <= problem.goal_tolerance + 1e-9
        )


def _pose_error(ref: pin.SE3, R: np.ndarray, x: np.ndarray) -> float:
    return float(max(np.abs(x - ref.translation).max(), np.abs(pin.log3(ref.rotation.T @ R)).max()))


def check(problem: TrajectoryProblem, result, cloud: np.ndarray, chunk: int = 200_000) -> PhysicsCheck:
    """Recompute the physics residuals of ``result`` for ``problem`` and the object ``cloud``."""
    poses = result.poses
    T = len(poses)
    R = np.array([p.rotation for p in poses])
    x = np.array([p.translation for p in poses])
    env = problem.environment
    # Whole-cloud penetration, brute force in chunks of points (no loop over single points).
    deepest = np.inf
    for s in range(0, len(cloud), chunk):
        pts = np.einsum("tij,nj->tni", R, cloud[s : s + chunk]) + x[:, None, :]
        deepest = min(deepest, float(env.distance(pts.reshape(-1, 3)).min()))
    body, m, dt = problem.body, problem.body.mass, problem.dt
    com = x + np.einsum("tij,j->ti", R, body.com)
    F = np.tile(m * problem.gravity, (T, 1))
    M = np.zeros((T, 3))
    cone = -np.inf
    comp = 0.0
    for t in range(T):  # a loop over time steps; the points inside are vectorised
        p, f = result.contact_points[t], result.contact_forces[t]
        if len(p):
            F[t] += f.sum(axis=0)
            M[t] += np.cross(p - com[t], f).sum(axis=0)
            phi, grad = env.evaluate_exact(p)  # the contact points' exact distances and normals
            n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
            fn = np.einsum("nj,nj->n", f, n)
            ft = np.linalg.norm(f - fn[:, None] * n, axis=1)
            cone = max(cone, float(np.max(np.maximum(ft - problem.friction * fn, -fn))))
            comp = max(comp, float(np.max(np.abs(fn) * np.maximum(phi, 0.0))))
        if problem.robot is not None and result.robot_forces.size:
            fr, pr = result.robot_forces[t], result.robot_points[t]
            F[t] += fr.sum(axis=0)
            M[t] += np.cross(pr - com[t], fr).sum(axis=0)
            n_w = problem.robot.normals @ R[t].T
            fn = np.einsum("nj,nj->n", fr, n_w)
            ft = np.linalg.norm(fr - fn[:, None] * n_w, axis=1)
            cone = max(cone, float(np.max(np.maximum(ft - problem.robot.friction * fn, -fn))))
    if problem.quasi_dynamic and T > 1:
        v = np.diff(x, axis=0) / dt
        w = np.array([pin.log3(R[t] @ R[t - 1].T) for t in range(1, T)]) / dt
        I_w = R[1:] @ body.inertia @ np.swapaxes(R[1:], 1, 2)
        F[1:] -= m * v / dt
        M[1:] -= np.einsum("tij,tj->ti", I_w, w) / dt
    return PhysicsCheck(
        penetration=max(0.0, -deepest),
        balance_force=float(np.abs(F).max()),
        balance_torque=float(np.abs(M).max()),
        friction_cone=max(cone, 0.0) if np.isfinite(cone) else 0.0,
        complementarity=comp,
        start_error=_pose_error(problem.start, R[0], x[0]),
        goal_error=_pose_error(problem.goal, R[-1], x[-1]),
    )
