"""From an object plan to an arm: Pinocchio robots, IK along the plan, torques, Coal collisions.

STOCS plans the object's poses ``oMb_t`` and the forces of the robot's sticking contact
patch. This module answers the next question: can a real arm do it? It reads a
:class:`~stocs_pin.stocs.StocsResult` and its :class:`~stocs_pin.tasks.Task` (the solver
core never imports it) and maps the plan onto a Pinocchio model.

Frames and symbols
------------------
=================  ========================================================================
``o``              world frame (gravity -z), the frame of the task and of the result
``base`` (``oMbase``)  the robot's base placement in the world (``pin.SE3``); the Pinocchio
                   model's universe frame is the base frame, so ``baseMtool = FK(q)``
``b``              object frame; ``oMb_t`` the planned object pose at step t
``patch``          contact patch frame in the object frame, ``bMpatch``: origin at the
                   centroid of the task's robot contact points, z axis (the approach axis)
                   along their mean inward normal, x axis along the projection of
                   ``patch_x`` (default: the object axis least aligned with the normal, ties
                   broken z, y, x)
``tool``           the robot's tool frame (Panda: ``panda_hand_tcp``, UR5: ``tool0``);
                   ``patchMtool`` the user's tool offset (default identity: the tool frame
                   coincides with the patch frame, its z axis along the inward normal)
target             ``oMtool_t = oMb_t * bMpatch * patchMtool``, in the base frame
                   ``baseMtool_t = oMbase^-1 * oMtool_t``
``W_t``            the wrench the robot applies to the object, ``[f, tau]`` at the tool
                   frame origin, **world-aligned axes** (``pin.LOCAL_WORLD_ALIGNED``; in the
                   base-frame computations the base's axes, rotated consistently)
``J_t``            ``pin.getFrameJacobian(model, data, tool, pin.LOCAL_WORLD_ALIGNED)``, 6 x nv
``tau_t``          quasi-static joint torques ``g(q_t) + J_t^T W_t`` (the arm holds the patch
                   while the object pushes back with ``-W_t``; ``pin.rnea(q, 0, 0, fext)``
                   with ``fext = -W_t`` on the tool's joint gives the same, since rnea
                   subtracts ``J^T fext``)
=================  ========================================================================

Point-contact mode (``MappingOptions.point_contact``): the rotation about the approach axis
is free (a 5-D target: position and approach direction), as for a fingertip.

IK
--
Per step, Gauss-Newton on the SE(3) error ``e = log6(toolMtarget)`` (LOCAL frame) with the
Jacobian ``-Jlog6(targetMtool) J_LOCAL`` and steps ``pin.integrate``-d from the previous
step's solution (the first step from ``q0``, then a seeded multi-start). Two step rules
are available (:class:`IKMethod`): damped least squares with clamping to the joint limits
(default) and a small box-constrained QP on proxsuite. ``tools/bench_robot.py`` measured
both on 200 random Panda FK targets: from a perturbed configuration (as along a trajectory)
DLS reached 199/200 in a median 0.2 ms, the QP 200/200 in about 4 ms; from the reference
configuration with restarts both reached 200/200 (0.38 ms vs 14 ms). Mapping an 11-step
plan takes 7 ms with DLS and 34-55 ms with the QP, with the same executable plans. The QP's
set-up per iteration costs more than its exact limit handling gains on the Panda, so DLS is
the default; the QP is kept for arms whose limits are active along the path. A step is
*reached* when the position error is below ``IKOptions.position_tolerance`` (default
1e-4 m) and the rotation error (``|log3(R_tool^T R_target)|``, or the angle between the
approach axes in point-contact mode) below ``IKOptions.rotation_tolerance`` (1e-3 rad).
An unreached step is reported with its residual, never clipped and called done. A step
is *ok* (:attr:`StepReport.ok`) when reached, no joint within ``limit_tolerance`` (1e-6
rad) of a position limit (a clamped joint is reported, not trusted), every joint velocity
within ``model.velocityLimit``, every torque within ``model.effortLimit`` and no pair in
collision; :attr:`ArmPlan.ok` when every step is.

Collisions (Coal through ``pin.GeometryModel``)
-----------------------------------------------
The arm's collision geometry (example-robot-data's ``collision_model`` or
``pin.buildGeomFromUrdf``) is checked at every step against the environment (half-spaces
as ``coal.Halfspace``, boxes, spheres and capsules as Coal primitives, meshes as
``coal.BVHModelOBBRSS``) and against the object mesh (a BVH at ``oMb_t``), except the
geometry of the links at the contact patch (Panda: hand and fingers, generally the tool's
parent joint) against the object, and the base link (geometry on the universe joint,
mounted on its support) against the environment; plus the model's own self-collision
pairs. A base whose link penetrates the environment deeper than
``MappingOptions.base_tolerance`` is bad input.

Objects the visualiser reads
----------------------------
``Arm.model`` (``pin.Model``, base frame = universe), ``Arm.visual_model`` and
``Arm.collision_model`` (``pin.GeometryModel``); :meth:`Arm.placed_models` returns the
three with the base placement baked in (draw them with ``q`` directly in the world).
``ArmPlan.q`` (T, nq), ``ArmPlan.tau`` (T, nv), ``ArmPlan.base`` (``pin.SE3``),
``ArmPlan.ok``, ``ArmPlan.steps`` (list of :class:`StepReport`).

Files: ``ArmPlan.save(path)`` writes ``path.npz`` (arrays) and ``path.json`` (summary,
per-step report) atomically, no pickle; the base is stored as ``[x, y, z, qx, qy, qz, qw]``
(Pinocchio quaternion order).

Public API: :class:`Arm`, :class:`ArmError`, :class:`IKMethod`, :class:`IKOptions`,
:class:`MappingOptions`, :class:`BaseSearchOptions`, :class:`StepReport`,
:class:`ArmPlan`, :func:`patch_frame`, :func:`tool_targets`, :func:`solve_ik`,
:func:`patch_wrench`, :func:`static_torques`, :class:`CollisionScene`,
:func:`map_to_robot`, :func:`search_base`, :func:`robot_force_limit`,
:func:`replan_for_robot`, :func:`base_from_xyz_yaw`.
"""

from __future__ import annotations

import difflib
import enum
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin

from .fileio import load_pair, save_pair

__all__ = [
    "ARM_PLAN_FORMAT",
    "Arm",
    "ArmError",
    "ArmPlan",
    "BaseSearchOptions",
    "CollisionScene",
    "IKMethod",
    "IKOptions",
    "MappingOptions",
    "ReplanResult",
    "StepReport",
    "base_from_xyz_yaw",
    "ik_error",
    "map_to_robot",
    "patch_frame",
    "patch_wrench",
    "plan_mismatch",
    "replan_for_robot",
    "robot_force_limit",
    "search_base",
    "solve_ik",
    "static_torques",
    "tool_targets",
]

ARM_PLAN_FORMAT = "stocs_pin.arm_plan/1"


class ArmError(ValueError):
    """Bad robot input: unknown robot or frame, a URDF that does not load, a base inside the
    environment, or a result and a task that do not belong together."""


# =========================================================================== robots
@dataclass(frozen=True)
class _RobotDefaults:
    tool_frame: str
    locked_joints: tuple[tuple[str, float], ...] = ()


#: Tool frames and locked joints of the robots we know. The Panda's fingers are locked
#: closed (0 m): the closed fingertips form the pusher around ``panda_hand_tcp``.
ROBOT_DEFAULTS = {
    "panda": _RobotDefaults(
        "panda_hand_tcp", (("panda_finger_joint1", 0.0), ("panda_finger_joint2", 0.0))
    ),
    "ur3": _RobotDefaults("tool0"),
    "ur5": _RobotDefaults("tool0"),
    "ur10": _RobotDefaults("tool0"),
}


def _close(name: str, names, n: int = 5) -> str:
    hint = difflib.get_close_matches(name, list(names), n=n, cutoff=0.3)
    return ", ".join(hint) if hint else ", ".join(list(names)[:n])


class Arm:
    """A Pinocchio robot arm with a tool frame and a tool offset.

    Attributes:
        name: robot name (example-robot-data name or the URDF's stem).
        model: ``pin.Model``; its universe frame is the robot's base frame.
        collision_model, visual_model: ``pin.GeometryModel`` of the same robot.
        tool_frame: name of the tool frame; ``tool_frame_id`` its index in ``model.frames``.
        tool_offset: ``patchMtool``, the tool frame's placement in the contact patch frame.
        patch_geometry: indices (collision model) of the geometry at the contact patch, never
            checked against the object: the geometry on the frames named by ``patch_frames``,
            by default the tool's body (the nearest BODY frame above the tool frame) and the
            frames after it on the same joint (Panda: ``panda_hand`` and both fingers, not
            ``panda_link7``).
        base_geometry: indices of the geometry on the universe joint (the base link),
            checked only for the base placement (``MappingOptions.base_tolerance``).
        q_reference: the starting configuration of the IK (erd's ``q0`` or the neutral).
    """

    def __init__(
        self,
        name: str,
        model: pin.Model,
        collision_model: pin.GeometryModel,
        visual_model: pin.GeometryModel,
        tool_frame: str,
        tool_offset: pin.SE3 | None = None,
        q_reference: np.ndarray | None = None,
        patch_frames: tuple[str, ...] | None = None,
    ):
        self.name = name
        self.model = model
        self.collision_model = collision_model
        self.visual_model = visual_model
        frames = [f.name for f in model.frames]
        if not model.existFrame(tool_frame):
            raise ArmError(
                f"robot {name!r} has no frame {tool_frame!r}; closest frame names: "
                f"{_close(tool_frame, frames)}"
            )
        self.tool_frame = tool_frame
        self.tool_frame_id = model.getFrameId(tool_frame)
        if tool_offset is not None and not isinstance(tool_offset, pin.SE3):
            raise ArmError(f"tool_offset must be a pin.SE3, got {type(tool_offset).__name__}")
        self.tool_offset = pin.SE3.Identity() if tool_offset is None else pin.SE3(tool_offset)
        self.data = model.createData()
        geoms = collision_model.geometryObjects
        if patch_frames is None:
            tool_joint = model.frames[self.tool_frame_id].parentJoint
            body, seen = self.tool_frame_id, set()
            while model.frames[body].type != pin.FrameType.BODY or body == self.tool_frame_id:
                seen.add(body)
                body = model.frames[body].parentFrame
                if body in seen or body == 0:
                    body = self.tool_frame_id
                    break
            patch_ids = {
                i for i, f in enumerate(model.frames) if i >= body and f.parentJoint == tool_joint
            }
        else:
            for fname in patch_frames:
                if not model.existFrame(fname):
                    raise ArmError(
                        f"robot {name!r} has no frame {fname!r} (patch_frames); closest "
                        f"frame names: {_close(fname, frames)}"
                    )
            patch_ids = {model.getFrameId(f) for f in patch_frames}
        self.patch_frames = tuple(model.frames[i].name for i in sorted(patch_ids))
        self.patch_geometry = tuple(i for i, g in enumerate(geoms) if g.parentFrame in patch_ids)
        self.base_geometry = tuple(i for i, g in enumerate(geoms) if g.parentJoint == 0)
        q_ref = pin.neutral(model) if q_reference is None else np.asarray(q_reference, float)
        self.q_reference = np.clip(q_ref, model.lowerPositionLimit, model.upperPositionLimit)
        # Tangent indices of the one-dof joints (nq = nv = 1) with their q index: the
        # joints whose position limits are enforced as bounds.
        iq, iv = [], []
        for j in range(1, model.njoints):
            if model.nqs[j] == 1 and model.nvs[j] == 1:
                iq.append(model.idx_qs[j])
                iv.append(model.idx_vs[j])
        self._limit_q = np.array(iq, dtype=int)
        self._limit_v = np.array(iv, dtype=int)
        self._joint_of_v = np.zeros(model.nv, dtype=int)
        for j in range(1, model.njoints):
            self._joint_of_v[model.idx_vs[j] : model.idx_vs[j] + model.nvs[j]] = j
        self._reach = None

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        robot: str = "panda",
        *,
        tool_frame: str | None = None,
        tool_offset: pin.SE3 | None = None,
        package_dirs=(),
        locked_joints=None,
        patch_frames: tuple[str, ...] | None = None,
    ) -> Arm:
        """Load an example-robot-data robot by name, or a URDF file with its package dirs.

        Parameters:
            robot: an example-robot-data name (``panda``, ``ur5``, ...) or a ``.urdf`` path.
            tool_frame: the tool frame (default per robot, see ``ROBOT_DEFAULTS``; required
                for robots without a default).
            tool_offset: ``patchMtool`` (default identity).
            package_dirs: folders searched for ``package://`` meshes of a URDF.
            locked_joints: ``{joint name: value}`` removed from the model
                (``pin.buildReducedModel``); default per robot (Panda: both fingers at 0).
            patch_frames: frames whose geometry touches the object at the patch (default:
                the rule of :attr:`patch_geometry`).
        """
        path = Path(str(robot)).expanduser()
        defaults = ROBOT_DEFAULTS.get(str(robot).lower())
        if path.suffix.lower() == ".urdf":
            if not path.is_file():
                raise ArmError(f"URDF file {str(path)!r} does not exist")
            dirs = [str(Path(d).expanduser()) for d in package_dirs] or [str(path.parent)]
            try:
                model = pin.buildModelFromUrdf(str(path))
                collision = pin.buildGeomFromUrdf(
                    model, str(path), pin.GeometryType.COLLISION, package_dirs=dirs
                )
                visual = pin.buildGeomFromUrdf(
                    model, str(path), pin.GeometryType.VISUAL, package_dirs=dirs
                )
            except (ValueError, RuntimeError, OSError) as exc:
                raise ArmError(
                    f"URDF {str(path)!r} does not load ({exc}); package dirs {dirs}"
                ) from None
            name, q_ref = path.stem, None
        else:
            import example_robot_data as erd

            names = list(erd.robots_loader.ROBOTS)
            if robot not in names:
                raise ArmError(
                    f"unknown robot {robot!r}: not an example-robot-data name nor a "
                    f".urdf path; closest names: {_close(robot, names)}"
                )
            wrapper = erd.load(robot)
            model, collision, visual = wrapper.model, wrapper.collision_model, wrapper.visual_model
            name, q_ref = robot, np.array(wrapper.q0)
        if tool_frame is None:
            if defaults is None:
                raise ArmError(
                    f"robot {name!r} has no default tool frame; pass tool_frame "
                    f"(frames: {_close('tool', [f.name for f in model.frames], 8)})"
                )
            tool_frame = defaults.tool_frame
        if locked_joints is None:
            locked_joints = dict(defaults.locked_joints) if defaults else {}
        if locked_joints:
            ids, q_lock = [], pin.neutral(model) if q_ref is None else q_ref.copy()
            for jname, value in dict(locked_joints).items():
                if not model.existJointName(jname):
                    raise ArmError(
                        f"robot {name!r} has no joint {jname!r} to lock; closest: "
                        f"{_close(jname, list(model.names))}"
                    )
                jid = model.getJointId(jname)
                ids.append(jid)
                q_lock[model.idx_qs[jid]] = value
            keep_q = np.ones(model.nq, dtype=bool)
            for jid in ids:
                keep_q[model.idx_qs[jid] : model.idx_qs[jid] + model.nqs[jid]] = False
            model, (collision, visual) = pin.buildReducedModel(
                model, [collision, visual], ids, q_lock
            )
            q_ref = None if q_ref is None else q_ref[keep_q]
        return cls(name, model, collision, visual, tool_frame, tool_offset, q_ref, patch_frames)

    # ------------------------------------------------------------------ kinematics
    def tool_placement(self, q: np.ndarray) -> pin.SE3:
        """``baseMtool(q)`` (forward kinematics, base frame)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.SE3(self.data.oMf[self.tool_frame_id])

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.model.lowerPositionLimit, self.model.upperPositionLimit)

    def random_configuration(self, rng: np.random.Generator) -> np.ndarray:
        """A configuration uniform inside the (finite) joint limits."""
        lo, hi = self.model.lowerPositionLimit, self.model.upperPositionLimit
        q = pin.neutral(self.model).copy()
        q[self._limit_q] = rng.uniform(lo[self._limit_q], hi[self._limit_q])
        return q

    def joints_at_limit(self, q: np.ndarray, tolerance: float = 1e-6) -> tuple[str, ...]:
        lo, hi = self.model.lowerPositionLimit, self.model.upperPositionLimit
        iq = self._limit_q
        at = (q[iq] <= lo[iq] + tolerance) | (q[iq] >= hi[iq] - tolerance)
        return tuple(self.model.names[int(self._joint_of_v[v])] for v in self._limit_v[at])

    @property
    def reach(self) -> float:
        """Largest distance of the tool origin from the base origin over 4,000 random
        configurations (seeded), m: the base search's pre-filter."""
        if self._reach is None:
            rng = np.random.default_rng(0)
            best = 0.0
            for _ in range(4000):
                q = self.random_configuration(rng)
                best = max(best, float(np.linalg.norm(self.tool_placement(q).translation)))
            self._reach = best * 1.02
        return self._reach

    # ------------------------------------------------------------------ viewers
    def placed_models(
        self, base: pin.SE3
    ) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
        """Copies of (model, visual_model, collision_model) with ``base`` baked in: their
        universe frame is the world, so ``q`` can be drawn directly."""
        model = pin.Model(self.model)
        for j in range(1, model.njoints):
            if model.parents[j] == 0:
                model.jointPlacements[j] = base * model.jointPlacements[j]
        for frame in model.frames:
            if frame.parentJoint == 0:
                frame.placement = base * frame.placement
        out = [model]
        for geom_model in (self.visual_model, self.collision_model):
            g = geom_model.copy()
            for obj in g.geometryObjects:
                if obj.parentJoint == 0:
                    obj.placement = base * obj.placement
            out.append(g)
        return out[0], out[1], out[2]

    def __repr__(self) -> str:
        return f"Arm({self.name!r}, nq={self.model.nq}, tool={self.tool_frame!r})"


def base_from_xyz_yaw(x: float, y: float, z: float, yaw: float) -> pin.SE3:
    """The base placement at ``(x, y, z)`` (m) turned by ``yaw`` (rad) about world z."""
    return pin.SE3(pin.utils.rotate("z", float(yaw)), np.array([x, y, z], dtype=float))


# =========================================================================== options
class IKMethod(enum.Enum):
    """Step rule of the IK (``J`` the error Jacobian, ``e`` the error, ``lambda`` damping).

    DLS: ``dq = -J^T (J J^T + lambda I)^-1 e``; joints at a limit whose step points out are
        frozen (their columns removed, the step recomputed) and ``q`` is clamped.
    QP: ``min 1/2 |J dq + e|^2 + lambda/2 |dq|^2`` s.t. ``q_lo - q <= dq <= q_hi - q`` on
        proxsuite (dense, box constraints).
    """

    DLS = "dls"
    QP = "qp"


@dataclass(frozen=True)
class IKOptions:
    """Settings of the IK.

    Attributes:
        method: step rule (:class:`IKMethod`), default DLS (measured faster, same reach).
        damping: ``lambda`` of the step, > 0 (default 1e-8: a near-exact Gauss-Newton
            step; larger values trade speed for robustness near singularities).
        max_iterations: Gauss-Newton iterations per attempt, >= 1 (default 100).
        max_step: largest joint step per iteration, rad (default 0.5): keeps the linear
            model honest far from the target.
        convergence: stop when ``|e|`` falls below this (default 1e-10).
        position_tolerance: a step is *reached* below this position error, m (1e-4).
        rotation_tolerance: ... and below this rotation error, rad (1e-3).
        restarts: random restarts (seeded) after a failed warm start, >= 0 (default 12).
        seed: seed of the restarts.
    """

    method: IKMethod = IKMethod.DLS
    damping: float = 1e-8
    max_iterations: int = 100
    max_step: float = 0.5
    convergence: float = 1e-10
    position_tolerance: float = 1e-4
    rotation_tolerance: float = 1e-3
    restarts: int = 12
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.method, IKMethod):
            object.__setattr__(self, "method", IKMethod(self.method))
        for name in (
            "damping",
            "max_step",
            "convergence",
            "position_tolerance",
            "rotation_tolerance",
        ):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"IKOptions.{name} must be > 0, got {value!r}")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(
                f"IKOptions.max_iterations must be an integer >= 1, got {self.max_iterations!r}"
            )
        if int(self.restarts) != self.restarts or self.restarts < 0:
            raise ValueError(f"IKOptions.restarts must be an integer >= 0, got {self.restarts!r}")


@dataclass(frozen=True)
class MappingOptions:
    """Settings of :func:`map_to_robot`.

    Attributes:
        ik: IK settings.
        point_contact: rotation about the approach axis free (5-D targets); None: the
            task's ``[arm] point_contact``, else False.
        patch_x: object-frame direction of the patch frame's x axis (projected
            perpendicular to the approach axis); None: the task's ``[arm] patch_x``, else
            the default rule of :func:`patch_frame`.
        tool_offset: ``patchMtool``; None: the task's ``[arm]`` tool offset if it gives one,
            else ``Arm.tool_offset``.
        q0: IK start of the first step (default ``Arm.q_reference``).
        dynamic: also compute ``pin.rnea`` torques with finite-difference velocities and
            accelerations (reported, and checked against the effort limits too).
        collision_margin: a pair closer than this is a collision, m (default 0).
        base_tolerance: the base link may sink this deep into its support, m (default 5 mm,
            a mesh standing on the table); deeper is bad input.
        limit_tolerance: a joint within this of a limit is reported *at the limit*, rad.
        check_collisions: run the Coal checks (default True; False also skips the base
            placement check).
    """

    ik: IKOptions = field(default_factory=IKOptions)
    point_contact: bool | None = None
    patch_x: tuple[float, float, float] | None = None
    tool_offset: pin.SE3 | None = None
    q0: tuple[float, ...] | None = None
    dynamic: bool = False
    collision_margin: float = 0.0
    base_tolerance: float = 5e-3
    limit_tolerance: float = 1e-6
    check_collisions: bool = True

    def __post_init__(self):
        if not isinstance(self.ik, IKOptions):
            raise TypeError("MappingOptions.ik must be an IKOptions")
        if self.patch_x is not None:
            v = np.asarray(self.patch_x, dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
                raise ValueError(
                    f"MappingOptions.patch_x must be a non-zero 3-vector, got {self.patch_x!r}"
                )
            object.__setattr__(self, "patch_x", tuple(float(x) for x in v))
        if self.tool_offset is not None and not isinstance(self.tool_offset, pin.SE3):
            raise TypeError(
                f"MappingOptions.tool_offset must be a pin.SE3, got {type(self.tool_offset).__name__}"
            )
        if self.q0 is not None:
            object.__setattr__(self, "q0", tuple(float(x) for x in np.ravel(self.q0)))
        for name in ("collision_margin", "base_tolerance", "limit_tolerance"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"MappingOptions.{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class BaseSearchOptions:
    """The base-placement search: a polar grid on the floor around the task.

    Candidates stand at height ``height`` on rings of the given ``radii`` around the
    centroid of the tool targets' (x, y), at ``n_angles`` equally spaced bearings; at each,
    the base faces the centroid turned by each of ``yaw_offsets`` (rad). Candidates whose
    farthest target lies beyond the arm's reach, or whose base link penetrates the
    environment or the object's swept path, are dropped; the rest are mapped in order of
    their farthest target (nearest first), at most ``max_candidates`` of them, stopping
    after ``enough_feasible`` feasible ones. The feasible placement with the largest margin
    (:attr:`ArmPlan.margin`) wins.

    Attributes:
        radii: ring radii, m (default 0.35 .. 0.75 m in 0.1 m steps).
        n_angles: bearings per ring (default 12).
        yaw_offsets: yaw offsets from facing the centroid, rad (default 0, +-30 deg).
        height: base height, m (default 0: the table top the task stands on).
        max_candidates: at most this many mappings (default 180: the whole default grid).
        enough_feasible: stop after this many feasible placements (default 8).
    """

    radii: tuple[float, ...] = (0.35, 0.45, 0.55, 0.65, 0.75)
    n_angles: int = 12
    yaw_offsets: tuple[float, ...] = (0.0, math.radians(30.0), -math.radians(30.0))
    height: float = 0.0
    max_candidates: int = 180
    enough_feasible: int = 8

    def __post_init__(self):
        radii = tuple(float(r) for r in self.radii)
        if not radii or not all(np.isfinite(r) and r > 0 for r in radii):
            raise ValueError(
                f"BaseSearchOptions.radii must be positive lengths, got {self.radii!r}"
            )
        object.__setattr__(self, "radii", radii)
        yaws = tuple(float(y) for y in self.yaw_offsets)
        if not yaws or not all(np.isfinite(y) for y in yaws):
            raise ValueError(
                f"BaseSearchOptions.yaw_offsets must be finite angles, got {self.yaw_offsets!r}"
            )
        object.__setattr__(self, "yaw_offsets", yaws)
        for name in ("n_angles", "max_candidates", "enough_feasible"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"BaseSearchOptions.{name} must be an integer >= 1, got {value!r}")
        if not np.isfinite(self.height):
            raise ValueError(f"BaseSearchOptions.height must be finite, got {self.height!r}")


# =========================================================================== targets
def patch_frame(points: np.ndarray, normals: np.ndarray, patch_x=None) -> pin.SE3:
    """``bMpatch``: origin at the points' centroid, z along the mean inward normal.

    The x axis is ``patch_x`` projected perpendicular to z (default: the object axis least
    aligned with z, ties broken in the order z, y, x); y = z x x.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    z = normals.mean(axis=0)
    if np.linalg.norm(z) < 1e-9:
        raise ArmError("the robot contact normals cancel out: no approach axis for the patch frame")
    z = z / np.linalg.norm(z)
    if patch_x is None:
        order = [2, 1, 0]  # tie-break z, y, x
        align = np.abs(z)[order]
        x = np.eye(3)[order[int(np.argmin(align))]]
    else:
        x = np.asarray(patch_x, dtype=float)
    x = x - (x @ z) * z
    if np.linalg.norm(x) < 1e-6:
        raise ArmError(
            f"patch_x {np.round(patch_x, 6).tolist()} is parallel to the approach axis "
            f"{np.round(z, 6).tolist()}"
        )
    x = x / np.linalg.norm(x)
    return pin.SE3(np.column_stack([x, np.cross(z, x), z]), points.mean(axis=0))


def tool_targets(poses, bMpatch: pin.SE3, patchMtool: pin.SE3) -> list[pin.SE3]:
    """``oMtool_t = oMb_t * bMpatch * patchMtool`` for each pose ``oMb_t``."""
    bMtool = bMpatch * patchMtool
    return [oMb * bMtool for oMb in poses]


# =========================================================================== IK
@dataclass(frozen=True)
class IKResult:
    """One IK solve: the configuration, errors (m, rad), iterations and whether reached."""

    q: np.ndarray
    reached: bool
    position_error: float
    rotation_error: float
    iterations: int


def _pose_errors(oMtool: pin.SE3, target: pin.SE3, point_contact: bool) -> tuple[float, float]:
    pos = float(np.linalg.norm(oMtool.translation - target.translation))
    if point_contact:
        c = float(np.clip(oMtool.rotation[:, 2] @ target.rotation[:, 2], -1.0, 1.0))
        return pos, math.acos(c)
    return pos, float(np.linalg.norm(pin.log3(oMtool.rotation.T @ target.rotation)))


def _swing_target(oMtool: pin.SE3, target: pin.SE3) -> pin.SE3:
    """The target with the tool's current rotation about the approach axis: the tool's
    rotation turned by the smallest rotation taking its z axis onto the target's."""
    a, b = oMtool.rotation[:, 2], target.rotation[:, 2]
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        R = oMtool.rotation if c > 0 else pin.exp3(np.pi * oMtool.rotation[:, 0]) @ oMtool.rotation
    else:
        R = pin.exp3(axis / s * math.atan2(s, c)) @ oMtool.rotation
    return pin.SE3(R, target.translation)


def ik_error(arm: Arm, q: np.ndarray, target: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """``e(q) = log6(toolMtarget)`` (LOCAL tool frame, ``[v, w]``) and its Jacobian
    ``de/dq = -Jlog6(targetMtool) J_LOCAL(q)`` (6 x nv, w.r.t. ``pin.integrate`` steps)."""
    model, data, fid = arm.model, arm.data, arm.tool_frame_id
    pin.forwardKinematics(model, data, q)
    fMt = pin.updateFramePlacement(model, data, fid).actInv(target)
    J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
    return pin.log6(fMt).vector, -pin.Jlog6(fMt.inverse()) @ J


def solve_ik(
    arm: Arm,
    target: pin.SE3,
    q_init: np.ndarray,
    options: IKOptions = IKOptions(),
    point_contact: bool = False,
) -> IKResult:
    """Gauss-Newton IK of ``arm``'s tool frame onto ``target`` (base frame) from ``q_init``.

    The error is ``e = log6(toolMtarget)`` in the LOCAL tool frame, its Jacobian
    ``-Jlog6(targetMtool) J_LOCAL``; in point-contact mode the target's rotation about the
    approach axis follows the tool's (:func:`_swing_target`) and the row of the rotation
    about the approach axis is dropped (5 rows).
    """
    model, data, fid = arm.model, arm.data, arm.tool_frame_id
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    q = arm.clamp(np.asarray(q_init, dtype=float))
    rows = slice(0, 5) if point_contact else slice(0, 6)
    lam = options.damping
    it = 0
    for it in range(1, options.max_iterations + 1):
        goal = target
        if point_contact:
            pin.forwardKinematics(model, data, q)
            goal = _swing_target(pin.updateFramePlacement(model, data, fid), target)
        err, J = ik_error(arm, q, goal)
        err, J = err[rows], J[rows]
        if np.linalg.norm(err) < options.convergence:
            break
        if options.method is IKMethod.DLS:
            dq = _dls_step(arm, J, err, q, lam)
        else:
            dq = _qp_step(arm, J, err, q, lam)
        norm = np.max(np.abs(dq))
        if norm > options.max_step:
            dq *= options.max_step / norm
        q = np.clip(pin.integrate(model, q, dq), lo, hi)
    pos, rot = _pose_errors(arm.tool_placement(q), target, point_contact)
    reached = pos <= options.position_tolerance and rot <= options.rotation_tolerance
    return IKResult(q, reached, pos, rot, it)


def _dls_step(arm: Arm, J: np.ndarray, err: np.ndarray, q: np.ndarray, lam: float) -> np.ndarray:
    m = J.shape[0]
    dq = -J.T @ np.linalg.solve(J @ J.T + lam * np.eye(m), err)
    lo, hi = arm.model.lowerPositionLimit, arm.model.upperPositionLimit
    iq, iv = arm._limit_q, arm._limit_v
    # Freeze the joints at a limit whose step points out of the box, then re-solve once.
    out = ((q[iq] <= lo[iq] + 1e-12) & (dq[iv] < 0)) | ((q[iq] >= hi[iq] - 1e-12) & (dq[iv] > 0))
    if np.any(out):
        Jf = J.copy()
        Jf[:, iv[out]] = 0.0
        dq = -Jf.T @ np.linalg.solve(Jf @ Jf.T + lam * np.eye(m), err)
    return dq


def _qp_step(arm: Arm, J: np.ndarray, err: np.ndarray, q: np.ndarray, lam: float) -> np.ndarray:
    import proxsuite

    n = arm.model.nv
    H = J.T @ J + lam * np.eye(n)
    g = J.T @ err
    l_box, u_box = np.full(n, -1e20), np.full(n, 1e20)
    iq, iv = arm._limit_q, arm._limit_v
    l_box[iv] = arm.model.lowerPositionLimit[iq] - q[iq]
    u_box[iv] = arm.model.upperPositionLimit[iq] - q[iq]
    qp = proxsuite.proxqp.dense.QP(n, 0, 0, True)
    qp.settings.eps_abs = 1e-12
    qp.init(H, g, None, None, None, None, None, l_box, u_box)
    qp.solve()
    if qp.results.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
        return _dls_step(arm, J, err, q, lam)  # the QP failed: fall back, never stall
    return np.array(qp.results.x)


def _solve_with_restarts(arm, target, q_start, options: IKOptions, point_contact, rng):
    best = solve_ik(arm, target, q_start, options, point_contact)
    restarted = False
    for _ in range(options.restarts if not best.reached else 0):
        trial = solve_ik(arm, target, arm.random_configuration(rng), options, point_contact)
        if (
            trial.reached
            or trial.position_error + trial.rotation_error
            < best.position_error + best.rotation_error
        ):
            best, restarted = trial, True
        if best.reached:
            break
    return best, restarted


# =========================================================================== wrench and torques
def patch_wrench(points: np.ndarray, forces: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``W = [sum f_j, sum (p_j - origin) x f_j]``: the wrench of point forces ``f_j`` at
    ``p_j`` (same frame, any), about ``origin``; shape (6,)."""
    points = np.asarray(points, float).reshape(-1, 3)
    forces = np.asarray(forces, float).reshape(-1, 3)
    return np.concatenate([forces.sum(axis=0), np.cross(points - origin, forces).sum(axis=0)])


def static_torques(arm: Arm, q: np.ndarray, wrench: np.ndarray) -> np.ndarray:
    """``g(q) + J(q)^T W``: the torques holding the tool still while it applies ``W``.

    ``W = [f, tau]`` is the wrench the tool applies (to the object), expressed at the tool
    frame origin with base-frame axes, i.e. in ``pin.LOCAL_WORLD_ALIGNED`` of the model,
    and ``J`` the tool frame's ``LOCAL_WORLD_ALIGNED`` Jacobian.
    """
    model, data = arm.model, arm.data
    g = pin.computeGeneralizedGravity(model, data, q)
    J = pin.computeFrameJacobian(model, data, q, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
    return g + J.T @ wrench


def dynamic_torques(
    arm: Arm, q: np.ndarray, v: np.ndarray, a: np.ndarray, wrench: np.ndarray
) -> np.ndarray:
    """``pin.rnea(q, v, a, fext)`` with ``fext = -W`` (the object's push on the arm) on the
    tool's parent joint, in that joint's LOCAL frame; ``W`` as in :func:`static_torques`."""
    model, data = arm.model, arm.data
    pin.forwardKinematics(model, data, q)
    oMtool = pin.updateFramePlacement(model, data, arm.tool_frame_id)
    joint = model.frames[arm.tool_frame_id].parentJoint
    # W at the tool origin with base axes -> a spatial force at the base origin -> joint frame.
    w_base = pin.SE3(np.eye(3), oMtool.translation).act(pin.Force(wrench[:3], wrench[3:]))
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    fext[joint] = data.oMi[joint].actInv(-w_base)
    return pin.rnea(model, data, q, v, a, fext)


# =========================================================================== collisions
def _coal_shape(part):
    """(Coal geometry, placement in the world) of one task environment part."""
    from .geometry.sdf import Box, Capsule, HalfSpace, Sphere

    if part.mesh is not None:
        return _bvh(part.mesh.vertices, part.mesh.faces), pin.SE3.Identity()
    sdf = part.sdf
    if isinstance(sdf, HalfSpace):
        return coal.Halfspace(np.asarray(sdf.normal, float), float(sdf.offset)), pin.SE3.Identity()
    if isinstance(sdf, Box):
        return coal.Box(*(2.0 * np.asarray(sdf.half_extents))), pin.SE3(
            sdf.rotation, sdf.translation
        )
    if isinstance(sdf, Sphere):
        return coal.Sphere(sdf.radius), pin.SE3(np.eye(3), sdf.center)
    if isinstance(sdf, Capsule):
        axis = sdf.p1 - sdf.p0
        length = float(np.linalg.norm(axis))
        R = np.eye(3)
        if length > 0:  # Coal's capsule lies along its local z, centred
            R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), axis / length).matrix()
        return coal.Capsule(sdf.radius, length), pin.SE3(R, 0.5 * (sdf.p0 + sdf.p1))
    raise ArmError(f"environment part of kind {part.kind!r} has no Coal shape")


def _bvh(vertices, faces) -> coal.BVHModelOBBRSS:
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(faces), len(vertices))
    bvh.addVertices(np.asarray(vertices, dtype=float))
    bvh.addTriangles(np.asarray(faces, dtype=np.int64))
    bvh.endModel()
    return bvh


@dataclass(frozen=True)
class CollisionReport:
    """One step's collision check.

    Attributes:
        min_distance: the smallest distance over the checked pairs, m, exact when below the
            scene's ``window`` (<= 0 in contact or penetrating; Coal gives penetration depths
            for primitives, 0 for intersecting meshes), else equal to ``window`` (a lower
            bound: no pair is nearer).
        closest_pair: its pair ``(arm geometry, other)`` names (empty beyond the window).
        colliding: the pairs closer than the collision margin (touching counts).
        distances: per collision pair of ``CollisionScene.geom_model``, the exact distance
            of the pairs within the window, ``inf`` for the others.
    """

    min_distance: float
    closest_pair: tuple[str, str]
    colliding: tuple[tuple[str, str], ...]
    distances: np.ndarray


class CollisionScene:
    """The arm's collision geometry with the environment and the object, as one
    ``pin.GeometryModel`` whose universe is the robot base frame (so the base placement is
    applied to the scene, never to the robot), checked with ``pin.computeDistances`` /
    ``pin.computeCollisions`` (Coal underneath, the loop over pairs in C++).

    Pairs: every arm geometry except the base link against every environment part; every
    arm geometry except the patch geometry against the object; the model's self-collision
    pairs. ``base_pairs`` (base link vs environment) are checked once for the placement.

    Broad phase: one ``pin.computeCollisions`` with Coal's security margin set to
    ``window`` (m, default 5 cm) flags the pairs nearer than the window (fast: bounding
    volumes prune the meshes); only those get an exact ``pin.computeDistance``. Exact mesh
    distances are the expensive part (the 24k-face pillow against a link: ~2 ms each).
    """

    def __init__(self, arm: Arm, environment_parts, object_mesh=None, window: float = 0.05):
        if not (np.isfinite(window) and window > 0):
            raise ValueError(f"CollisionScene window must be > 0 m, got {window!r}")
        self.arm = arm
        self.window = float(window)
        gm = arm.collision_model.copy()
        gm.removeAllCollisionPairs()
        n_arm = gm.ngeoms
        self.env_world: list[pin.SE3] = []
        self.env_ids: list[int] = []
        # Mesh parts' signed distances: Coal's BVH-BVH collision reports contacts without a
        # penetration depth, so the base link's depth in a mesh is read from the part's SDF.
        self.env_sdf = {}
        for k, part in enumerate(environment_parts):
            shape, oMpart = _coal_shape(part)
            obj = pin.GeometryObject(f"environment_{k}_{part.kind}", 0, 0, oMpart, shape)
            self.env_ids.append(gm.addGeometryObject(obj))
            self.env_world.append(oMpart)
            if part.mesh is not None:
                self.env_sdf[self.env_ids[-1]] = part.sdf
        self.object_id = None
        if object_mesh is not None:
            obj = pin.GeometryObject(
                "object", 0, 0, pin.SE3.Identity(), _bvh(object_mesh.vertices, object_mesh.faces)
            )
            self.object_id = gm.addGeometryObject(obj)
        patch, base = set(arm.patch_geometry), set(arm.base_geometry)
        self.base_pairs = []
        for i in range(n_arm):
            for e in self.env_ids:
                if i in base:
                    self.base_pairs.append((i, e))
                else:
                    gm.addCollisionPair(pin.CollisionPair(i, e))
            if self.object_id is not None and i not in patch:
                gm.addCollisionPair(pin.CollisionPair(i, self.object_id))
        for pair in arm.collision_model.collisionPairs:
            gm.addCollisionPair(pin.CollisionPair(pair.first, pair.second))
        self.geom_model = gm
        self.geom_data = pin.GeometryData(gm)
        for request in self.geom_data.collisionRequests:
            request.security_margin = self.window
        self.base = pin.SE3.Identity()
        self._names = [g.name for g in gm.geometryObjects]

    def set_base(self, base: pin.SE3) -> None:
        """Place the scene for a robot base at ``base`` (oMbase)."""
        self.base = pin.SE3(base)
        inv = base.inverse()
        for e, oMpart in zip(self.env_ids, self.env_world):
            self.geom_model.geometryObjects[e].placement = inv * oMpart

    def base_penetration(self) -> tuple[float, str]:
        """Deepest penetration (m, >= 0) of the base link into the environment and the part."""
        worst, where = 0.0, ""
        data = self.arm.model.createData()
        pin.updateGeometryPlacements(
            self.arm.model, data, self.geom_model, self.geom_data, self.arm.q_reference
        )
        for i, e in self.base_pairs:
            go_i, go_e = self.geom_model.geometryObjects[i], self.geom_model.geometryObjects[e]
            res = coal.DistanceResult()
            d = coal.distance(
                go_i.geometry,
                _transform(self.geom_data.oMg[i]),
                go_e.geometry,
                _transform(self.geom_data.oMg[e]),
                coal.DistanceRequest(),
                res,
            )
            req, cres = coal.CollisionRequest(), coal.CollisionResult()
            hit = coal.collide(
                go_i.geometry,
                _transform(self.geom_data.oMg[i]),
                go_e.geometry,
                _transform(self.geom_data.oMg[e]),
                req,
                cres,
            )
            depth = max(-d, 0.0)
            if hit and cres.numContacts():
                depth = max(
                    depth,
                    max(cres.getContact(c).penetration_depth for c in range(cres.numContacts())),
                )
            if e in self.env_sdf and hasattr(go_i.geometry, "vertices"):
                # The deepest vertex of the base link in the mesh part (world frame); also
                # without a hit: a link wholly inside the solid crosses no triangle. (A link
                # given as a Coal primitive has no vertices; Coal's primitive-mesh collision
                # reports its depth above.)
                oMg = self.base * self.geom_data.oMg[i]
                world = np.asarray(go_i.geometry.vertices()) @ oMg.rotation.T + oMg.translation
                depth = max(depth, float(-np.min(self.env_sdf[e].distance(world))))
            if depth > worst:
                worst, where = depth, go_e.name
        return worst, where

    def check(
        self, q: np.ndarray, oMb: pin.SE3 | None = None, margin: float = 0.0
    ) -> CollisionReport:
        """Distances and collisions at configuration ``q`` with the object at ``oMb``."""
        gm, gd, model = self.geom_model, self.geom_data, self.arm.model
        if self.object_id is not None and oMb is not None:
            gm.geometryObjects[self.object_id].placement = self.base.actInv(oMb)
        pin.updateGeometryPlacements(model, self.arm.data, gm, gd, q)
        pin.computeCollisions(gm, gd, False)  # with the window as security margin
        pairs = gm.collisionPairs
        dist = np.full(len(pairs), np.inf)
        for k, res in enumerate(gd.collisionResults):
            if res.isCollision():
                dist[k] = pin.computeDistance(gm, gd, k).min_distance
        hit = np.flatnonzero(dist <= margin)
        colliding = tuple(
            (self._names[pairs[int(i)].first], self._names[pairs[int(i)].second]) for i in hit
        )
        if len(pairs) and np.isfinite(dist).any():
            k = int(np.argmin(dist))
            closest = (self._names[pairs[k].first], self._names[pairs[k].second])
            return CollisionReport(min(float(dist[k]), self.window), closest, colliding, dist)
        return CollisionReport(self.window, ("", ""), colliding, dist)


def _transform(M: pin.SE3) -> coal.Transform3s:
    return coal.Transform3s(M.rotation, M.translation)


# =========================================================================== reports and plans
@dataclass(frozen=True)
class StepReport:
    """What the arm does at one time step.

    Attributes:
        step: time step t.
        reached: the IK met both tolerances (:class:`IKOptions`).
        position_error, rotation_error: the IK residual, m and rad.
        iterations: IK iterations of the accepted attempt; restarted: True if it came from
            a random restart rather than the warm start.
        joints_at_limit: names of the joints within ``limit_tolerance`` of a position limit.
        velocity_ratio: ``max_i |qdot_i| / velocityLimit_i`` with ``qdot = difference(q_{t-1},
            q_t) / dt`` (0 at t = 0); ``velocity_joint`` the joint attaining it.
        torque_ratio: ``max_i |tau_i| / effortLimit_i`` (the dynamic torques too when
            computed); ``torque_joint`` the joint attaining it; ``torque_margin`` the
            smallest ``effortLimit_i - |tau_i|``, N m, at ``torque_margin_joint``.
        min_distance: smallest Coal distance over the checked pairs, m (inf: not checked);
            ``closest_pair`` its pair; ``colliding`` the colliding pairs.
    """

    step: int
    reached: bool
    position_error: float
    rotation_error: float
    iterations: int
    restarted: bool
    joints_at_limit: tuple[str, ...]
    velocity_ratio: float
    velocity_joint: str
    torque_ratio: float
    torque_joint: str
    torque_margin: float
    torque_margin_joint: str
    min_distance: float
    closest_pair: tuple[str, str]
    colliding: tuple[tuple[str, str], ...]

    @property
    def within_joint_limits(self) -> bool:
        return not self.joints_at_limit

    @property
    def ok(self) -> bool:
        return (
            self.reached
            and self.within_joint_limits
            and self.velocity_ratio <= 1.0
            and self.torque_ratio <= 1.0
            and not self.colliding
        )

    def problems(self) -> list[str]:
        out = []
        if not self.reached:
            out.append(
                f"unreachable (residual {self.position_error:.2e} m, {self.rotation_error:.2e} rad)"
            )
        if self.joints_at_limit:
            out.append(f"at joint limit: {', '.join(self.joints_at_limit)}")
        if self.velocity_ratio > 1.0:
            out.append(f"{self.velocity_joint} velocity {self.velocity_ratio:.2f}x its limit")
        if self.torque_ratio > 1.0:
            out.append(f"{self.torque_joint} torque {self.torque_ratio:.2f}x its limit")
        if self.colliding:
            out.append(
                "collision "
                + ", ".join(f"{a}/{b}" for a, b in self.colliding[:3])
                + (" ..." if len(self.colliding) > 3 else "")
            )
        return out


@dataclass(eq=False)
class ArmPlan:
    """A STOCS plan mapped onto an arm.

    Attributes:
        robot, tool_frame: the arm's name and tool frame.
        base: ``oMbase`` (``pin.SE3``); stored as ``[x, y, z, qx, qy, qz, qw]``.
        q: (T, nq) joint trajectory; tau: (T, nv) quasi-static torques, N m;
        tau_dynamic: (T, nv) ``pin.rnea`` torques, or None.
        targets: (T, 7) tool targets ``oMtool_t`` (world, ``[x, y, z, qx, qy, qz, qw]``).
        wrenches: (T, 6) ``W_t`` at the reached tool origin, world-aligned axes.
        steps: per-step :class:`StepReport`.
        dt: time step, s. point_contact: 5-D targets were used.
        message: why the plan is or is not executable.
    """

    robot: str
    tool_frame: str
    base: pin.SE3
    q: np.ndarray
    tau: np.ndarray
    tau_dynamic: np.ndarray | None
    targets: np.ndarray
    wrenches: np.ndarray
    steps: list[StepReport]
    dt: float
    point_contact: bool
    message: str = ""

    @property
    def ok(self) -> bool:
        """Every step reached, inside the joint, velocity and torque limits, collision-free."""
        return all(s.ok for s in self.steps)

    @property
    def worst_torque_margin(self) -> tuple[float, int, str]:
        """(smallest ``effortLimit - |tau|`` in N m, its step, its joint)."""
        s = min(self.steps, key=lambda r: r.torque_margin)
        return s.torque_margin, s.step, s.torque_margin_joint

    @property
    def margin(self) -> float:
        """The base search's score, dimensionless, > 0 for a feasible plan: the smallest of
        ``1 - torque_ratio``, ``1 - velocity_ratio`` and ``min_distance / 5 cm`` (capped at
        1) over the steps (a reached step's IK residual is not part of it)."""
        values = []
        for s in self.steps:
            values += [
                1.0 - s.torque_ratio,
                1.0 - s.velocity_ratio,
                min(s.min_distance / 0.05, 1.0),
            ]
        return float(min(values))

    @property
    def base_array(self) -> np.ndarray:
        return pin.SE3ToXYZQUAT(self.base)

    def table(self) -> list[str]:
        """One line per step: reached, residual, velocity and torque ratios, clearance."""
        lines = [
            "step  reached  pos err (m)  rot err (rad)  |qd|/lim  |tau|/lim (joint)          clearance (m)  problems"
        ]
        for s in self.steps:
            lines.append(
                f"{s.step:4d}  {'yes' if s.reached else 'NO':7s}  {s.position_error:11.2e}  {s.rotation_error:13.2e}"
                f"  {s.velocity_ratio:8.3f}  {s.torque_ratio:6.3f} ({s.torque_joint:16s})  {s.min_distance:13.4f}"
                f"  {'; '.join(s.problems()) or '-'}"
            )
        return lines

    def summary(self) -> dict:
        margin, step, joint = self.worst_torque_margin
        return {
            "format": ARM_PLAN_FORMAT,
            "robot": self.robot,
            "tool_frame": self.tool_frame,
            "base_xyz_quat_xyzw": self.base_array.tolist(),
            "ok": self.ok,
            "message": self.message,
            "n_steps": len(self.steps),
            "dt": self.dt,
            "point_contact": self.point_contact,
            "worst_torque_margin": {"value": margin, "step": step, "joint": joint},
            "margin": self.margin,
            "steps": [asdict(s) for s in self.steps],
        }

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``path.npz`` (arrays) and ``path.json`` (summary and per-step report)
        atomically, no pickle."""
        arrays = {
            "q": self.q,
            "tau": self.tau,
            "targets": self.targets,
            "wrenches": self.wrenches,
            "base": self.base_array,
        }
        if self.tau_dynamic is not None:
            arrays["tau_dynamic"] = self.tau_dynamic
        return save_pair(path, arrays, self.summary())

    @classmethod
    def load(cls, path: str | os.PathLike) -> ArmPlan:
        summary, d, _, _ = load_pair(path, "arm plan", (ARM_PLAN_FORMAT,))
        steps = []
        for s in summary["steps"]:
            s = dict(s)
            s["joints_at_limit"] = tuple(s["joints_at_limit"])
            s["closest_pair"] = tuple(s["closest_pair"])
            s["colliding"] = tuple(tuple(p) for p in s["colliding"])
            steps.append(StepReport(**s))
        return cls(
            robot=summary["robot"],
            tool_frame=summary["tool_frame"],
            base=pin.XYZQUATToSE3(d["base"]),
            q=d["q"],
            tau=d["tau"],
            tau_dynamic=d.get("tau_dynamic"),
            targets=d["targets"],
            wrenches=d["wrenches"],
            steps=steps,
            dt=float(summary["dt"]),
            point_contact=bool(summary["point_contact"]),
            message=summary["message"],
        )


# =========================================================================== mapping
def _check_pair(result, task) -> None:
    """The result was planned for this task: same step count, contact count and points."""
    pb = task.problem
    name = getattr(task, "name", "task")
    if pb.robot is None:
        raise ArmError(f"task {name!r} has no [robot] contact: nothing for an arm to do")
    T, n_r = (
        result.pose_array.shape[0],
        result.robot_forces.shape[1] if result.robot_forces.ndim == 3 else 0,
    )
    if T != pb.n_steps:
        raise ArmError(
            f"result has {T} steps but task {name!r} has n_steps = {pb.n_steps}: "
            f"they do not belong together"
        )
    if n_r != pb.n_robot or result.robot_points.shape != (T, pb.n_robot, 3):
        raise ArmError(
            f"result has {n_r} robot contacts but task {name!r} has {pb.n_robot}: "
            f"they do not belong together"
        )
    poses = result.poses
    expected = np.stack([pb.robot.points @ M.rotation.T + M.translation for M in poses])
    gap = float(np.max(np.linalg.norm(expected - result.robot_points, axis=-1)))
    if gap > 1e-6:
        raise ArmError(
            f"the result's robot contact points lie {gap:.3g} m from task {name!r}'s "
            f"[robot] points at the result's poses: they do not belong together"
        )


def plan_mismatch(plan: ArmPlan, result, tolerance: float = 1e-6) -> str | None:
    """Why the arm ``plan`` was not mapped from ``result`` (a StocsResult), or None.

    It was when they have the same step count and the tool targets move rigidly
    with the object: ``oMb_t^-1 * oMtool_t`` (the patch's tool frame in the object frame)
    is the same at every step, to ``tolerance`` (m, and rad on the rotation)."""
    T = len(result.pose_array)
    if len(plan.q) != T or len(plan.targets) != T:
        return f"the arm plan has {len(plan.q)} steps, the result {T}"
    bMtool = [oMb.actInv(pin.XYZQUATToSE3(x)) for oMb, x in zip(result.poses, plan.targets)]
    drift = max(float(np.linalg.norm(pin.log6(bMtool[0].actInv(M)).vector)) for M in bMtool)
    if drift > tolerance:
        return (
            f"its tool targets do not move with the result's object poses (the tool frame in "
            f"the object frame changes by {drift:.3g} over the plan): it maps another result"
        )
    return None


def _patch_x(task, options: MappingOptions):
    if options.patch_x is not None:
        return options.patch_x
    arm_data = getattr(task, "arm", None)
    return None if arm_data is None else arm_data.patch_x


def _tool_offset(task, arm: Arm, options: MappingOptions) -> pin.SE3:
    if options.tool_offset is not None:
        return options.tool_offset
    arm_data = getattr(task, "arm", None)
    if arm_data is not None and arm_data.tool_offset is not None:
        return arm_data.tool_offset
    return arm.tool_offset


class _Mapper:
    """The parts of a mapping that do not depend on the base: the pair check, the patch
    frame, the tool targets and the collision scene; :meth:`map` does the rest per base."""

    def __init__(self, result, task, arm: Arm, options: MappingOptions):
        _check_pair(result, task)
        self.result, self.task, self.arm, self.options = result, task, arm, options
        pb = task.problem
        self.dt = pb.dt
        self.poses = result.poses
        self.bMpatch = patch_frame(pb.robot.points, pb.robot.normals, _patch_x(task, options))
        self.patchMtool = _tool_offset(task, arm, options)
        arm_data = getattr(task, "arm", None)
        self.point_contact = bool(
            options.point_contact
            if options.point_contact is not None
            else arm_data is not None and arm_data.point_contact
        )
        self.oMtargets = tool_targets(self.poses, self.bMpatch, self.patchMtool)
        self.scene = (
            CollisionScene(arm, task.environment_parts, task.mesh)
            if options.check_collisions
            else None
        )
        q0 = arm.q_reference if options.q0 is None else np.asarray(options.q0, float)
        if q0.shape != (arm.model.nq,):
            raise ArmError(
                f"q0 must have nq = {arm.model.nq} entries for robot {arm.name!r}, got {q0.shape[0]}"
            )
        self.q0 = q0

    def base_error(self, base: pin.SE3) -> str | None:
        """Why ``base`` is not a valid placement (its link inside the environment), or None."""
        if self.scene is None:
            return None
        self.scene.set_base(base)
        depth, part = self.scene.base_penetration()
        if depth > self.options.base_tolerance:
            return (
                f"base at {np.round(base.translation, 4).tolist()} lies inside the environment: "
                f"its link penetrates {part} by {depth * 1e3:.1f} mm (allowed "
                f"{self.options.base_tolerance * 1e3:g} mm, MappingOptions.base_tolerance)"
            )
        return None

    def map(self, base: pin.SE3, fail_fast: bool = False) -> ArmPlan | None:
        """The plan at ``base``. ``fail_fast`` (the base search): return None at the first
        step that is unreached, at a joint limit or too fast, with ``self.good_steps`` the
        number of steps before it."""
        arm, opts, model = self.arm, self.options, self.arm.model
        err = self.base_error(base)
        if err is not None:
            raise ArmError(err)
        T, nv = len(self.poses), model.nv
        rng = np.random.default_rng(opts.ik.seed)
        qs, iks = [], []
        q_prev = self.q0
        for t, oMtool in enumerate(self.oMtargets):
            ik, restarted = _solve_with_restarts(
                arm, base.actInv(oMtool), q_prev, opts.ik, self.point_contact, rng
            )
            if fail_fast:
                too_fast = t > 0 and np.any(
                    np.abs(pin.difference(model, q_prev, ik.q)) / self.dt > model.velocityLimit
                )
                if not ik.reached or too_fast or arm.joints_at_limit(ik.q, opts.limit_tolerance):
                    self.good_steps = t
                    return None
            qs.append(ik.q)
            iks.append((ik, restarted))
            q_prev = ik.q
        self.good_steps = T
        q = np.array(qs)
        # Velocities by finite differences on the configuration manifold.
        dq = np.zeros((T, nv))
        for t in range(1, T):
            dq[t] = pin.difference(model, q[t - 1], q[t]) / self.dt
        # The result's robot forces (world, on the object) in the base frame.
        R = base.rotation
        f_base = self.result.robot_forces @ R
        p_base = (self.result.robot_points - base.translation) @ R
        tau = np.zeros((T, nv))
        wrenches = np.zeros((T, 6))
        for t in range(T):
            origin = arm.tool_placement(q[t]).translation
            w = patch_wrench(p_base[t], f_base[t], origin)
            tau[t] = static_torques(arm, q[t], w)
            wrenches[t] = np.concatenate([R @ w[:3], R @ w[3:]])  # world-aligned axes
        tau_dyn = None
        if opts.dynamic:
            tau_dyn = np.zeros((T, nv))
            vel = _central_velocity(model, q, self.dt)
            acc = np.gradient(vel, self.dt, axis=0)
            for t in range(T):
                origin = arm.tool_placement(q[t]).translation
                w = patch_wrench(p_base[t], f_base[t], origin)
                tau_dyn[t] = dynamic_torques(arm, q[t], vel[t], acc[t], w)
        effort = model.effortLimit
        vlim = model.velocityLimit
        names = [model.names[int(j)] for j in arm._joint_of_v]
        steps = []
        for t in range(T):
            ik, restarted = iks[t]
            torque = (
                np.abs(tau[t])
                if tau_dyn is None
                else np.maximum(np.abs(tau[t]), np.abs(tau_dyn[t]))
            )
            t_ratio = torque / effort
            v_ratio = np.abs(dq[t]) / vlim
            it, iv = int(np.argmax(t_ratio)), int(np.argmax(v_ratio))
            im = int(np.argmin(effort - torque))
            if self.scene is not None:
                col = self.scene.check(q[t], self.poses[t], opts.collision_margin)
            else:
                col = CollisionReport(math.inf, ("", ""), (), np.zeros(0))
            steps.append(
                StepReport(
                    step=t,
                    reached=ik.reached,
                    position_error=ik.position_error,
                    rotation_error=ik.rotation_error,
                    iterations=ik.iterations,
                    restarted=restarted,
                    joints_at_limit=arm.joints_at_limit(q[t], opts.limit_tolerance),
                    velocity_ratio=float(v_ratio[iv]),
                    velocity_joint=names[iv],
                    torque_ratio=float(t_ratio[it]),
                    torque_joint=names[it],
                    torque_margin=float(effort[im] - torque[im]),
                    torque_margin_joint=names[im],
                    min_distance=col.min_distance,
                    closest_pair=col.closest_pair,
                    colliding=col.colliding,
                )
            )
        plan = ArmPlan(
            robot=arm.name,
            tool_frame=arm.tool_frame,
            base=pin.SE3(base),
            q=q,
            tau=tau,
            tau_dynamic=tau_dyn,
            targets=np.array([pin.SE3ToXYZQUAT(M) for M in self.oMtargets]),
            wrenches=wrenches,
            steps=steps,
            dt=self.dt,
            point_contact=self.point_contact,
        )
        plan.message = _plan_message(plan)
        return plan


def _central_velocity(model, q: np.ndarray, dt: float) -> np.ndarray:
    """Joint velocities by central differences (one-sided at the ends) on the manifold."""
    T = len(q)
    v = np.zeros((T, model.nv))
    for t in range(T):
        a, b = max(t - 1, 0), min(t + 1, T - 1)
        if b > a:
            v[t] = pin.difference(model, q[a], q[b]) / ((b - a) * dt)
    return v


def _plan_message(plan: ArmPlan) -> str:
    bad = [s for s in plan.steps if not s.ok]
    if not bad:
        margin, step, joint = plan.worst_torque_margin
        return (
            f"executable: all {len(plan.steps)} steps reached within joint, velocity and torque "
            f"limits without collision (worst torque margin {margin:.2f} N m, {joint} at step {step})"
        )
    first = bad[0]
    return f"NOT executable: {len(bad)} of {len(plan.steps)} steps fail; step {first.step}: {'; '.join(first.problems())}"


def map_to_robot(
    result,
    task,
    arm: Arm,
    base: pin.SE3 | None = None,
    options: MappingOptions = MappingOptions(),
    search: BaseSearchOptions = BaseSearchOptions(),
) -> ArmPlan:
    """Map a STOCS result of ``task`` onto ``arm``.

    Parameters:
        result: a :class:`~stocs_pin.stocs.StocsResult` of ``task``.
        task: the :class:`~stocs_pin.tasks.Task` (its robot patch, environment parts, mesh;
            its ``[arm]`` data gives the default ``patch_x``, tool offset, point-contact
            mode and base).
        arm: the robot.
        base: ``oMbase``; None uses the task's ``[arm] base`` if it has one, else searches
            (:func:`search_base`).

    Raises:
        ArmError: the result and the task do not belong together, or the base lies inside
            the environment (a searched base never does).
    """
    mapper = _Mapper(result, task, arm, options)
    if base is None:
        arm_data = getattr(task, "arm", None)
        base = None if arm_data is None else arm_data.base
    if base is None:
        plan, _ = _search(mapper, search)
        return plan
    if not isinstance(base, pin.SE3):
        raise ArmError(f"base must be a pin.SE3, got {type(base).__name__}")
    return mapper.map(base)


def search_base(
    result,
    task,
    arm: Arm,
    options: MappingOptions = MappingOptions(),
    search: BaseSearchOptions = BaseSearchOptions(),
) -> tuple[ArmPlan, dict]:
    """Search a base placement (:class:`BaseSearchOptions` documents the grid).

    Returns the plan of the feasible placement with the largest :attr:`ArmPlan.margin`, or,
    when none is feasible, the best infeasible one with a message saying so; and counts
    ``{"candidates", "reachable", "mapped", "feasible", "time"}``. A candidate's mapping
    stops at its first unreached, limit-bound or too-fast step (``fail_fast``).
    """
    return _search(_Mapper(result, task, arm, options), search)


def _search(mapper: _Mapper, search: BaseSearchOptions) -> tuple[ArmPlan, dict]:
    t0 = time.perf_counter()
    targets = np.array([M.translation for M in mapper.oMtargets])
    centre = targets[:, :2].mean(axis=0)
    reach = mapper.arm.reach
    candidates = []
    for r in search.radii:
        for k in range(search.n_angles):
            bearing = 2.0 * math.pi * k / search.n_angles
            xy = centre + r * np.array([math.cos(bearing), math.sin(bearing)])
            facing = bearing + math.pi
            for dyaw in search.yaw_offsets:
                base = base_from_xyz_yaw(xy[0], xy[1], search.height, facing + dyaw)
                far = float(np.max(np.linalg.norm(targets - base.translation, axis=1)))
                candidates.append((far, base))
    reachable = [(far, b) for far, b in candidates if far <= reach]
    reachable.sort(key=lambda fb: fb[0])
    feasible, tried, best_bad, best_good = [], 0, None, -1
    for _, base in reachable:
        if tried >= search.max_candidates or len(feasible) >= search.enough_feasible:
            break
        if mapper.base_error(base) is not None:
            continue
        tried += 1
        plan = mapper.map(base, fail_fast=True)
        if plan is not None and plan.ok:
            feasible.append(plan)
            continue
        good = mapper.good_steps if plan is None else sum(s.ok for s in plan.steps)
        if good > best_good:
            best_bad, best_good = base, good
    stats = {
        "candidates": len(candidates),
        "reachable": len(reachable),
        "mapped": tried,
        "feasible": len(feasible),
        "time": time.perf_counter() - t0,
    }
    if feasible:
        plan = max(feasible, key=lambda p: p.margin)
        plan.message = (
            f"{plan.message}; base found by search ({len(feasible)} feasible of {tried} "
            f"mapped, {len(reachable)} within reach {reach:.2f} m of {len(candidates)} "
            f"candidates), margin {plan.margin:.3f}"
        )
        return plan, stats
    if best_bad is None:
        raise ArmError(
            f"base search: no candidate placement within the arm's reach ({reach:.2f} m) "
            f"of every target and outside the environment ({len(candidates)} candidates, "
            f"radii {list(search.radii)} m around {np.round(centre, 3).tolist()})"
        )
    best_bad = mapper.map(best_bad)  # the full report of the best infeasible placement
    best_bad.message = (
        f"NO feasible base found ({tried} placements mapped of {len(reachable)} within "
        f"reach); best has {sum(s.ok for s in best_bad.steps)}/{len(best_bad.steps)} good "
        f"steps: {best_bad.message}"
    )
    return best_bad, stats


# =========================================================================== re-planning
def robot_force_limit(
    plan: ArmPlan, result, task, arm: Arm, safety: float = 0.9
) -> tuple[np.ndarray, str]:
    """Per-step bound ``c_t`` on every robot force component that keeps the torques of
    ``plan``'s joint path (the mapping of ``result``) inside the effort limits.

    Contact j's force is ``u_n n_j + sum_k u_k e_jk`` (world directions at the planned pose)
    with ``0 <= u <= c_t`` and ``sum_k u_k <= mu u_n``, so joint i's torque from the patch
    is at most ``c_t s_ti``, ``s_ti = sum_j (|J_i^T w(n_j)| + mu max_k |J_i^T w(e_jk)|)`` with
    ``w(d)`` the unit wrench of direction ``d`` at point j (about the tool origin) and ``J``
    the LOCAL_WORLD_ALIGNED tool Jacobian at ``q_t``. Hence
    ``c_t = safety min_i (effortLimit_i - |g_i(q_t)|) / s_ti`` (``safety`` < 1 leaves room
    for the joint path moving when the plan changes).

    Returns ``(c, reason)``; ``reason`` is empty, or says why no positive bound exists
    (gravity alone exceeds a joint's effort at some step).
    """
    from .mpcc import pyramid_edges

    pb = task.problem
    model, data = arm.model, arm.data
    base = plan.base
    R_base = base.rotation
    k, mu = pb.friction_edges, pb.robot.friction
    dirs_b = np.concatenate(
        [pb.robot.normals[:, None, :], pyramid_edges(pb.robot.normals, k)], axis=1
    )
    effort = model.effortLimit
    limits = np.zeros(len(plan.q))
    reason = ""
    for t, (q, oMb) in enumerate(zip(plan.q, result.poses)):
        pts_b = (pb.robot.points @ oMb.rotation.T + oMb.translation - base.translation) @ R_base
        dirs = np.einsum("ij,nkj->nki", R_base.T @ oMb.rotation, dirs_b)  # base-frame directions
        g = pin.computeGeneralizedGravity(model, data, q)
        J = pin.computeFrameJacobian(model, data, q, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
        origin = arm.tool_placement(q).translation
        moments = np.cross((pts_b - origin)[:, None, :], dirs)  # (n_r, k+1, 3)
        per_dir = np.abs(
            np.einsum("vi,nki->nkv", J[:3].T, dirs) + np.einsum("vi,nki->nkv", J[3:].T, moments)
        )
        s = (per_dir[:, 0, :] + mu * per_dir[:, 1:, :].max(axis=1)).sum(axis=0)  # (nv,)
        room = effort - np.abs(g)
        if np.any(room <= 0):
            j = int(np.argmin(room))
            reason = (
                f"gravity alone needs {abs(g[j]):.2f} N m at {model.names[int(arm._joint_of_v[j])]} "
                f"(step {t}), more than its effort limit {model.effortLimit[j]:.2f} N m"
            )
            limits[t] = 0.0
            continue
        with np.errstate(divide="ignore"):
            limits[t] = safety * float(np.min(np.where(s > 1e-12, room / s, np.inf)))
    return limits, reason


@dataclass(eq=False)
class ReplanResult:
    """Outcome of :func:`replan_for_robot`.

    Attributes:
        plan: the last arm plan; result: the STOCS result it maps.
        success: the last plan is executable (:attr:`ArmPlan.ok`).
        rounds: STOCS re-solves done; limits: the per-step force bounds used, one per round.
        message: what happened, and when it failed, why it cannot succeed.
    """

    plan: ArmPlan
    result: object
    success: bool
    rounds: int
    limits: list[np.ndarray]
    message: str


def replan_for_robot(
    result,
    task,
    arm: Arm,
    base: pin.SE3,
    options: MappingOptions = MappingOptions(),
    stocs_options=None,
    max_rounds: int = 4,
    safety: float = 0.9,
) -> ReplanResult:
    """Map ``result``; while the torques exceed the effort limits, bound the robot's force
    by :func:`robot_force_limit` along the current joint path (never loosening a previous
    round's bound), solve STOCS again with ``TrajectoryProblem.robot_force_limit`` and map
    again; at most ``max_rounds`` re-solves.

    Stops with ``success=False`` and says why when: gravity alone exceeds an effort limit;
    the bound falls below the force bounds' lower value; STOCS finds no plan within the
    bound; or the rounds run out. Failures of other kinds (unreachable, collision) are not
    torque problems and are returned after the first mapping.
    """
    from .stocs import solve, stocs_options_for

    if stocs_options is None:
        stocs_options = stocs_options_for(task)
    plan = map_to_robot(result, task, arm, base, options)
    limits: list[np.ndarray] = []
    rounds = 0
    current = None

    def outcome(success: bool, message: str) -> ReplanResult:
        return ReplanResult(plan, result, success, rounds, limits, message)

    while True:
        torque_bad = [s for s in plan.steps if s.torque_ratio > 1.0]
        other_bad = [s for s in plan.steps if not s.ok and s.torque_ratio <= 1.0]
        if plan.ok:
            msg = (
                f"torques fit after {rounds} re-plan(s)"
                if rounds
                else "torques fit without re-planning"
            )
            return outcome(True, f"{msg}: {plan.message}")
        if not torque_bad or other_bad:
            return outcome(False, f"cannot: the arm fails for reasons other than torque: {plan.message}")
        if rounds >= max_rounds:
            return outcome(
                False, f"cannot: torques still exceed the limits after {rounds} re-plans: {plan.message}"
            )
        limit, reason = robot_force_limit(plan, result, task, arm, safety)
        if reason:
            return outcome(False, f"cannot: {reason}")
        current = limit if current is None else np.minimum(current, limit)
        current = np.minimum(current, task.problem.bounds.force[1])
        if np.any(current <= task.problem.bounds.force[0]) or np.any(current <= 0):
            t = int(np.argmin(current))
            return outcome(
                False,
                f"cannot: the arm allows only {current[t]:.3g} N per force component at "
                f"step {t}, not above the task's lower force bound {task.problem.bounds.force[0]} N",
            )
        limits.append(current.copy())
        problem = replace(task.problem, robot_force_limit=current)
        rounds += 1
        result = solve(problem, task.points, stocs_options, object_mesh=task.mesh,
                       environment_parts=task.environment_parts)  # as solve_task
        if not result.success:
            return outcome(
                False,
                f"cannot: STOCS finds no plan with the robot force bounded by "
                f"{np.round(current, 3).tolist()} N ({result.status}: {result.message})",
            )
        plan = map_to_robot(result, task, arm, base, options)
