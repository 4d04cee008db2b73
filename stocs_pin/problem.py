"""Problem description: what is to be planned, independent of how it is solved.

A :class:`TrajectoryProblem` gathers the object's inertial data, the environment's signed
distance, the robot's sticking contact patch, the start and goal poses with their
relaxations, the time grid and the bounds. It never reads solver options.

Frames and units: world frame ``o`` with gravity along -z, object frame ``b``; SI units
(m, kg, s, N). Poses are ``pin.SE3`` placements ``oMb`` of the object frame in the world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from .geometry.sdf import SignedDistanceField

GRAVITY = np.array([0.0, 0.0, -9.81])


def _vector(value, size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name} must have shape ({size},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _points(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


@dataclass(frozen=True)
class RigidObject:
    """Inertial data of the manipulated object.

    Attributes:
        mass: kg, > 0.
        com: centre of mass in the object frame, m, shape (3,).
        inertia: rotational inertia about the centre of mass, object-frame axes, kg m^2,
            symmetric positive definite (3, 3).
        size: a characteristic length in m (e.g. the bounding-box diagonal); used only to
            scale constraints and steps, never in the physics.
    """

    mass: float
    com: np.ndarray
    inertia: np.ndarray
    size: float = 0.1

    def __post_init__(self):
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"mass must be a positive number of kg, got {self.mass}")
        object.__setattr__(self, "com", _vector(self.com, 3, "com"))
        inertia = np.asarray(self.inertia, dtype=np.float64)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ValueError(f"inertia must be a finite (3, 3) matrix, got shape {inertia.shape}")
        if not np.allclose(inertia, inertia.T, atol=1e-12 * max(1.0, np.abs(inertia).max())):
            raise ValueError("inertia must be symmetric")
        if np.linalg.eigvalsh(inertia).min() <= 0:
            raise ValueError(
                f"inertia must be positive definite, eigenvalues {np.linalg.eigvalsh(inertia)}"
            )
        object.__setattr__(self, "inertia", inertia)
        if not (np.isfinite(self.size) and self.size > 0):
            raise ValueError(f"size must be a positive length in m, got {self.size}")


@dataclass(frozen=True)
class RobotContact:
    """Sticking patch contact of the robot on the object.

    Attributes:
        points: contact points ``c_j`` in the object frame, m, shape (n_r, 3), n_r >= 1.
        normals: inward unit normals ``n_j`` in the object frame (direction the robot
            pushes), shape (n_r, 3); normalised on construction.
        friction: Coulomb coefficient ``mu_mnp`` >= 0 of the robot's friction pyramid.
    """

    points: np.ndarray
    normals: np.ndarray
    friction: float = 1.0

    def __post_init__(self):
        points = _points(self.points, "robot contact points")
        normals = _points(self.normals, "robot contact normals")
        if points.shape != normals.shape:
            raise ValueError(
                f"robot contact points {points.shape} and normals {normals.shape} differ in shape"
            )
        if points.shape[0] == 0:
            raise ValueError("robot contact needs at least one point")
        norms = np.linalg.norm(normals, axis=1)
        if np.any(norms < 1e-9):
            raise ValueError("robot contact normals must be non-zero")
        if not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"robot friction must be >= 0, got {self.friction}")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "normals", normals / norms[:, None])

    @property
    def n_points(self) -> int:
        return self.points.shape[0]


@dataclass(frozen=True)
class Bounds:
    """Box bounds on the trajectory.

    Attributes:
        position: (2, 3) lower and upper world position of the object frame origin, m.
        velocity: (2, 3) lower and upper linear velocity, m/s.
        angular_velocity: bound on each component of the world angular velocity, rad/s.
        force: (lower, upper) bound on every force component (normal and pyramid edge), N.
    """

    position: np.ndarray = field(default_factory=lambda: np.array([[-np.inf] * 3, [np.inf] * 3]))
    velocity: np.ndarray = field(default_factory=lambda: np.array([[-1.0] * 3, [1.0] * 3]))
    angular_velocity: float = np.pi
    force: tuple[float, float] = (0.0, 10.0)

    def __post_init__(self):
        for name in ("position", "velocity"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (2, 3) or np.any(np.isnan(arr)) or np.any(arr[0] > arr[1]):
                raise ValueError(f"bounds.{name} must be a (2, 3) array with lower <= upper")
            object.__setattr__(self, name, arr)
        if not self.angular_velocity > 0:
            raise ValueError(f"bounds.angular_velocity must be > 0, got {self.angular_velocity}")
        lo, hi = (float(v) for v in self.force)
        if not (0.0 <= lo < hi):
            raise ValueError(f"bounds.force must satisfy 0 <= lower < upper, got {self.force}")
        object.__setattr__(self, "force", (lo, hi))


@dataclass(frozen=True)
class TrajectoryProblem:
    """Everything the inner MPCC needs, for any index set.

    Attributes:
        environment: signed distance of the environment (world frame).
        body: inertial data of the object.
        robot: the robot's sticking contact, or None for an unactuated object.
        start, goal: ``oMb`` placements at the first and last time step.
        start_tolerance, goal_tolerance: relaxation, applied as an infinity-norm bound both
            on the position error (m) and on the rotation error ``log3(R_ref^T R)`` (rad).
        n_steps: number of poses T (the paper's N = 11 gives ten intervals).
        dt: time step, s.
        friction: environment Coulomb coefficient ``mu_env`` >= 0.
        friction_edges: number k of friction pyramid edges (even, >= 4).
        sliding: enforce maximal dissipation (sliding friction complementarity).
        quasi_dynamic: include the ``m v / dt`` and ``I w / dt`` terms in the balance
            (False: quasi-static balance at every step).
        bounds: box bounds.
        gravity: world gravity vector, m/s^2.
        robot_force_limit: None, or per-step upper bounds (shape (T,), N) on every robot force
            component (normal and pyramid edge) at step t, tightening ``bounds.force``'s upper
            bound; each >= ``bounds.force[0]``. Set by the arm layer (``robot.py``) from the
            arm's torque margin.
    """

    environment: SignedDistanceField
    body: RigidObject
    robot: RobotContact | None
    start: pin.SE3
    goal: pin.SE3
    start_tolerance: float = 1e-3
    goal_tolerance: float = 1e-3
    n_steps: int = 11
    dt: float = 0.1
    friction: float = 1.0
    friction_edges: int = 6
    sliding: bool = True
    quasi_dynamic: bool = True
    bounds: Bounds = field(default_factory=Bounds)
    gravity: np.ndarray = field(default_factory=lambda: GRAVITY.copy())
    robot_force_limit: np.ndarray | None = None

    def __post_init__(self):
        if not isinstance(self.environment, SignedDistanceField):
            raise TypeError("environment must be a SignedDistanceField")
        for name in ("start", "goal"):
            if not isinstance(getattr(self, name), pin.SE3):
                raise TypeError(f"{name} must be a pin.SE3")
        for name in ("start_tolerance", "goal_tolerance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value}")
        if int(self.n_steps) != self.n_steps or self.n_steps < 2:
            raise ValueError(f"n_steps must be an integer >= 2, got {self.n_steps}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be > 0 s, got {self.dt}")
        if not (np.isfinite(self.friction) and self.friction >= 0):
            raise ValueError(f"friction must be >= 0, got {self.friction}")
        if self.friction_edges < 4 or self.friction_edges % 2:
            raise ValueError(f"friction_edges must be an even number >= 4, got {self.friction_edges}")
        object.__setattr__(self, "gravity", _vector(self.gravity, 3, "gravity"))
        if self.robot_force_limit is not None:
            limit = np.asarray(self.robot_force_limit, dtype=np.float64)
            if limit.ndim == 0:
                limit = np.full(int(self.n_steps), float(limit))
            if limit.shape != (int(self.n_steps),):
                raise ValueError(f"robot_force_limit must have shape (n_steps,) = ({self.n_steps},), "
                                 f"got {limit.shape}")
            if np.any(np.isnan(limit)) or np.any(limit < self.bounds.force[0]) or np.any(limit <= 0):
                raise ValueError(f"robot_force_limit must be > 0 and >= bounds.force lower "
                                 f"{self.bounds.force[0]} N at every step, got {limit.tolist()}")
            limit.setflags(write=False)
            object.__setattr__(self, "robot_force_limit", limit)
        lo, hi = self.bounds.position
        for name in ("start", "goal"):
            p = getattr(self, name).translation
            if np.any(p < lo) or np.any(p > hi):
                raise ValueError(f"{name} position {p.tolist()} lies outside bounds.position")

    @property
    def n_robot(self) -> int:
        return 0 if self.robot is None else self.robot.n_points

    @property
    def weight(self) -> float:
        """Magnitude of the object's weight, N."""
        return self.body.mass * float(np.linalg.norm(self.gravity))
