"""Command line: ``stocs-pin``.

Exit codes: 0 success, 1 the solve did not converge, 2 bad input (file, key or value).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger("stocs_pin")


def _geometry(args) -> int:
    from .geometry.mass import mass_properties
    from .geometry.mesh import load_mesh
    from .geometry.pointcloud import sample_surface

    mesh = load_mesh(args.mesh, scale=args.scale)
    t0 = time.perf_counter()
    cloud = sample_surface(mesh, args.resolution, seed=args.seed)
    t_sample = time.perf_counter() - t0
    lo, hi = mesh.bounds
    print(f"mesh          {args.mesh}: {mesh.n_vertices} vertices, {mesh.n_faces} faces, "
          f"watertight {mesh.is_watertight()}")
    print(f"bounds        {np.round(lo, 4).tolist()} .. {np.round(hi, 4).tolist()} m")
    print(f"surface       {mesh.area:.5f} m^2, {cloud.shape[0]} points at {args.resolution * 1e3:g} mm "
          f"({t_sample * 1e3:.0f} ms)")
    if mesh.is_watertight():
        mp = mass_properties(mesh, mass=args.mass)
        print(f"mass          {mp.mass:g} kg, volume {mp.volume:.4e} m^3, com {np.round(mp.com, 5).tolist()} m")
        print(f"inertia       {np.array2string(mp.inertia, precision=3)} kg m^2 (about the com)")
    return 0


def _demo(args) -> int:
    """The built-in default job: the box-push inner MPCC on a plane, solved by our SQP."""
    import pinocchio as pin

    from .geometry.sdf import HalfSpace
    from .mpcc import InnerMPCC
    from .problem import Bounds, RigidObject, RobotContact, TrajectoryProblem
    from .sqp import SQPOptions, SQPSolver

    side, mass = 0.05, 0.1
    body = RigidObject(mass, [side / 2] * 3, np.eye(3) * mass * 2 * side**2 / 12, size=side * np.sqrt(3))
    robot = RobotContact(
        [[0.025, 0, 0.04], [0.02, 0, 0.025], [0.03, 0, 0.025], [0.025, 0, 0.01]], [[0, 1, 0]] * 4, 1.0
    )
    start = pin.SE3(np.eye(3), np.array([0.5, 0.5, 0.0]))
    goal = pin.SE3(np.eye(3), np.array([0.5, 0.5 + args.distance, 0.0]))
    pb = TrajectoryProblem(HalfSpace(), body, robot, start, goal, n_steps=11,
                           bounds=Bounds(position=np.array([[0.0] * 3, [1.0] * 3])))
    corners = np.array([[0, 0, 0], [side, 0, 0], [0, side, 0], [side, side, 0]], float)
    mpcc = InnerMPCC(pb, [corners] * pb.n_steps)
    t0 = time.perf_counter()
    res = SQPSolver(SQPOptions(verbose=args.verbose > 0)).solve(mpcc, mpcc.initial_iterate())
    wall = time.perf_counter() - t0
    r = res.residuals
    print(f"box push {args.distance:g} m on a plane, 4 bottom corners as the index set, T = {pb.n_steps}")
    print(f"status      {res.status.value} {res.message}")
    print(f"SQP         {res.iterations} QPs in {wall:.2f} s ({res.timings.qp:.2f} s in proxsuite)")
    print(f"residuals   penetration {r.penetration:.1e} m, complementarity {r.complementarity:.1e}, "
          f"balance {r.balance_force:.1e} N, {r.balance_torque:.1e} N m")
    print(f"final pose  {np.round(res.iterate.positions[-1], 4).tolist()} (goal {goal.translation.tolist()})")
    return 0 if res.converged else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stocs-pin",
        description="Contact-rich manipulation planning with STOCS on Pinocchio, Coal and proxsuite.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more output (repeatable)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only errors")
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="solve the built-in box-push inner problem (default job)")
    demo.add_argument("--distance", type=float, default=0.2, help="push distance in m (default 0.2)")
    demo.set_defaults(func=_demo)
    geo = sub.add_parser("geometry", help="load a mesh, sample its surface, print mass properties")
    geo.add_argument("mesh", type=Path, help="OBJ/STL/OFF/DAE file")
    geo.add_argument("--scale", type=float, default=1.0, help="uniform scale (default 1)")
    geo.add_argument("--resolution", type=float, default=0.005, help="point spacing in m (default 0.005)")
    geo.add_argument("--mass", type=float, default=0.1, help="mass in kg (default 0.1)")
    geo.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    geo.set_defaults(func=_geometry)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.ERROR if args.quiet else (logging.INFO if args.verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(message)s")
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        print(f"stocs-pin: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
