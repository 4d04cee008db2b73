r"""Independent physics check of a planned trajectory.

Everything is recomputed from the result's *decisions* -- its poses, the cloud indices of
its contact points and the world forces -- together with the problem, the object's point
cloud and (optionally) the object and environment meshes. The solver's reported world
points (``result.contact_points``, ``result.robot_points``) and residuals are never used:
contact points are rebuilt as ``X_t * cloud[contact_indices[t]]`` and robot points as
``X_t * robot.points``; the reported points are only compared with the rebuilt ones.
Velocities come from finite differences of the poses (backward Euler), never from the
result's twists, which are only compared with them.

Checks (units in brackets; each has a tolerance in :class:`Tolerances`)

=======================  ===================================================================
``penetration``          deepest penetration of the whole cloud at any step (the grid as
                         broad phase, exact distances of a step's deepest points) [m]
``balance_force/torque`` quasi-dynamic Newton-Euler residual about the centre of mass
                         ``sum f + m g - m v/dt``, ``sum (p - c) x f - R I R^T w/dt`` [N, N m]
``friction_cone``        ``|f_t| - mu f_n`` of the environment forces (about the SDF normal
                         at the rebuilt point; on a mesh, its nearest face's normal) and
                         of the robot forces (about the robot
                         normal rotated to world) [N]
``complementarity``      ``f_n max(phi, 0)`` at the contact points [N m]
``dissipation``          maximal dissipation with sliding (below) [W]
``twist_linear/angular`` the result's twists against finite differences of the poses
                         [m/s, rad/s]
``*_bound``              velocity, angular velocity, force and position bounds (excess) [SI]
                         (the normal force components of ``complementarity``, ``dissipation``
                         and the force bound are about the same normal as the cone: on a
                         mesh, the nearest face's; at an edge or vertex Coal's tie-break
                         picks one of its faces)
``start/goal_error``     ``max(|x - x_ref|_inf, |log3(R_ref^T R)|_inf)`` [m and rad]
``reported_points``      result's world points against the rebuilt ones [m]
``widest_loaded_gap``    largest ``phi`` at a contact point whose force exceeds 1 % of the
                         weight [m] (at most ``LOADED_GAP_TOLERANCE`` = 0.05 mm); with
                         the environment parts also on the exact environment (``_exact``:
                         Coal distances to mesh parts, not the grid)
``mesh_penetration``     exact object-mesh penetration into the environment, with Coal (see
                         :func:`mesh_check`) [m]
=======================  ===================================================================

**Maximal dissipation.** With sliding friction the solver models Coulomb friction with a
pyramid of k edges evenly spaced in the tangent plane (inscribed in the cone) and the
complementarity of :mod:`stocs_pin.mpcc`. For any such pyramid, maximal dissipation means
``f_t . s = -mu f_n h(s)`` with ``s`` the tangential slip velocity of the contact point and
``h(s) = max_k(-d_k . s) >= |s| cos(pi/k)``: the friction force lies on the pyramid edge(s)
closest to ``-s`` (within ``pi/k`` of anti-parallel) and saturates the pyramid. The check is
the basis-free residual ``D = f_t . s + mu f_n |s| cos(pi/k)`` (>= 0 is a violation, in W):
it is <= 0 under exact maximal dissipation whatever the pyramid's orientation, and the
relaxed complementarity bounds it by the sum of the k + 1 slip pair products
(``sum_k lam_k (gamma + d_k . v) + gamma (mu lam_n - sum lam_k) = f_t . v + mu lam_n gamma``
with ``gamma >= h(s)``). A friction force along the slip, or below the cone while
slipping, makes it positive. The slip velocity of body point ``y`` at step t is
``v_t + w_t x R_t y`` with the finite-difference twist of the poses.

**NaN.** Every comparison is NaN-safe: a NaN anywhere in a checked quantity makes that
check fail (``nan <= tol`` is False, and maxima propagate NaN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np
import pinocchio as pin

from .geometry.sdf import exact_by_part, exact_deepest_per_pose
from .problem import TrajectoryProblem

__all__ = [
    "CHECK_FAILED",
    "LOADED_FORCE_FRACTION",
    "LOADED_GAP_TOLERANCE",
    "REBUILD_TOLERANCE",
    "Failure",
    "MeshCheck",
    "PhysicsCheck",
    "Tolerances",
    "check",
    "check_task",
    "exact_distance",
    "mesh_check",
]

#: ``StocsResult.status`` of a plan whose solve converged but whose independent check failed.
CHECK_FAILED = "check_failed"

#: A contact force counts as "loaded" in the widest-loaded-gap report above this fraction
#: of the object's weight.
LOADED_FORCE_FRACTION = 1e-2

#: Widest gap, m, that a contact force above ``LOADED_FORCE_FRACTION`` of the weight may
#: act across (the goal of issue 12: forces only where the object touches). Unlike the
#: other tolerances it is not derived from the solver's settings: it is what a plan must
#: achieve, and the Scholtes homotopy (``ScholtesOptions``) is set to achieve it.
LOADED_GAP_TOLERANCE = 5e-5

#: Largest accepted distance between a reported world point and the one rebuilt from the
#: pose, m: poses are stored as (x, y, z, qx, qy, qz, qw), whose round trip costs ~1e-16
#: relative; anything above this is a different point.
REBUILD_TOLERANCE = 1e-9


# =========================================================================== tolerances
@dataclass(frozen=True)
class Tolerances:
    """Largest accepted value of each check (see the module docstring for the units).

    Build them with :meth:`from_options` from the options the solver used: every default
    is derived from one solver setting, never written twice; ``widest_loaded_gap`` is
    ``StocsOptions.loaded_gap_tolerance``, by default ``LOADED_GAP_TOLERANCE`` (no force
    above 1 % of the weight across a gap wider than 0.05 mm), a goal rather than a
    consequence of the settings (``inf`` reports only);
    ``mesh_penetration`` defaults to ``penetration``.
    """

    penetration: float
    balance_force: float
    balance_torque: float
    friction_cone: float
    complementarity: float
    dissipation: float
    twist_linear: float
    twist_angular: float
    velocity_bound: float
    angular_velocity_bound: float
    force_bound: float
    position_bound: float
    start_error: float
    goal_error: float
    reported_points: float = REBUILD_TOLERANCE
    widest_loaded_gap: float = LOADED_GAP_TOLERANCE
    mesh_penetration: float | None = None  # None: same as ``penetration``

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if not (isinstance(value, (int, float)) and value >= 0):  # NaN fails too
                raise ValueError(f"Tolerances.{f.name} must be a number >= 0, got {value!r}")

    @classmethod
    def from_options(cls, problem: TrajectoryProblem, options=None, **overrides) -> Tolerances:
        """Tolerances implied by the solver's settings: :class:`StocsOptions` (default
        ones when None) or the :class:`SQPOptions` of an inner solve.

        With ``tol = SQPOptions.tolerance`` (the largest scaled violation of a converged
        solve; rows are divided by the weight ``W``, weight x size ``W L``, size ``L``,
        speed ``V = L / dt``), the dimensionless ``eps = ScholtesOptions.eps_min`` (the rows
        are ``a b <= eps W L`` for distance pairs, ``a b <= eps W V`` for sliding pairs,
        :class:`~stocs_pin.constraints.Complementarity`) and the QP's ``eps_abs`` (how well
        variable bounds hold):

        - penetration: ``StocsOptions.penetration_tolerance``;
        - twists: ``tol L / dt`` and ``tol / dt`` (backward Euler rows);
        - balance: ``tol W + m (tol L / dt) / dt`` and ``tol W L + |I| (tol / dt) / dt``
          (the balance rows, plus the twist residual carried through ``m v / dt``);
        - friction cone: ``tol W + (k + 1) eps_abs``;
        - complementarity: ``eps W L + tol L (W + f_max)`` (the relaxed pair within its
          scaled row tolerance, and the slack residual of ``s_phi = phi``);
        - dissipation: ``(k + 1)(eps + tol) W V + tol V (k + 2) W_f`` with ``W_f = W +
          f_max`` (the k + 1 relaxed pairs, plus the slack and twist residuals);
        - widest loaded gap: ``StocsOptions.loaded_gap_tolerance`` (default
          ``LOADED_GAP_TOLERANCE``);
        - bounds: ``eps_abs`` (forces, position) and the twist tolerances (velocities);
        - start/goal: the problem's relaxation plus ``max(tol, eps_abs)`` (rotation rows
          are unscaled, positions are bounds).
        """
        from .sqp import SQPOptions
        from .stocs import StocsOptions

        if isinstance(options, SQPOptions):  # an inner solve on its own
            options = StocsOptions(sqp=options)
        opts = options if options is not None else StocsOptions()
        tol = opts.sqp.tolerance
        eps = opts.sqp.scholtes.eps_min
        eps_abs = opts.sqp.qp.eps_abs
        W = max(problem.weight, 1e-9)
        L = problem.body.size
        dt = problem.dt
        k = problem.friction_edges
        m = problem.body.mass
        inertia = float(np.linalg.norm(problem.body.inertia, 2))
        f_max = problem.bounds.force[1]
        speed = L / dt
        values = dict(
            penetration=opts.penetration_tolerance,
            balance_force=tol * W + m * (tol * L / dt) / dt,
            balance_torque=tol * W * L + inertia * (tol / dt) / dt,
            friction_cone=tol * W + (k + 1) * eps_abs,
            complementarity=eps * W * L + tol * L * (W + f_max),
            dissipation=(k + 1) * (eps + tol) * W * speed + tol * speed * (k + 2) * (W + f_max),
            twist_linear=tol * L / dt,
            twist_angular=tol / dt,
            velocity_bound=tol * L / dt + eps_abs,
            angular_velocity_bound=tol / dt + eps_abs,
            force_bound=eps_abs,
            position_bound=eps_abs,
            start_error=problem.start_tolerance + max(tol, eps_abs),
            goal_error=problem.goal_tolerance + max(tol, eps_abs),
            widest_loaded_gap=opts.loaded_gap_tolerance,
        )
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class Failure:
    """One failed check: its name, the value found, the tolerance, and where."""

    name: str
    value: float
    tolerance: float
    where: str = ""

    def __str__(self) -> str:
        at = f" ({self.where})" if self.where else ""
        return f"{self.name} = {self.value:.3e} > {self.tolerance:.3e}{at}"


# =========================================================================== helpers
def _worst(values) -> float:
    """``max(values)`` with NaN propagated (a NaN anywhere gives NaN); 0 when empty."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 0:
        return 0.0
    return float(np.max(arr))  # np.max propagates NaN, unlike Python's max


def _argworst(values) -> int:
    """Index of the worst entry (a NaN counts as worst)."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    nan = np.flatnonzero(np.isnan(arr))
    return int(nan[0]) if nan.size else int(np.argmax(arr))


def _rotations(quaternions_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (T, 3, 3) from (T, 4) quaternions in Pinocchio order (x, y, z, w).

    Normalised; NaN in, NaN out (``pin.XYZQUATToSE3`` would not propagate it).
    """
    q = np.asarray(quaternions_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)  # fmt: skip


def _log3(R: np.ndarray) -> np.ndarray:
    """``pin.log3`` of one rotation, NaN for a non-finite matrix."""
    if not np.all(np.isfinite(R)):
        return np.full(3, np.nan)
    return pin.log3(R)


def _pose_error(ref: pin.SE3, R: np.ndarray, x: np.ndarray) -> float:
    return _worst(np.concatenate([np.abs(x - ref.translation), np.abs(_log3(ref.rotation.T @ R))]))


def _split(vectors: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normal component (n,) and tangential part (n, 3) of row vectors about unit normals."""
    fn = np.einsum("nj,nj->n", vectors, normals)
    return fn, vectors - fn[:, None] * normals


# =========================================================================== mesh check
@dataclass(frozen=True)
class MeshCheck:
    """The object mesh at each planned pose against the environment, exactly, with Coal.

    Attributes:
        distance: (T,) smallest distance between the object mesh and any environment part,
            m; 0 where they intersect.
        penetration: (T,) penetration depth where they intersect (0 elsewhere), m: the
            largest over the parts (see :func:`mesh_check` for what it measures per kind).
        part: (T,) index (file order) of the part giving the penetration, or of the closest
            part when none intersects.
    """

    distance: np.ndarray
    penetration: np.ndarray
    part: np.ndarray

    @property
    def max_penetration(self) -> float:
        return _worst(self.penetration)

    @property
    def min_distance(self) -> float:
        return float(np.min(self.distance)) if self.distance.size else math.inf


def _bvh(vertices: np.ndarray, faces: np.ndarray):
    import coal

    model = coal.BVHModelOBBRSS()
    model.beginModel(len(faces), len(vertices))
    model.addVertices(np.ascontiguousarray(vertices, dtype=np.float64))
    model.addTriangles(np.ascontiguousarray(faces, dtype=np.int64))
    model.endModel()
    return model


def _coal_geometry(part):
    """``(geometry, placement, is_mesh)`` of an environment part for Coal (world frame)."""
    import coal

    from .geometry.sdf import Box, Capsule, HalfSpace, Sphere

    sdf = part.sdf
    identity = coal.Transform3s()
    if part.mesh is not None:
        return _bvh(part.mesh.vertices, part.mesh.faces), identity, True
    if isinstance(sdf, HalfSpace):  # {p : n.p <= offset}, as coal.Halfspace
        return coal.Halfspace(sdf.normal, sdf.offset), identity, False
    if isinstance(sdf, Box):
        return coal.Box(*(2.0 * sdf.half_extents)), coal.Transform3s(sdf.rotation, sdf.translation), False
    if isinstance(sdf, Sphere):
        return coal.Sphere(sdf.radius), coal.Transform3s(np.eye(3), sdf.center), False
    if isinstance(sdf, Capsule):
        axis = sdf.p1 - sdf.p0
        length = float(np.linalg.norm(axis))
        centre = 0.5 * (sdf.p0 + sdf.p1)
        if length == 0.0:
            return coal.Sphere(sdf.radius), coal.Transform3s(np.eye(3), centre), False
        # coal.Capsule(radius, length) lies along its local z axis, centred.
        R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis / length).matrix()
        return coal.Capsule(sdf.radius, length), coal.Transform3s(R, centre), False
    raise ValueError(f"environment part of kind {part.kind!r} ({type(sdf).__name__}) has no Coal geometry")


def _mesh_signed_distance(points: np.ndarray, part, bvh) -> np.ndarray:
    """Signed distance of world ``points`` (n, 3) to a mesh part: the exact distance to the
    mesh (Coal) with the sign read from the part's SDF away from the surface.

    Coal gives the distance ``d`` and the nearest mesh point ``q``. The sign is the grid's
    at ``p`` where the grid puts ``p`` at least half a cell ``h`` from the surface (the
    trilinear interpolant of a kink lies within a quarter cell of it, so the sign holds
    there); nearer, it is the grid's sign at ``q + 0.75 h u`` (``u = (p - q) / d``): three
    quarters of a cell from the surface on the point's side, deep enough for the grid's
    sign to hold and shallow enough to stay inside parts thicker than 0.75 h. For an exact
    SDF the sign is read at ``p`` itself.
    """
    import coal

    sdf = part.sdf
    h = float(getattr(sdf, "resolution", 0.0))
    probe = coal.Sphere(1e-12)
    request, identity = coal.DistanceRequest(), coal.Transform3s()
    distance = np.empty(len(points))
    nearest = np.empty((len(points), 3))
    for i, p in enumerate(points):  # Coal's exact point-to-mesh query (C++), ~20 us each
        res = coal.DistanceResult()
        distance[i] = coal.distance(probe, coal.Transform3s(np.eye(3), p), bvh, identity, request, res)
        nearest[i] = res.getNearestPoint2()
    distance = np.maximum(distance, 0.0)
    phi = sdf.distance(points)
    inside = phi < 0.0
    if h > 0:
        near = np.abs(phi) < 0.5 * h
        u = (points[near] - nearest[near]) / np.maximum(distance[near], 1e-300)[:, None]
        inside[near] = sdf.distance(nearest[near] + 0.75 * h * u) < 0.0
    return np.where(inside, -distance, distance)


def _sampled_depth(samples_world: np.ndarray, part, bvh) -> float:
    """Deepest penetration of world ``samples`` into a mesh part
    (:func:`_mesh_signed_distance` on the samples whose SDF value is below half a grid
    cell, the grid's interpolation error being below that)."""
    h = float(getattr(part.sdf, "resolution", 0.0))
    phi = part.sdf.distance(samples_world)
    candidates = samples_world[phi < 0.5 * h] if h > 0 else samples_world[phi < 0.0]
    if not len(candidates):
        return 0.0
    return max(0.0, -float(_mesh_signed_distance(candidates, part, bvh).min()))


def exact_distance(points: np.ndarray, environment_parts) -> np.ndarray:
    """Signed distance of world ``points`` to the union of the parts, exact on mesh parts
    (:func:`_mesh_signed_distance`) and primitives (closed form): ``min`` over the parts
    (exact outside the union, where gaps are measured)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(points), np.inf)
    if not len(points):
        return out
    for part in environment_parts:
        if part.mesh is not None:
            phi = _mesh_signed_distance(points, part, _bvh(part.mesh.vertices, part.mesh.faces))
        else:
            phi = part.sdf.distance(points)
        out = np.minimum(out, phi)
    return out


def _collides(obj, T_obj, geom, T_geom) -> bool:
    import coal

    request = coal.CollisionRequest()
    result = coal.CollisionResult()
    return coal.collide(obj, T_obj, geom, T_geom, request, result) > 0


def mesh_check(mesh, placements, environment_parts, surface_resolution: float = 1e-3) -> MeshCheck:
    """Distances and penetration depths of the object ``mesh`` against the environment.

    Args:
        mesh: the object's :class:`~stocs_pin.geometry.mesh.TriangleMesh`, object frame.
        placements: ``oMb`` poses, a sequence of ``pin.SE3`` or a (T, 7) array
            ``[x, y, z, qx, qy, qz, qw]``.
        environment_parts: the :class:`~stocs_pin.tasks.EnvironmentPart` s of the task
            (half-spaces, boxes, spheres and capsules as Coal shapes, meshes as
            ``coal.BVHModelOBBRSS``).
        surface_resolution: spacing of the object-surface samples used against mesh
            parts, m.

    What the numbers are (measured on coal 3.0.3):

    - distance: ``coal.distance`` between the object's BVH and the part, exact (>= 0 when
      separate; 0 when they intersect).
    - penetration against a half-space, box, sphere or capsule: ``coal.collide`` with
      contacts, one per intersecting object triangle (GJK/EPA against the convex shape);
      the depth is the largest triangle depth, i.e. the translation that separates the
      deepest triangle from the part. Against a half-space and a sphere it equals the depth
      of the deepest point of the object's surface; against a box it is at least that.
      Exact to round-off (tested on boxes at known heights and depths).
    - penetration against a mesh part: Coal's BVH-BVH collision tells exactly *whether*
      the meshes' triangles intersect, but gives no usable depth (its contacts carry
      ``penetration_depth`` values such as -0.55 m unrelated to the overlap, and a
      negative ``security_margin`` does not give one either), and an open mesh (a sofa)
      can hide the object behind its surface without any triangle crossing. The depth is
      therefore the deepest of the object's mesh vertices and of its surface sampled at
      ``surface_resolution`` (area-uniform), each with its exact distance to the mesh
      (Coal) and the sign of :func:`_mesh_signed_distance`. It is a lower bound of the deepest
      surface point's depth, short of it by at most the sampling gap times the slope of
      the penetrating feature (an environment edge poking into a face between samples);
      exact for flat faces and for penetrating object vertices.
    """
    import coal

    if not environment_parts:
        raise ValueError("mesh_check needs the environment parts (Task.environment_parts)")
    if isinstance(placements, np.ndarray):
        arr = np.asarray(placements, dtype=np.float64)
        rotations, positions = _rotations(arr[:, 3:]), arr[:, :3]
    else:
        rotations = np.array([p.rotation for p in placements])
        positions = np.array([p.translation for p in placements])
    T = len(positions)
    distance = np.full(T, math.inf)
    penetration = np.zeros(T)
    part_of = np.full(T, -1, dtype=np.int64)
    if not (np.all(np.isfinite(rotations)) and np.all(np.isfinite(positions))):
        nan = np.full(T, np.nan)
        return MeshCheck(nan, nan.copy(), part_of)
    obj = _bvh(mesh.vertices, mesh.faces)
    geoms = [_coal_geometry(p) for p in environment_parts]
    samples = None
    if any(is_mesh for _, _, is_mesh in geoms):
        from .geometry.pointcloud import sample_surface

        samples = np.concatenate([mesh.vertices, sample_surface(mesh, surface_resolution, seed=0)])
    for t in range(T):  # a loop over time steps and parts; Coal does the triangles
        R, x = rotations[t], positions[t]
        T_obj = coal.Transform3s(R, x)
        for j, (geom, T_geom, is_mesh) in enumerate(geoms):
            d_req, d_res = coal.DistanceRequest(), coal.DistanceResult()
            d = max(0.0, coal.distance(obj, T_obj, geom, T_geom, d_req, d_res))
            depth = 0.0
            if is_mesh:
                if _collides(obj, T_obj, geom, T_geom):
                    d = 0.0
                depth = _sampled_depth(samples @ R.T + x, environment_parts[j], geom)
                if depth > 0.0:
                    d = 0.0
            else:
                c_req = coal.CollisionRequest()
                c_req.enable_contact = True
                c_req.num_max_contacts = max(1, len(mesh.faces))
                c_res = coal.CollisionResult()
                if coal.collide(obj, T_obj, geom, T_geom, c_req, c_res):
                    d = 0.0
                    depths = [c_res.getContact(i).penetration_depth for i in range(c_res.numContacts())]
                    depth = max(0.0, -min(depths))
            if d < distance[t]:
                distance[t] = d
                if penetration[t] == 0.0:
                    part_of[t] = j
            if depth > penetration[t]:
                penetration[t], part_of[t] = depth, j
    return MeshCheck(distance, penetration, part_of)


# =========================================================================== the check
@dataclass(frozen=True)
class PhysicsCheck:
    """Residuals of a trajectory (all >= 0 except ``widest_loaded_gap``; units in brackets).

    Attributes:
        penetration: deepest penetration of any cloud point at any step [m].
        balance_force, balance_torque: largest Newton-Euler residual [N], [N m].
        friction_cone: largest ``|f_t| - mu f_n`` over the environment and robot forces [N]
            (0 when every force is inside its cone).
        complementarity: largest ``f_n * max(phi, 0)`` over the contact points [N m].
        widest_loaded_gap: largest ``phi`` among contact points whose force exceeds
            ``LOADED_FORCE_FRACTION`` of the weight [m]; ``-inf`` when none is loaded.
        widest_loaded_gap_force: the force magnitude there [N] (0 when none is loaded).
        dissipation: largest maximal-dissipation residual ``D`` (module docstring) [W]; 0
            without sliding.
        twist_linear, twist_angular: largest difference between the result's twists and
            finite differences of its poses [m/s], [rad/s].
        velocity_bound, angular_velocity_bound, force_bound, position_bound: largest excess
            over the bounds (finite-difference twists, normal force components, positions).
        start_error, goal_error: infinity norms of the position [m] and rotation [rad]
            errors to the start and goal, the larger of the two.
        reported_points: largest distance between the result's world points and the
            rebuilt ones [m].
        mesh: the Coal mesh-level check, or None when no mesh was given.
        widest_loaded_gap_exact: the widest loaded gap on the exact environment
            (:func:`exact_distance`: Coal on mesh parts), or None without the parts;
            ``widest_loaded_gap_exact_force`` the force there [N].
        tolerances: what each value is compared with.
        where: for each check, where its worst value occurs (step and point).
    """

    penetration: float
    balance_force: float
    balance_torque: float
    friction_cone: float
    complementarity: float
    widest_loaded_gap: float
    widest_loaded_gap_force: float
    dissipation: float
    twist_linear: float
    twist_angular: float
    velocity_bound: float
    angular_velocity_bound: float
    force_bound: float
    position_bound: float
    start_error: float
    goal_error: float
    reported_points: float
    tolerances: Tolerances
    mesh: MeshCheck | None = None
    widest_loaded_gap_exact: float | None = None
    widest_loaded_gap_exact_force: float = 0.0
    where: dict = field(default_factory=dict)

    _CHECKED = ("penetration", "balance_force", "balance_torque", "friction_cone", "complementarity",
                "widest_loaded_gap", "dissipation", "twist_linear", "twist_angular", "velocity_bound",
                "angular_velocity_bound", "force_bound", "position_bound", "start_error", "goal_error",
                "reported_points")  # fmt: skip

    def failures(self) -> list[Failure]:
        """Every check whose value exceeds its tolerance (or is NaN), worst place included."""
        out = []
        for name in self._CHECKED:
            value, tol = getattr(self, name), getattr(self.tolerances, name)
            if not value <= tol:  # NaN-safe: nan <= tol is False
                out.append(Failure(name, value, tol, self.where.get(name, "")))
        if self.widest_loaded_gap_exact is not None:
            value, tol = self.widest_loaded_gap_exact, self.tolerances.widest_loaded_gap
            if not value <= tol:
                out.append(Failure("widest_loaded_gap_exact", value, tol, self.where.get("widest_loaded_gap_exact", "")))
        if self.mesh is not None:
            tol = self.tolerances.mesh_penetration
            tol = self.tolerances.penetration if tol is None else tol
            value = self.mesh.max_penetration
            if not value <= tol:
                t = _argworst(self.mesh.penetration)
                out.append(Failure("mesh_penetration", value, tol, f"step {t}, part {int(self.mesh.part[t])}"))
        return out

    def passes(self) -> bool:
        """True when no check fails (:meth:`failures` is empty)."""
        return not self.failures()

    def report(self) -> list[str]:
        """One line per check: value, tolerance, verdict."""
        lines = []
        failed = {f.name for f in self.failures()}
        for name in self._CHECKED:
            value, tol = getattr(self, name), getattr(self.tolerances, name)
            mark = "FAIL" if name in failed else "ok"
            at = self.where.get(name, "")
            lines.append(f"  {name:24s} {value:11.3e}  (tol {tol:.3e})  {mark:4s} {at}")
        if self.widest_loaded_gap_exact is not None:
            mark = "FAIL" if "widest_loaded_gap_exact" in failed else "ok"
            lines.append(f"  {'widest_loaded_gap_exact':24s} {self.widest_loaded_gap_exact:11.3e}  (tol "
                         f"{self.tolerances.widest_loaded_gap:.3e})  {mark:4s} "
                         f"{self.where.get('widest_loaded_gap_exact', '')}")
        if self.mesh is not None:
            tol = self.tolerances.penetration if self.tolerances.mesh_penetration is None \
                else self.tolerances.mesh_penetration
            mark = "FAIL" if "mesh_penetration" in failed else "ok"
            lines.append(f"  {'mesh_penetration':24s} {self.mesh.max_penetration:11.3e}  (tol {tol:.3e})  {mark:4s}"
                         f" cloud {self.penetration:.3e}; min mesh distance {self.mesh.min_distance:.3e} m")
        return lines

    def summary(self) -> dict:
        """JSON-ready values, tolerances and failures."""
        out = {name: getattr(self, name) for name in self._CHECKED}
        out["widest_loaded_gap_force"] = self.widest_loaded_gap_force
        if self.widest_loaded_gap_exact is not None:
            out["widest_loaded_gap_exact"] = self.widest_loaded_gap_exact
            out["widest_loaded_gap_exact_force"] = self.widest_loaded_gap_exact_force
        if self.mesh is not None:
            out["mesh_penetration"] = self.mesh.max_penetration
            out["mesh_min_distance"] = self.mesh.min_distance
        out["tolerances"] = {f.name: getattr(self.tolerances, f.name) for f in fields(self.tolerances)}
        out["failures"] = [str(f) for f in self.failures()]
        return out


def _contact_distances(env, points: np.ndarray, parts: np.ndarray | None):
    """Exact distances and normals of contact points to their own environment part (the
    whole environment when the result names no parts); on a mesh the normal is the nearest
    face's own, not the solver's smoothed contact normal."""
    if parts is None:
        return env.evaluate_exact(points, face_normals=True)
    parts = np.asarray(parts, dtype=np.int64)
    fields = env.contact_parts
    if len(parts) != len(points) or (len(parts) and (parts.min() < 0 or parts.max() >= len(fields))):
        raise ValueError(f"contact parts {parts.tolist()} do not match {len(points)} contacts and "
                         f"{len(fields)} environment parts")
    return exact_by_part(fields, points, parts, face_normals=True)


def check(problem: TrajectoryProblem, result, cloud: np.ndarray, options=None, *, tolerances=None,
          mesh=None, environment_parts=None, chunk: int = 200_000) -> PhysicsCheck:
    """Recompute the physics of ``result`` for ``problem`` and the object's ``cloud``.

    Args:
        problem: the problem that was solved.
        result: a :class:`~stocs_pin.stocs.StocsResult` (its poses, contact indices and
            forces are used; its world points and twists are only compared).
        cloud: the object's point cloud (n, 3), object frame: the one the solver was given.
        options: the :class:`~stocs_pin.stocs.StocsOptions` of the solve (default ones if
            None): the tolerances derive from it (:meth:`Tolerances.from_options`).
        tolerances: explicit tolerances instead.
        mesh, environment_parts: the object mesh (object frame) and the environment parts;
            with both, the Coal mesh-level check (:func:`mesh_check`) runs too.
    """
    tol = tolerances if tolerances is not None else Tolerances.from_options(problem, options)
    cloud = np.asarray(cloud, dtype=np.float64)
    refined = np.asarray(getattr(result, "refined_points", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    if len(refined):  # the solver's cloud: the given one, the touch points and the mesh refinement's
        cloud = np.vstack([cloud, refined])
    pose_array = np.asarray(result.pose_array, dtype=np.float64)
    T = len(pose_array)
    if T != problem.n_steps:
        raise ValueError(f"result has {T} poses, the problem {problem.n_steps} steps")
    if len(result.contact_indices) != T or len(result.contact_forces) != T:
        raise ValueError("result contact_indices / contact_forces must have one entry per step")
    R = _rotations(pose_array[:, 3:])
    x = pose_array[:, :3]
    env, body, dt = problem.environment, problem.body, problem.dt
    m, mu, k = body.mass, problem.friction, problem.friction_edges
    where: dict[str, str] = {}

    # Whole-cloud penetration, brute force in chunks of points (no loop over single points);
    # at a step the grid puts into the environment, its deepest points' exact distances
    # decide (exact_deepest_per_pose: the grid underestimates near concave edges).
    deepest = np.full(T, np.inf)
    for s in range(0, len(cloud), chunk):
        pts = np.einsum("tij,nj->tni", R, cloud[s : s + chunk]) + x[:, None, :]
        deepest = np.minimum(deepest, exact_deepest_per_pose(env, pts))  # np.minimum propagates NaN
    depth = np.maximum(0.0, -deepest)
    depth[np.isnan(deepest)] = np.nan
    where["penetration"] = f"step {_argworst(depth)}"

    # Finite-difference twists (backward Euler), world frame; the object starts at rest.
    v_fd = np.zeros((T, 3))
    w_fd = np.zeros((T, 3))
    v_fd[1:] = np.diff(x, axis=0) / dt
    for t in range(1, T):  # a loop over time steps
        w_fd[t] = _log3(R[t] @ R[t - 1].T) / dt

    com = x + np.einsum("tij,j->ti", R, body.com)
    F = np.tile(m * problem.gravity, (T, 1))
    M = np.zeros((T, 3))
    per_step = {n: np.zeros(T) for n in ("cone", "comp", "diss", "force_bound", "reported")}
    gap = np.full(T, -np.inf)
    gap_force = np.zeros(T)
    loaded = LOADED_FORCE_FRACTION * problem.weight
    flo, fhi = problem.bounds.force
    cos_k = math.cos(math.pi / k)
    loaded_points = []  # (step, world points, force magnitudes) of the loaded contacts
    contact_parts = getattr(result, "contact_parts", None)
    if contact_parts is not None and len(contact_parts) != T:
        raise ValueError(f"result contact_parts has {len(contact_parts)} steps, expected {T}")
    for t in range(T):  # a loop over time steps; the points inside are vectorised
        idx = np.asarray(result.contact_indices[t], dtype=np.int64)
        f = np.asarray(result.contact_forces[t], dtype=np.float64).reshape(-1, 3)
        if len(idx) != len(f):
            raise ValueError(f"step {t}: {len(idx)} contact indices but {len(f)} forces")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(cloud)):
            raise ValueError(f"step {t}: contact index out of range for a cloud of {len(cloud)} points")
        if not len(idx):
            continue
        y = cloud[idx]
        Ry = y @ R[t].T
        p = Ry + x[t]
        reported = np.asarray(result.contact_points[t], dtype=np.float64).reshape(-1, 3)
        per_step["reported"][t] = _worst(np.linalg.norm(reported - p, axis=1)) if reported.shape == p.shape \
            else np.inf
        F[t] += f.sum(axis=0)
        M[t] += np.cross(p - com[t], f).sum(axis=0)
        phi, grad = _contact_distances(env, p, None if contact_parts is None else contact_parts[t])
        n = grad / np.linalg.norm(grad, axis=1, keepdims=True)
        fn, ft = _split(f, n)
        ft_norm = np.linalg.norm(ft, axis=1)
        per_step["cone"][t] = _worst(ft_norm - mu * fn)
        per_step["comp"][t] = _worst(np.abs(fn) * np.maximum(phi, 0.0))  # np.maximum keeps NaN
        per_step["force_bound"][t] = _worst(np.maximum(flo - fn, fn - fhi))
        heavy = np.linalg.norm(f, axis=1) > loaded
        heavy |= np.isnan(f).any(axis=1)
        if heavy.any():
            j = _argworst(phi[heavy])
            gap[t] = phi[heavy][j]
            gap_force[t] = float(np.linalg.norm(f[heavy][j]))
            loaded_points.append((t, p[heavy], np.linalg.norm(f[heavy], axis=1)))
        if problem.sliding and t > 0:
            slip = v_fd[t] + np.cross(w_fd[t], Ry)
            _, s_t = _split(slip, n)
            D = np.einsum("nj,nj->n", ft, s_t) + mu * fn * np.linalg.norm(s_t, axis=1) * cos_k
            per_step["diss"][t] = _worst(D)

    robot_cone = np.zeros(T)
    robot_bound = np.zeros(T)
    robot_reported = 0.0
    if problem.robot is not None:
        fr = np.asarray(result.robot_forces, dtype=np.float64)
        if fr.shape != (T, problem.n_robot, 3):
            raise ValueError(f"result robot_forces has shape {fr.shape}, expected {(T, problem.n_robot, 3)}")
        pr = np.einsum("tij,kj->tki", R, problem.robot.points) + x[:, None, :]
        rep = np.asarray(result.robot_points, dtype=np.float64)
        robot_reported = _worst(np.linalg.norm(rep - pr, axis=2)) if rep.shape == pr.shape else math.inf
        F += fr.sum(axis=1)
        M += np.cross(pr - com[:, None, :], fr).sum(axis=1)
        n_w = np.einsum("tij,kj->tki", R, problem.robot.normals)
        fn = np.einsum("tkj,tkj->tk", fr, n_w)
        ft = np.linalg.norm(fr - fn[..., None] * n_w, axis=2)
        robot_cone = np.max(ft - problem.robot.friction * fn, axis=1)
        # The robot's normal force is a pyramid coordinate: bounded like every force, and per
        # step by the arm's limit when the plan was re-planned for it (robot_force_limit).
        r_hi = np.full(T, fhi) if problem.robot_force_limit is None else np.minimum(fhi, problem.robot_force_limit)
        robot_bound = np.max(np.maximum(flo - fn, fn - r_hi[:, None]), axis=1)
    if problem.quasi_dynamic and T > 1:
        I_w = R[1:] @ body.inertia @ np.swapaxes(R[1:], 1, 2)
        F[1:] -= m * v_fd[1:] / dt
        M[1:] -= np.einsum("tij,tj->ti", I_w, w_fd[1:]) / dt

    cone = np.maximum(np.maximum(per_step["cone"], robot_cone), 0.0)
    cone[np.isnan(per_step["cone"]) | np.isnan(robot_cone)] = np.nan
    force_bound = np.maximum(np.maximum(per_step["force_bound"], robot_bound), 0.0)
    force_bound[np.isnan(per_step["force_bound"]) | np.isnan(robot_bound)] = np.nan
    bal_f = np.abs(F).max(axis=1)
    bal_m = np.abs(M).max(axis=1)
    diss = np.maximum(per_step["diss"], 0.0)
    diss[np.isnan(per_step["diss"])] = np.nan
    for name, arr in (("balance_force", bal_f), ("balance_torque", bal_m), ("friction_cone", cone),
                      ("complementarity", per_step["comp"]), ("dissipation", diss),
                      ("force_bound", force_bound)):
        where[name] = f"step {_argworst(arr)}"
    t_gap = _argworst(gap)
    where["widest_loaded_gap"] = f"step {t_gap}, force {gap_force[t_gap]:.3g} N"

    # The result's twists against the poses, and the bounds.
    twists = np.asarray(result.twists, dtype=np.float64).reshape(T, 6)
    dv = np.abs(twists[:, :3] - v_fd).max(axis=1)
    dw = np.abs(twists[:, 3:] - w_fd).max(axis=1)
    where["twist_linear"], where["twist_angular"] = f"step {_argworst(dv)}", f"step {_argworst(dw)}"
    vlo, vhi = problem.bounds.velocity
    v_excess = np.maximum(0.0, np.maximum(vlo - v_fd, v_fd - vhi)).max(axis=1)
    w_excess = np.maximum(0.0, np.abs(w_fd) - problem.bounds.angular_velocity).max(axis=1)
    plo, phi_ = problem.bounds.position
    x_excess = np.maximum(0.0, np.maximum(plo - x, x - phi_)).max(axis=1)
    for arr in (v_excess, w_excess, x_excess):
        arr[np.isnan(v_fd).any(axis=1) | np.isnan(w_fd).any(axis=1) | np.isnan(x).any(axis=1)] = np.nan
    where["velocity_bound"] = f"step {_argworst(v_excess)}"
    where["angular_velocity_bound"] = f"step {_argworst(w_excess)}"
    where["position_bound"] = f"step {_argworst(x_excess)}"

    mesh_result = None
    if mesh is not None and environment_parts:
        mesh_result = mesh_check(mesh, pose_array, environment_parts)
    gap_exact, gap_exact_force = None, 0.0
    if environment_parts:
        gap_exact = -math.inf
        for t, pts, fmag in loaded_points:  # a few loaded points per step
            phi_exact = exact_distance(pts, environment_parts)
            j = _argworst(phi_exact)
            if not phi_exact[j] <= gap_exact:  # NaN-safe: a NaN replaces the worst
                gap_exact, gap_exact_force = float(phi_exact[j]), float(fmag[j])
                where["widest_loaded_gap_exact"] = f"step {t}, force {fmag[j]:.3g} N"

    return PhysicsCheck(
        penetration=_worst(depth),
        balance_force=_worst(bal_f),
        balance_torque=_worst(bal_m),
        friction_cone=_worst(cone),
        complementarity=_worst(per_step["comp"]),
        widest_loaded_gap=_worst(gap) if np.isnan(gap).any() or np.isfinite(gap).any() else -math.inf,
        widest_loaded_gap_force=float(gap_force[t_gap]),
        dissipation=_worst(diss),
        twist_linear=_worst(dv),
        twist_angular=_worst(dw),
        velocity_bound=_worst(v_excess),
        angular_velocity_bound=_worst(w_excess),
        force_bound=_worst(force_bound),
        position_bound=_worst(x_excess),
        start_error=_pose_error(problem.start, R[0], x[0]),
        goal_error=_pose_error(problem.goal, R[-1], x[-1]),
        reported_points=_worst([_worst(per_step["reported"]), robot_reported]),
        tolerances=tol,
        mesh=mesh_result,
        widest_loaded_gap_exact=gap_exact,
        widest_loaded_gap_exact_force=gap_exact_force,
        where=where,
    )


def check_task(task, result, options=None, *, mesh: bool = True, **kwargs) -> PhysicsCheck:
    """:func:`check` for a loaded :class:`~stocs_pin.tasks.Task` (its problem, cloud and,
    with ``mesh`` and an object mesh, the Coal mesh-level check against its parts)."""
    use_mesh = mesh and task.mesh is not None and bool(task.environment_parts)
    return check(task.problem, result, task.points, options,
                 mesh=task.mesh if use_mesh else None,
                 environment_parts=task.environment_parts if use_mesh else None, **kwargs)


def with_tolerances(physics: PhysicsCheck, **overrides) -> PhysicsCheck:
    """The same check compared with some tolerances replaced."""
    return replace(physics, tolerances=replace(physics.tolerances, **overrides))
