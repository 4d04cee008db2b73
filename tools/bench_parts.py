#!/usr/bin/env python3
"""Contact parts of one environment mesh (``parts = ...``): what they cost, what they change.

1. The convex decomposition (CoACD, uncached) of the built-in fused scene meshes: time,
   pieces, patches, and how far CoACD's hull vertices lie from the real mesh (why the
   patches of the mesh's own faces are the parts, not the hulls).
2. Built-in tasks on a single fused mesh, solved as it is (``parts = "single"``) and with
   ``parts = "convex"``: load time (grid cached; decomposition cached after the first run),
   solve time, outer iterations, QPs, success (the independent check incl. Coal's mesh
   check), steps where an index point is in contact with two parts, and the largest normal
   force carried by a second part at such a point.
3. A task whose plan must push on two parts with one point (``edge_wall_slide``: its file
   has ``parts = "convex"`` and ``sharp_edges = true``), solved with each of the four
   combinations of ``parts`` ("single" / "convex") and ``sharp_edges`` (false / true).

    python tools/bench_parts.py [--tasks box_wall,box_corner] [--meshes wall,corner,shelf]
                                [--threshold 0.05] [--two-surface-tasks edge_wall_slide]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stocs_pin.geometry.mesh import TriangleMesh, load_mesh  # noqa: E402
from stocs_pin.geometry.pointcloud import sample_surface  # noqa: E402
from stocs_pin.geometry.parts import (  # noqa: E402
    PartsOptions,
    convex_decomposition,
    patch_labels,
)
from stocs_pin.stocs import solve_task  # noqa: E402
from stocs_pin.tasks import TASKS_DIR, load_task  # noqa: E402


def decomposition_rows(names, threshold):
    from stocs_pin.geometry.grid import GridSDF, _orient_parts, _weld

    print(f"convex decomposition (CoACD threshold {threshold}, uncached), this machine:")
    print(f"  {'mesh':10s} {'faces':>5s} {'time (s)':>8s} {'pieces':>6s} {'patches':>7s} "
          f"{'hulls out (mm)':>14s}")
    for name in names:
        mesh = load_mesh(REPO / "models" / "environments" / f"{name}.obj")
        v, f = _weld(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
        f, _ = _orient_parts(v, f)
        dec = convex_decomposition(v, f, PartsOptions("convex", threshold), use_cache=False)
        labels = patch_labels(v, f, dec.pieces)
        grid = GridSDF.from_mesh(mesh, 0.005).attach_mesh(mesh.vertices, mesh.faces)
        # How far CoACD's hulls stick out of the real mesh: their surfaces sampled every
        # 2 mm, the largest exact distance outside the mesh (why patches, not hulls).
        hulls = [TriangleMesh(pv, pf) for pv, pf in dec.pieces]
        samples = np.vstack([sample_surface(h, 0.002, seed=0) for h in hulls] + [h.vertices for h in hulls])
        bulge = max(0.0, float(grid.evaluate_exact(samples)[0].max()))
        print(f"  {name:10s} {len(f):5d} {dec.seconds:8.2f} {len(dec.pieces):6d} "
              f"{len(np.unique(labels)):7d} {1e3 * bulge:14.3f}")


def _task_text(task_path: Path) -> str:
    """A built-in task file's text with its relative paths (``"../"``) made absolute, so
    that a variant written elsewhere loads the same meshes."""
    return task_path.read_text().replace('"../', f'"{task_path.parent.parent}/')


def convex_variant(task_path: Path, out: Path, threshold: float) -> Path:
    """The task file with ``parts = "convex"`` added to its mesh environment and paths made
    absolute (written to ``out``)."""
    text = _task_text(task_path)
    lines = text.splitlines()
    idx = [i for i, line in enumerate(lines) if line.strip().startswith("mesh =")
           and 'environments' in line]
    if len(idx) != 1:
        raise SystemExit(f"{task_path.name}: expected one mesh environment, found {len(idx)}")
    lines.insert(idx[0] + 1, f'parts = "convex"\nthreshold = {threshold}')
    out.write_text("\n".join(lines) + "\n")
    return out


def settings_variant(task_path: Path, out: Path, parts: str, sharp_edges: bool) -> Path:
    """The task file (which must say ``parts = "convex"`` and ``sharp_edges = true``) with
    those two settings replaced, paths made absolute (written to ``out``)."""
    text = _task_text(task_path)
    for line in ('parts = "convex"', "sharp_edges = true"):
        if text.count(f"\n{line}") != 1:
            raise SystemExit(f"{task_path.name}: expected one line '{line}'")
    text = text.replace('\nparts = "convex"', f'\nparts = "{parts}"')
    text = text.replace("\nsharp_edges = true", f"\nsharp_edges = {'true' if sharp_edges else 'false'}")
    out.write_text(text)
    return out


def solve_row(label, path):
    t0 = time.perf_counter()
    task = load_task(path)
    load = time.perf_counter() - t0
    result = solve_task(task)
    qps = sum(len(it.qps) for it in result.iterations)
    two, second_force = [], 0.0
    parts = result.contact_parts
    if parts is not None:
        for t, (idx, part, force) in enumerate(zip(result.contact_indices, parts, result.contact_forces)):
            idx, part, force = np.asarray(idx), np.asarray(part), np.asarray(force).reshape(-1, 3)
            _, counts = np.unique(idx, return_counts=True)
            if (counts > 1).any():
                two.append(t)
                # Per shared point, the smaller of its parts' forces (the "second" contact).
                for i in np.unique(idx)[counts > 1]:  # a few points per step
                    f_i = np.linalg.norm(force[idx == i], axis=1)
                    second_force = max(second_force, float(np.sort(f_i)[-2]))
    v = result.verification or {}
    print(f"  {label:30s} {len(task.problem.environment.contact_parts):5d} {load:8.2f} "
          f"{result.time:8.2f} {result.outer_iterations:5d} {qps:4d} {str(result.success):>7s} "
          f"{len(two):9d} {second_force:12.3g} {1e3 * v.get('mesh_penetration', float('nan')):10.4f}  "
          f"{result.status}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="box_wall,box_corner")
    parser.add_argument("--meshes", default="wall,corner,shelf")
    parser.add_argument("--threshold", type=float, default=PartsOptions.threshold)
    parser.add_argument("--two-surface-tasks", default="edge_wall_slide",
                        help="tasks solved with each combination of parts and sharp_edges")
    args = parser.parse_args(argv)
    if args.meshes:
        decomposition_rows([m for m in args.meshes.split(",") if m], args.threshold)
    tasks = [t for t in args.tasks.split(",") if t]
    two_surface = [t for t in args.two_surface_tasks.split(",") if t]
    if tasks or two_surface:
        print("\nsolves (TAMVO+SD+TS, default options), this machine:")
        print(f"  {'task':30s} {'parts':>5s} {'load (s)':>8s} {'solve (s)':>8s} {'outer':>5s} "
              f"{'QPs':>4s} {'success':>7s} {'2-part steps':>9s} {'2nd force (N)':>12s} "
              f"{'mesh pen. (mm)':>10s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in tasks:
            path = TASKS_DIR / f"{name}.toml"
            solve_row(f"{name} single", path)
            solve_row(f"{name} convex", convex_variant(path, Path(tmp) / f"{name}_convex.toml", args.threshold))
        for name in two_surface:
            path = TASKS_DIR / f"{name}.toml"
            for parts in ("single", "convex"):
                for sharp in (False, True):
                    variant = settings_variant(path, Path(tmp) / f"{name}_{parts}_{sharp}.toml", parts, sharp)
                    solve_row(f"{name} {parts}{' +edges' if sharp else ''}", variant)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
