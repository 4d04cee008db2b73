"""Command line: ``stocs-pin``.

Exit codes: 0 success, 1 the solve did not converge or its plan failed the independent check
(:mod:`stocs_pin.verify`), 2 bad input (file, key or value), 3 the arm cannot execute the plan
(``--robot`` / ``robot``).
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
    from .geometry.pointcloud import sample_surface, sharp_edge_points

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
    edges = sharp_edge_points(mesh, args.resolution, args.sharp_edge_angle)
    print(f"sharp edges   {len(edges)} points on the edges turning by more than {args.sharp_edge_angle:g} deg "
          f"(what a task's sharp_edges = true adds)")
    if mesh.is_watertight():
        mp = mass_properties(mesh, mass=args.mass)
        print(f"mass          {mp.mass:g} kg, volume {mp.volume:.4e} m^3, com {np.round(mp.com, 5).tolist()} m")
        print(f"inertia       {np.array2string(mp.inertia, precision=3)} kg m^2 (about the com)")
    return 0


def _load_task(spec: str, seed: int | None = None):
    from .tasks import resolve_task

    return resolve_task(spec, seed=seed)


def _solve(args) -> int:
    from .oracle import OracleKind
    from .progress import SolveProgress
    from .stocs import solve_task, stocs_options_for

    if args.resume and args.checkpoint is None:
        raise ValueError("--resume needs --checkpoint FILE, the checkpoint to continue from")
    task = _load_task(args.task, seed=args.seed)
    overrides = {"time_limit": args.time_limit}
    if args.max_outer is not None:
        overrides["max_outer_iterations"] = args.max_outer
    if args.distance_gradient is not None:
        # A gradient chosen is the one used: no retry with the other.
        overrides.update(distance_gradient=args.distance_gradient, exact_gradient_retry=False)
    options = stocs_options_for(task, OracleKind.parse(args.oracle), verbose=not args.quiet, **overrides)
    if not args.quiet:
        seed = f", seed {task.seed}" if task.seed is not None else ""
        limit = f", time limit {args.time_limit:g} s" if args.time_limit is not None else ""
        print(f"{task.name}: {task.n_points} points{seed}, T = {task.problem.n_steps}, oracle "
              f"{args.oracle}, at most {options.max_outer_iterations} outer iterations{limit}")
    with SolveProgress(task.name, enabled=None if not args.quiet else False) as progress:
        result = solve_task(task, options, progress=progress, checkpoint=args.checkpoint, resume=args.resume)
    _print_summary(result)
    _print_check(result)
    if args.out is not None:
        npz, js = result.save(Path(args.out) / task.name)
        if not args.quiet:
            print(f"saved       {npz} and {js}")
    if not result.success:
        return 1
    if args.robot is not None or args.base is not None:
        out = None if args.out is None else Path(args.out) / f"{task.name}_arm"
        return _map_and_report(args, result, task, out)
    return 0


# ------------------------------------------------------------------ robot mapping (robot.py)
def _parse_base(text: str | None):
    """``x,y,z,yaw`` (m, m, m, rad about world z) -> pin.SE3, or None."""
    if text is None:
        return None
    from .robot import base_from_xyz_yaw

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4 or not np.all(np.isfinite(values)):
        raise ValueError(f"--base must be x,y,z,yaw (four numbers: m, m, m, rad), got {text!r}")
    return base_from_xyz_yaw(*values)


def _map_and_report(args, result, task, out) -> int:
    from .robot import Arm, MappingOptions, map_to_robot, replan_for_robot, search_base

    robot = args.robot or (task.arm.robot if task.arm is not None else "panda")
    arm = Arm.load(robot)
    options = MappingOptions(point_contact=True if args.point_contact else None, dynamic=args.dynamic)
    base = _parse_base(args.base)
    # The task's [arm] base belongs to its own robot: another robot searches one.
    task_base = task.arm.base if task.arm is not None and task.arm.robot == robot else None
    plan = None
    if args.search_base or (base is None and task_base is None):
        plan, stats = search_base(result, task, arm, options)
        base = plan.base
        print(f"base search {stats['mapped']} placements mapped ({stats['reachable']} of "
              f"{stats['candidates']} candidates within reach), {stats['feasible']} feasible, "
              f"{stats['time']:.2f} s")
    replanned = None
    if getattr(args, "replan", False):
        outcome = replan_for_robot(result, task, arm, base if base is not None else task_base, options)
        plan = outcome.plan
        print(f"re-plan     {outcome.rounds} STOCS re-solve(s): {outcome.message}")
        if outcome.rounds:
            replanned = outcome.result
    elif plan is None:
        plan = map_to_robot(result, task, arm, base if base is not None else task_base, options)
    xyzq = plan.base_array
    print(f"arm         {arm.name}, tool {arm.tool_frame}, base xyz {np.round(xyzq[:3], 4).tolist()} "
          f"quat xyzw {np.round(xyzq[3:], 4).tolist()}")
    for line in plan.table():
        print(line)
    print(plan.message)
    if out is not None:
        out = Path(out)
        if replanned is not None:
            # The arm plan maps the re-planned result: save that result too, beside the
            # original (never over it), and the arm plan under its name, so that `show`
            # draws the two together.
            base_name = out.name[: -len("_arm")] if out.name.endswith("_arm") else out.name
            stem = out.with_name(base_name + "_replanned")
            r_npz, r_js = replanned.save(stem)
            print(f"saved       {r_npz} and {r_js} (the re-planned result)")
            out = stem.with_name(stem.name + "_arm")
        npz, js = plan.save(out)
        print(f"saved       {npz} and {js}")
    return 0 if plan.ok else 3


def _robot(args) -> int:
    from .stocs import StocsResult

    result = StocsResult.load(args.result)
    task = _load_task(args.task)
    stem = Path(args.result)
    stem = stem.with_suffix("") if stem.suffix in (".npz", ".json") else stem
    out = args.out if args.out is not None else stem.with_name(stem.name + "_arm")
    return _map_and_report(args, result, task, out)


def _add_robot_flags(parser, in_solve: bool) -> None:
    help_robot = ("map the plan onto this robot after solving (example-robot-data name or URDF)"
                  if in_solve else "robot (default: the task's [arm] robot, else panda)")
    parser.add_argument("--robot", default=None, help=help_robot)
    parser.add_argument("--base", default=None, metavar="X,Y,Z,YAW",
                        help="base placement: m, m, m and rad about world z (default: the task's "
                             "[arm] base, else a search)")
    parser.add_argument("--search-base", action="store_true", help="search a base placement")
    parser.add_argument("--point-contact", action="store_true",
                        help="leave the rotation about the approach axis free (5-D targets)")
    parser.add_argument("--dynamic", action="store_true", help="also check pin.rnea torques")


def _print_summary(result) -> None:
    print(f"success     {result.success} ({result.status}: {result.message})")
    print(f"outer       {result.outer_iterations} iterations, "
          f"{np.mean([len(i) for i in result.contact_indices]):.2f} index points per step, {result.time:.2f} s")
    print(f"residuals   whole-cloud penetration {result.penetration:.1e} m, complementarity "
          f"{result.complementarity:.1e}, balance {result.balance_force:.1e} N / {result.balance_torque:.1e} N m")


def _print_check(result) -> None:
    """The independent check: 'passed', or every failure with its value and tolerance."""
    v = result.verification
    if v is None:
        print("check       not run")
        return
    extra = ""
    if "mesh_penetration" in v:
        extra = f", mesh penetration {v['mesh_penetration']:.1e} m (cloud {v['penetration']:.1e} m)"
    exact = ""
    if "widest_loaded_gap_exact" in v:
        exact = f"; exact environment {v['widest_loaded_gap_exact']:.1e} m ({v['widest_loaded_gap_exact_force']:.2g} N)"
    print(f"check       {'passed' if not v['failures'] else 'FAILED'}: widest loaded gap "
          f"{v['widest_loaded_gap']:.1e} m ({v['widest_loaded_gap_force']:.2g} N){exact}{extra}")
    for failure in v["failures"]:
        print(f"  failed    {failure}")


def _result_task(args, result):
    """The task of a saved result: ``--task``, else its provenance's source file or
    built-in name; a changed task (other content digest) is an error."""
    from .provenance import task_digest
    from .tasks import builtin_tasks

    prov = result.provenance
    seed = prov.task_seed if prov is not None else None  # the cloud the result was solved on
    if args.task is not None:
        task = _load_task(args.task, seed=seed)
    elif prov is None:
        raise ValueError(f"{args.result}: a stocs_pin.result/1 file names no task: pass --task TASK")
    elif prov.task_source and Path(prov.task_source).is_file():
        task = _load_task(prov.task_source, seed=seed)
    elif prov.task_name in builtin_tasks():
        task = _load_task(prov.task_name, seed=seed)
    else:
        raise ValueError(f"{args.result}: its task {prov.task_name!r} ({prov.task_source}) is not found: "
                         f"pass --task TASK")
    if prov is not None and task_digest(task) != prov.task_digest:
        raise ValueError(f"{args.result}: task {task.name!r} ({task.source}) differs from the one solved "
                         f"(content digest {task_digest(task)[:12]} != {prov.task_digest[:12]})")
    if task.problem.n_steps != len(result.pose_array):
        raise ValueError(f"{args.result}: {len(result.pose_array)} steps but task {task.name!r} has "
                         f"{task.problem.n_steps}")
    return task


def _show_outputs(args, result) -> None:
    from .viz import scene_for_result

    task = _result_task(args, result)
    if args.plots is not None:
        from .viz.plots import write_plots

        for path in write_plots(result, task, args.plots):
            print(f"plot        {path}")
    if args.html is not None or args.open:
        scene = scene_for_result(task, result, index_iteration=args.index_points, live=args.open)
        arm_plan = _show_arm_plan(args, result)
        if arm_plan is not None:
            scene.add_arm_plan(arm_plan)
        if args.html is not None:
            print(f"html        {scene.save_html(args.html)} (offline; append #t=SECONDS to pause at a time)")
        if args.open:
            import webbrowser

            scene.publish()
            print(f"meshcat     {scene.url()} (serving; Ctrl-C to stop)", flush=True)
            webbrowser.open(scene.url(), new=2)
            import signal

            def stop(signum, frame):
                raise KeyboardInterrupt

            previous = signal.signal(signal.SIGTERM, stop)
            try:
                # The server replays its animation before the objects to a new browser:
                # send it again once one is connected, so it binds to the finished scene.
                scene.vis.wait()
                scene.publish()
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
            finally:
                signal.signal(signal.SIGTERM, previous)
                scene.close()


def _show_arm_plan(args, result):
    """The arm plan to draw: ``--arm``, else ``RESULT_arm.{npz,json}`` next to the result when
    it exists (what ``solve --robot --out`` and ``robot RESULT`` write), else None. An
    explicit plan of another result is an error; a found one is skipped with a note."""
    from .robot import ArmPlan, plan_mismatch

    if args.no_arm:
        return None
    if args.arm is not None:
        path, explicit = Path(args.arm), True
    else:
        stem = Path(args.result)
        stem = stem.with_suffix("") if stem.suffix in (".npz", ".json") else stem
        path, explicit = stem.with_name(stem.name + "_arm"), False
        if not (path.with_suffix(".npz").is_file() and path.with_suffix(".json").is_file()):
            return None
    plan = ArmPlan.load(path)
    reason = plan_mismatch(plan, result)
    if reason is not None:
        message = f"arm plan {path}: {reason} (not {args.result})"
        if explicit:
            raise ValueError(message)
        print(f"arm         not drawn: {message}")
        return None
    state = "executable" if plan.ok else "NOT executable"
    print(f"arm         {plan.robot} from {path.with_suffix('.json')} ({state})")
    return plan


def _show(args) -> int:
    from .stocs import StocsResult

    result = StocsResult.load(args.result)
    _print_summary(result)
    _print_check(result)
    prov = result.provenance
    if prov is not None:
        print(f"provenance  task {prov.task_name} (digest {prov.task_digest[:12]}), stocs_pin "
              f"{prov.package_version}, commit {prov.git_commit or 'unknown'}, {prov.created}")
    if args.html is not None or args.open or args.plots is not None:
        _show_outputs(args, result)
        if not args.table:
            return 0
    print("step  position (m)                   quaternion xyzw                      contacts  robot |F| (N)")
    for t, row in enumerate(result.pose_array):
        n_active = len(result.active_contacts()[t][0])
        f_robot = np.linalg.norm(result.robot_forces[t].sum(axis=0)) if result.robot_forces.size else 0.0
        print(f"{t:4d}  {np.array2string(row[:3], precision=4):30s} {np.array2string(row[3:], precision=4):36s}"
              f" {n_active:8d}  {f_robot:8.3f}")
    return 0


def _positive(kind):
    """argparse type: a number of ``kind`` > 0 (a usage error, exit code 2, otherwise)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not (value > 0 and np.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    parse.__name__ = f"positive {kind.__name__}"
    return parse


def _angle_below_180(text: str) -> float:
    """argparse type: an angle in (0, 180) degrees."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of degrees, got {text!r}") from None
    if not 0.0 < value < 180.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 180) deg, got {text}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _verbosity_flags(parser, after_command: bool) -> None:
    """-v / -q, accepted before the subcommand and after it (``stocs-pin solve X -q``);
    :func:`main` adds up both places."""
    suffix = "_after" if after_command else ""
    parser.add_argument("-v", "--verbose", action="count", default=0, dest="verbose" + suffix,
                        help="more output (repeatable)")
    parser.add_argument("-q", "--quiet", action="store_true", dest="quiet" + suffix,
                        help="no headers, progress or log lines: only the result summary and errors")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stocs-pin",
        description="Contact-rich manipulation planning with STOCS on Pinocchio, Coal and proxsuite.",
    )
    _verbosity_flags(parser, after_command=False)
    common = argparse.ArgumentParser(add_help=False)
    _verbosity_flags(common, after_command=True)
    sub = parser.add_subparsers(dest="command", required=True)
    sol = sub.add_parser("solve", help="plan a task (a TOML file or a built-in task name)", parents=[common],
                         epilog="exit codes: 0 a successful plan (converged and the independent "
                                "check passed), 1 not (including status time_limit), 2 bad input, "
                                "3 the arm cannot execute the plan")
    sol.add_argument("task", help="task file, or a built-in name (box_push, box_pivot, ...)")
    sol.add_argument("--oracle", default="TAMVO+SD+TS",
                     help="MVO, TAMVO, TAMVO+SD, TAMVO+TS, TAMVO+SD+TS (default) or ALL")
    sol.add_argument("--out", type=Path, default=None, help="folder for the result (.npz + .json)")
    sol.add_argument("--time-limit", type=_positive(float), default=None, metavar="SECONDS",
                     help="wall-clock budget of the solve, s: it then stops with status time_limit "
                          "(exit code 1) and reports its last plan, checked (default: none)")
    sol.add_argument("--max-outer", type=_positive(int), default=None, metavar="N",
                     help="outer iteration cap (default: StocsOptions' 20)")
    # The choices of mpcc.DISTANCE_GRADIENTS, written out to keep the CLI's imports light
    # (tests/test_cli_options.py checks that the parser accepts each).
    sol.add_argument("--distance-gradient", choices=("contact", "exact"), default=None,
                     help="linearise the contact distances on meshes with the smoothed contact "
                          "normal (contact) or the distance's own gradient (exact), and only so; "
                          "default: contact, and a solve on a mesh that ends without a plan runs "
                          "again with exact (StocsOptions.exact_gradient_retry)")
    sol.add_argument("--seed", type=_nonnegative_int, default=None, metavar="N",
                     help="point-cloud sampling seed, replacing the task file's [object] seed "
                          "(mesh objects only; default: the file's, else 0)")
    sol.add_argument("--checkpoint", type=Path, default=None, metavar="FILE",
                     help="write the solve's state to FILE (.npz appended unless given) before each "
                          "outer iteration after the first, atomically, so that a stopped solve can "
                          "be continued (a retry with the exact distance gradient writes its own, "
                          "FILE.exact.npz)")
    sol.add_argument("--resume", action="store_true",
                     help="continue the solve saved in --checkpoint FILE (the same task, seed and "
                          "oracle; --time-limit counts the time already spent)")
    _add_robot_flags(sol, in_solve=True)
    sol.set_defaults(func=_solve)
    rob = sub.add_parser("robot", help="map a saved result onto a robot arm (IK, torques, collisions)",
                         parents=[common])
    rob.add_argument("result", type=Path, help="result file (.npz or .json, or their common stem)")
    rob.add_argument("--task", required=True, help="the result's task file or built-in name")
    _add_robot_flags(rob, in_solve=False)
    rob.add_argument("--replan", action="store_true",
                     help="re-plan with a robot force bound while the torques exceed the limits")
    rob.add_argument("--out", type=Path, default=None,
                     help="arm plan path stem (default: RESULT_arm next to the result)")
    rob.set_defaults(func=_robot)
    show = sub.add_parser("show", help="summarise a saved result", parents=[common])
    show.add_argument("result", type=Path, help="result file (.npz or .json, or their common stem)")
    show.add_argument("--html", type=Path, default=None,
                      help="write the meshcat animation as one self-contained offline HTML file")
    show.add_argument("--open", action="store_true", help="serve the animation live (meshcat server) "
                      "and open a browser")
    show.add_argument("--plots", type=Path, default=None, help="write PNG plots into this folder "
                      "(needs matplotlib: the plots extra)")
    show.add_argument("--task", default=None, help="the task (file or built-in name) when the result "
                      "does not name one (format /1) or it moved")
    show.add_argument("--index-points", type=int, default=None, metavar="K",
                      help="also draw the index points of outer iteration K (1-based)")
    show.add_argument("--table", action="store_true", help="print the per-step table with --html/--plots")
    show.add_argument("--arm", type=Path, default=None, metavar="ARMPLAN",
                      help="draw this arm plan (.npz/.json stem) in the scene (default: RESULT_arm next "
                           "to the result, written by solve --robot --out and robot, when it exists)")
    show.add_argument("--no-arm", action="store_true", help="do not draw the arm plan found next to the result")
    show.set_defaults(func=_show)
    sub.add_parser("bench", help="reproduce the paper's Table I / II (stocs-pin bench --help)", add_help=False)
    geo = sub.add_parser("geometry", help="load a mesh, sample its surface, print mass properties",
                         parents=[common])
    geo.add_argument("mesh", type=Path, help="OBJ/STL/OFF/DAE file")
    geo.add_argument("--scale", type=float, default=1.0, help="uniform scale (default 1)")
    geo.add_argument("--resolution", type=float, default=0.005, help="point spacing in m (default 0.005)")
    geo.add_argument("--mass", type=float, default=0.1, help="mass in kg (default 0.1)")
    geo.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    geo.add_argument("--sharp-edge-angle", type=_angle_below_180, default=30.0, metavar="DEG",
                     help="an edge is sharp where its faces' normals turn by more than this, deg "
                          "(default 30)")
    geo.set_defaults(func=_geometry)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    leading = 0  # global -q / -v flags before the subcommand
    while leading < len(argv) and argv[leading] in ("-q", "--quiet", "--verbose") or (
            leading < len(argv) and argv[leading].startswith("-v") and set(argv[leading][1:]) == {"v"}):
        leading += 1
    if leading < len(argv) and argv[leading] == "bench":
        # The paper benchmark has its own options (see `stocs-pin bench --help`), -q / -v too.
        from .bench import bench_main

        return bench_main(argv[leading + 1:] + argv[:leading])
    args = build_parser().parse_args(argv)
    args.verbose += args.verbose_after
    args.quiet = args.quiet or args.quiet_after
    level = logging.ERROR if args.quiet else (logging.INFO if args.verbose else logging.WARNING)
    logging.basicConfig(level=level, format="%(message)s")
    try:
        return args.func(args)
    except BrokenPipeError:  # e.g. piped into head
        return 0
    except (ValueError, OSError) as exc:
        print(f"stocs-pin: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
