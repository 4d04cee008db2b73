"""Touch points: the mesh vertices an object rests on at its start and goal.

The start and goal poses are fixed (the goal within its tolerance) and the object is at rest
at the start, so the plan must hold it there on forces at points that touch. A sampled cloud
can miss the true support: a sphere sampled every 3.6 mm misses its lowest point by 0.2 mm
(no cloud point then touches), and a denser sample's lowest point can touch within the
loaded-gap tolerance and still lie 1 mm beside the pole, where it cannot carry the sphere
alone (``sphere_roll`` at 0.7x its resolution: 0.025 N across a 1 mm gap at the start).
:func:`touch_vertices` finds the mesh vertices that then join the cloud
(:attr:`~stocs_pin.stocs.StocsOptions.touch_points`).

Distances are exact (``evaluate_exact``), the grid being the broad phase.
"""

from __future__ import annotations

import numpy as np

from .mpcc import pyramid_edges, tangent_basis
from .problem import TrajectoryProblem

__all__ = ["MAX_TOUCH_POINTS", "holds_statically", "support_offset", "touch_vertices"]

#: Touch points kept per pose and environment part at most (:func:`touch_vertices`). Not
#: tuned: a face's support polygon needs its corners (4 on a box), and 8 spread points of a
#: polygonal rim surround its centre (tests/test_stocs.py, a standing cylinder's 49).
MAX_TOUCH_POINTS = 8


def _grid_error(environment) -> float:
    """Bound on the grid's distance error, m: the trilinear grid errs by up to a quarter
    cell at concave edges (README, Mesh environments); half a cell, and at least 1 mm."""
    return max(1e-3, 0.5 * float(getattr(environment, "resolution", 0.0) or 0.0))


def _near_minimum(environment, world: np.ndarray) -> np.ndarray:
    """Indices of the points of ``world`` whose grid distance lies within the grid's error
    of the smallest one: the broad phase before exact distances."""
    coarse = environment.distance(world)
    if not len(coarse) or not np.isfinite(coarse).any():
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(coarse <= np.nanmin(coarse) + 2.0 * _grid_error(environment))


def _touching(part, environment, world: np.ndarray, coarse: np.ndarray, threshold: float,
              enough=None):
    """``(indices, unit normals, complete)`` of the points of ``world`` within ``threshold``
    (m, exact distance) of ``part``; ``coarse`` are the points' grid distances to the whole
    environment (the broad phase: only points it puts within its error of the threshold
    are evaluated exactly, in doubling chunks in the order of ``coarse``). With ``enough``
    (a function of the points found so far), the evaluation stops once it returns True for
    them, and ``complete`` says whether every candidate was evaluated."""
    candidates = np.flatnonzero(coarse <= threshold + 2.0 * _grid_error(environment))
    candidates = candidates[np.argsort(coarse[candidates], kind="stable")]
    found, normals, start, chunk = [], [], 0, 256
    while start < len(candidates):
        batch = candidates[start : start + chunk]
        phi, grad = part.evaluate_exact(world[batch])
        keep = phi <= threshold
        found.append(batch[keep])
        normals.append(_unit(grad[keep]))
        start, chunk = start + chunk, 2 * chunk
        if enough is not None and start < len(candidates) and enough(np.concatenate(found)):
            break
    if not found:  # no candidates at all
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), True
    return np.concatenate(found), np.vstack(normals), start >= len(candidates)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)


def _segment_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance from the origin to the segments ``a[i]-b[i]`` (2-D)."""
    d = b - a
    length2 = np.einsum("ij,ij->i", d, d)
    s = np.clip(-np.einsum("ij,ij->i", a, d) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + s[:, None] * d, axis=1)))


def _hull_offset(flat: np.ndarray) -> float:
    """Distance (m) from the origin to the convex hull of the 2-D points ``flat``: 0 inside."""
    from scipy.spatial import ConvexHull, QhullError

    if len(flat) >= 3:
        try:
            hull = ConvexHull(flat)
        except QhullError:  # collinear or coincident points: the segment between the extremes
            hull = None
        if hull is not None:
            if np.all(hull.equations[:, 2] <= 0.0):
                return 0.0
            ring = flat[hull.vertices]
            return _segment_distance(ring, np.roll(ring, -1, axis=0))
    centred = flat - flat.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0] if len(flat) > 1 else np.array([1.0, 0.0])
    along = centred @ axis
    return _segment_distance(flat[[np.argmin(along)]], flat[[np.argmax(along)]])


def support_offset(points: np.ndarray, normal: np.ndarray, com: np.ndarray) -> float:
    """How far (m) the centre of mass lies outside the support polygon of the contact
    ``points`` (n, 3): the distance from ``com`` to their convex hull, both projected along
    the contact ``normal`` (unit) onto its plane; 0 when the points surround it."""
    t1, t2 = tangent_basis(np.asarray(normal, dtype=np.float64).reshape(1, 3))
    basis = np.stack([t1[0], t2[0]], axis=1)
    return _hull_offset((np.asarray(points, dtype=np.float64).reshape(-1, 3) - com) @ basis)


def holds_statically(problem: TrajectoryProblem, step: int, points: np.ndarray, normals: np.ndarray) -> bool:
    """Can environment forces at the world ``points`` (unit ``normals`` (n, 3) pointing out
    of the environment), with the robot's contact, balance the object at its pose of
    ``step`` (0: the start, ``n_steps - 1``: the goal) in the solver's force model? A linear
    program: per contact a normal force and the edges of its friction pyramid
    (``problem.friction_edges``; the robot's built in the object frame as the solver's;
    ``sum(edges) <= mu * normal``), the components within ``problem.bounds.force`` (robot
    forces also within ``robot_force_limit[step]``), summing with gravity to zero force and
    torque about the centre of mass. The start is at rest (the solver fixes its twist at
    zero); at the goal of a quasi-dynamic problem the balance also has the solver's
    ``- m v / dt`` and ``- I w / dt`` terms, the twist free within ``problem.bounds``.
    Environment forces have the lower bound 0, not ``bounds.force``'s: the question is
    whether some of the points can carry the object, and only those the oracle picks get
    the bound in the solver."""
    from scipy.optimize import linprog
    from scipy.sparse import coo_matrix, hstack

    last = problem.n_steps - 1
    if step not in (0, last):
        raise ValueError(f"step must be 0 (the start) or {last} (the goal), got {step}")
    pose = problem.start if step == 0 else problem.goal
    R, x = pose.rotation, pose.translation
    com = R @ problem.body.com + x
    k = problem.friction_edges
    flo, fhi = problem.bounds.force
    n_env = _unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    groups = [(np.asarray(points, dtype=np.float64).reshape(-1, 3),
               np.concatenate([n_env[:, None, :], pyramid_edges(n_env, k)], axis=1), problem.friction, 0.0, fhi)]
    if problem.robot is not None:
        robot_hi = fhi if problem.robot_force_limit is None else min(fhi, float(problem.robot_force_limit[step]))
        n_rob = problem.robot.normals
        dirs = np.concatenate([n_rob[:, None, :], pyramid_edges(n_rob, k)], axis=1) @ R.T  # object frame, rotated
        groups.append((problem.robot.points @ R.T + x, dirs, problem.robot.friction, flo, robot_hi))
    directions, arms, cone_rows, cone_cols, cone_vals, lower, upper = [], [], [], [], [], [], []
    column = row = 0
    for p, d, mu, lo, hi in groups:
        if not len(p):
            continue
        # Per contact the columns [normal, edge_1..edge_k]: force = lam_n n + sum lam_e d_e.
        m = len(p)
        directions.append(d.reshape(-1, 3))
        arms.append(np.repeat(p - com, k + 1, axis=0))
        cols = column + np.arange(m * (k + 1)).reshape(m, k + 1)
        cone_rows.append(np.repeat(row + np.arange(m), k + 1))
        cone_cols.append(cols.ravel())
        cone_vals.append(np.tile(np.concatenate([[-mu], np.ones(k)]), m))  # sum(edges) - mu lam_n <= 0
        lower.append(np.full(m * (k + 1), lo))
        upper.append(np.full(m * (k + 1), hi))
        column, row = column + m * (k + 1), row + m
    if not column:
        return False
    d, arm = np.vstack(directions), np.vstack(arms)
    a_eq = np.vstack([d.T, np.cross(arm, d).T])  # (6, columns): force, then torque about the COM
    bounds = [np.stack([np.concatenate(lower), np.concatenate(upper)], axis=1)]
    if step == last and problem.quasi_dynamic:
        # The goal's twist (v, w), free within the bounds: - m v / dt, - I_w w / dt.
        inertia = R @ problem.body.inertia @ R.T
        dynamics = np.zeros((6, 6))
        dynamics[:3, :3] = -(problem.body.mass / problem.dt) * np.eye(3)
        dynamics[3:, 3:] = -inertia / problem.dt
        a_eq = np.hstack([a_eq, dynamics])
        w_max = problem.bounds.angular_velocity
        bounds.append(np.vstack([problem.bounds.velocity.T, np.tile([-w_max, w_max], (3, 1))]))
    b_eq = np.concatenate([-problem.body.mass * problem.gravity, np.zeros(3)])
    a_ub = coo_matrix((np.concatenate(cone_vals), (np.concatenate(cone_rows), np.concatenate(cone_cols))),
                      shape=(row, column))
    a_ub = hstack([a_ub, coo_matrix((row, a_eq.shape[1] - column))]).tocsr()
    result = linprog(np.zeros(a_eq.shape[1]), A_ub=a_ub, b_ub=np.zeros(row), A_eq=a_eq, b_eq=b_eq,
                     bounds=np.vstack(bounds), method="highs")
    return bool(result.status == 0)


def _farthest_spread(points: np.ndarray, first: int, count: int) -> np.ndarray:
    """``count`` indices into ``points`` by a greedy farthest-point order from ``first``."""
    chosen = [first]
    spread = np.linalg.norm(points - points[first], axis=1)
    while len(chosen) < min(count, len(points)) and spread.max() > 0:
        chosen.append(int(np.argmax(spread)))
        spread = np.minimum(spread, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.asarray(chosen, dtype=np.int64)


def touch_vertices(problem: TrajectoryProblem, vertices: np.ndarray, cloud: np.ndarray,
                   band: float) -> np.ndarray:
    """Object-frame mesh vertices on which the object rests at the start and the goal,
    where the ``cloud`` (object frame) does not hold it there: ``(m, 3)``, possibly empty.

    At each of the two poses, an environment part is touched when its closest vertex lies
    within ``band`` (m) of the closest vertex to the whole environment (or of zero when that
    one penetrates); its touching vertices are those within ``band`` of its closest vertex,
    and the cloud's touching points those within the same distance of the part. A part's
    touching vertices join when

    - no cloud point touches it, or
    - the vertices surround the centre of mass (:func:`support_offset` 0, along the closest
      vertex's normal) and the cloud's touching points do not, **and** the contacts at
      the pose (the cloud's touching points, and the vertices of parts it does not touch),
      with the robot, cannot balance the object (:func:`holds_statically`), **and** they
      can with those vertices added. The balance tests keep the cloud where the robot or
      friction makes up for a support polygon a little off the centre (``sphere_roll``'s
      goal, 0.8 mm off), and add no vertex that does not help.

    Where more than :data:`MAX_TOUCH_POINTS` touch a part, a greedy farthest-point order in
    its tangent plane, from its closest vertex, picks them: balance needs the support
    polygon.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    env, out = problem.environment, []
    parts = env.contact_parts
    for step, pose in ((0, problem.start), (problem.n_steps - 1, problem.goal)):
        R, x = pose.rotation, pose.translation
        world_v, world_c = vertices @ R.T + x, cloud @ R.T + x
        com = R @ problem.body.com + x
        near_v = _near_minimum(env, world_v)
        if not len(near_v):
            continue
        # The environment's distance is the smallest of its parts'.
        exact = [part.evaluate_exact(world_v[near_v]) for part in parts]
        lowest_by_part = [float(np.nanmin(phi)) if np.isfinite(phi).any() else np.inf for phi, _ in exact]
        touched = max(min(lowest_by_part), 0.0) + band
        coarse_c = env.distance(world_c)  # the cloud's broad phase, shared by the parts
        # Vertex picks per part (indices into near_v, with their unit normals), and the
        # contacts the LP is given: the cloud's touching points, or a part's vertices.
        missing, worse, held_points, held_normals = [], [], [], []
        partial = []  # (slot in held_points, part, threshold) of evaluations that stopped early
        for part, (phi, grad), lowest in zip(parts, exact, lowest_by_part):
            if lowest > touched:
                continue  # this part is not where the object rests
            touching = np.flatnonzero(phi <= lowest + band)
            first = int(np.argmin(phi[touching]))
            normal = _unit(grad[touching[[first]]])[0]
            vertex_offset = support_offset(world_v[near_v[touching]], normal, com)

            def as_good(found, normal=normal, vertex_offset=vertex_offset):
                # Where the vertices do not surround the centre either, the object does not
                # rest on this part alone (the robot holds it): one touching point will do.
                return len(found) > 0 and (vertex_offset > 0.0 or
                                           support_offset(world_c[found], normal, com) <= vertex_offset)

            # The evaluation stops once the cloud's points found hold the centre as well.
            on_part, normals_c, complete = _touching(part, env, world_c, coarse_c, lowest + band, as_good)
            picked = touching[_farthest_spread(_flat(world_v[near_v[touching]], normal), first, MAX_TOUCH_POINTS)]
            if not len(on_part):  # the cloud does not touch this part: its vertices join
                missing.append(picked)
                held_points.append(world_v[near_v[picked]])
                held_normals.append(_unit(grad[picked]))
                continue
            if not complete:
                partial.append((len(held_points), part, lowest + band))
            held_points.append(world_c[on_part])
            held_normals.append(normals_c)
            if not as_good(on_part):
                worse.append((picked, _unit(grad[picked])))
        joining = missing
        if worse:  # the LPs need every touching point of the parts that stopped early
            for slot, part, threshold in partial:
                on_part, held_normals[slot], _ = _touching(part, env, world_c, coarse_c, threshold)
                held_points[slot] = world_c[on_part]
        if worse and not holds_statically(problem, step, np.vstack(held_points), np.vstack(held_normals)):
            more_points = [world_v[near_v[picked]] for picked, _ in worse]
            more_normals = [normals for _, normals in worse]
            if holds_statically(problem, step, np.vstack(held_points + more_points),
                                np.vstack(held_normals + more_normals)):
                joining = missing + [picked for picked, _ in worse]  # they hold it where the cloud cannot
        out.extend(vertices[near_v[picked]] for picked in joining)
    return np.unique(np.vstack(out), axis=0) if out else np.zeros((0, 3))


def _flat(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``points`` projected onto the plane through the origin normal to ``normal``."""
    return points - np.outer(points @ normal, normal)
