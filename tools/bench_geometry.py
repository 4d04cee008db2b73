"""Benchmark of the geometry layer: SDF throughput, the closest-point query, grid baking.

Usage::

    python tools/bench_geometry.py [--models ../shared/models/paper] [--repeat 7] [--check]

Prints
- SDF evaluations per second (primitives and a baked grid), distance only and with the
  gradient;
- the STOCS oracle sweep: closest/deepest point of a 67,359-point cloud over 143 poses
  (11 time steps x 13 = the pose and its 12 +-1 cm / +-0.01 rad tangent perturbations),
  in ms (best of ``--repeat``), against brute force (every point at every pose) with the
  ratio, and a check that both give the same answers. Targets: < 50 ms;
- grid baking time of the paper's sofa (5 mm) and fractal ("Curve", scaled 0.05, 5 mm)
  environments (target < 30 s), with ``--check`` also the distance error of 1,500 random
  nodes against brute force over all triangles.

The cloud is a **stand-in** for the paper's koala (67,359 points; mesh not available): a
dense scan-like blob (``shapes.blob``) of the same size class and point count.
The benchmark meshes are read in place from ``--models`` (read-only; never copied).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# Run from a checkout without installing: import this repository's stocs_pin.
sys.path.insert(0, str(ROOT))

import pinocchio as pin

from stocs_pin.geometry import shapes
from stocs_pin.geometry.grid import GridSDF, _cap_holes, _Triangles, _weld
from stocs_pin.geometry.mesh import load_mesh
from stocs_pin.geometry.pointcloud import sample_surface
from stocs_pin.geometry.query import ClosestPointQuery, brute_force_closest
from stocs_pin.geometry.sdf import Box, Capsule, HalfSpace, Sphere, Union

KOALA_POINTS = 67_359


def best_of(fn, repeat: int) -> float:
    """Best wall time of ``repeat`` calls, seconds (the machine is shared: take the min)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def bench_sdfs(grid: GridSDF, repeat: int) -> None:
    print("\n== SDF throughput (1,000,000 random points) ==")
    rng = np.random.default_rng(0)
    lo, hi = grid.bounds
    pts = lo + rng.random((1_000_000, 3)) * (hi - lo)
    cases = {
        "HalfSpace": HalfSpace(),
        "Box": Box(
            pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.array([0.5, 0.5, 0.0])), [0.3, 0.2, 0.1]
        ),
        "Sphere": Sphere([0.5, 0.5, 0.0], 0.2),
        "Capsule": Capsule([0.2, 0.2, 0.0], [0.8, 0.7, 0.1], 0.05),
        "Union(Box, Sphere, Capsule)": Union(
            [
                Box(pin.SE3.Identity(), [0.3, 0.2, 0.1]),
                Sphere([0.5, 0.5, 0.0], 0.2),
                Capsule([0, 0, 0], [1, 1, 0], 0.05),
            ]
        ),
        f"GridSDF fractal {grid.shape}": grid,
    }
    print(f"{'sdf':42s} {'distance [M/s]':>15s} {'evaluate [M/s]':>15s}")
    for name, sdf in cases.items():
        t_d = best_of(lambda sdf=sdf: sdf.distance(pts), repeat)
        t_e = best_of(lambda sdf=sdf: sdf.evaluate(pts), repeat)
        print(f"{name:42s} {len(pts) / t_d / 1e6:15.1f} {len(pts) / t_e / 1e6:15.1f}")


def sweep_poses(rng: np.random.Generator, centres: np.ndarray) -> list[pin.SE3]:
    """11 base poses at ``centres`` (random orientations) and their 12 SD perturbations."""
    poses = []
    for c in centres:
        X = pin.SE3(pin.exp3(rng.normal(size=3)), c)
        poses.append(X)
        for i in range(6):
            for sgn in (-1.0, 1.0):
                v = np.zeros(6)
                v[i] = sgn * 1e-2
                poses.append(X * pin.exp6(v))
    return poses


def settle(query: ClosestPointQuery, pose: pin.SE3, target: float) -> pin.SE3:
    """Shift ``pose`` along z so that its deepest point sits at ``phi = target``."""
    X = pin.SE3(pose)
    for _ in range(30):  # secant-free fixed point: phi is ~1-Lipschitz in the z shift
        phi = float(query.query(X).phi[0])
        if abs(phi - target) < 1e-5:
            break
        X.translation = X.translation + np.array([0.0, 0.0, target - phi])
    return X


def bench_query(grid: GridSDF, repeat: int) -> None:
    print("\n== Closest/deepest-point query (STOCS oracle sweep) ==")
    blob = shapes.blob(radius=0.1, subdivisions=5)
    cloud = sample_surface(blob, 0.002, seed=0, count=KOALA_POINTS)
    ext = cloud.max(axis=0) - cloud.min(axis=0)
    print(
        f"cloud: {len(cloud)} points on a scan-like blob, {ext[0]:.3f} x {ext[1]:.3f} x {ext[2]:.3f} m "
        "(stand-in for the paper's koala: mesh not available)"
    )
    rng = np.random.default_rng(1)
    centres = np.stack([np.linspace(0.25, 0.75, 11), np.full(11, 0.5), np.zeros(11)], axis=1)
    for name, sdf in (("HalfSpace z = 0 (plane)", HalfSpace()), ("GridSDF fractal, 5 mm", grid)):
        t0 = time.perf_counter()
        query = ClosestPointQuery(cloud, sdf)
        t_build = time.perf_counter() - t0
        poses = sweep_poses(rng, centres)
        # Put every base pose in light penetration (1-4 mm deep) so that the sweep looks
        # like an oracle call mid-solve; the 12 perturbations then straddle contact.
        for k in range(0, len(poses), 13):
            base = settle(query, poses[k], -0.001 - 0.003 * rng.random())
            dX = poses[k].inverse()
            for j in range(13):
                poses[k + j] = base * (dX * poses[k + j])
        t_query = best_of(lambda q=query, p=poses: q.query(p), repeat)
        result = query.query(poses)
        t_brute = best_of(
            lambda s=sdf, p=poses: brute_force_closest(cloud, s, p), max(1, repeat // 3)
        )
        brute = brute_force_closest(cloud, sdf, poses)
        same = bool(
            np.array_equal(result.phi, brute.phi) and np.array_equal(result.index, brute.index)
        )
        n_brute = len(poses) * len(cloud)
        print(
            f"{name}: {len(poses)} poses x {len(cloud)} points; build {t_build * 1e3:.0f} ms; "
            f"query {t_query * 1e3:.1f} ms (target < 50 ms); brute force {t_brute * 1e3:.0f} ms "
            f"= {t_brute / t_query:.0f}x slower; SDF evaluations {result.n_evaluated} = "
            f"{100 * result.n_evaluated / n_brute:.2f}% of {n_brute}; identical to brute force: {same}; "
            f"phi range [{result.phi.min() * 1e3:.2f}, {result.phi.max() * 1e3:.2f}] mm"
        )
        t_below = best_of(lambda q=query, p=poses: q.points_below(p, 1e-2), repeat)
        below = query.points_below(poses, 1e-2)
        print(
            f"    points_below(d_max = 1 cm): {t_below * 1e3:.1f} ms, {len(below.phi)} hits "
            f"({below.counts.min()}-{below.counts.max()} per pose)"
        )


def bake(models: Path, rel: str, transform, check: bool) -> GridSDF:
    path = models / rel
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        grid = GridSDF.from_mesh(path, 0.005, transform, use_cache=False)
    seconds = time.perf_counter() - t0
    info = grid.info
    print(
        f"{rel} at 5 mm{'' if transform is None else f' (scale {transform[0]})'}: {seconds:.1f} s "
        f"(target < 30 s); grid {grid.shape} = {int(np.prod(grid.shape)):,} nodes; watertight "
        f"{info.watertight}, holes capped {info.capped_holes}, parts flipped {info.flipped_parts}; "
        f"Lipschitz bound {grid.lipschitz:.3f}"
    )
    for w in caught:
        print(f"    warning: {w.message}")
    if check:
        mesh = load_mesh(path, 1.0 if transform is None else transform[0])
        # Compare with the surface that was baked: welded, and holes capped if open.
        V, F = _weld(np.asarray(mesh.vertices), np.asarray(mesh.faces))
        if info.capped_holes:
            V, F, _ = _cap_holes(V, F)
        tris = _Triangles(V[F])
        rng = np.random.default_rng(2)
        nodes = rng.choice(int(np.prod(grid.shape)), 1500, replace=False)
        P = grid.node_positions()[nodes]
        exact = np.array(
            [
                np.sqrt(
                    tris.distance_squared(
                        np.repeat(p[:, None], tris.count, 1), np.arange(tris.count)
                    ).min()
                )
                for p in P
            ]
        )
        err = np.abs(np.abs(grid.values.reshape(-1)[nodes]) - exact)
        band = exact <= info.band
        print(
            f"    |phi| vs brute force at 1500 random nodes (distance to the baked surface): "
            f"band max {err[band].max() if band.any() else 0:.2e} m, beyond max {err[~band].max() if (~band).any() else 0:.2e} m, "
            f"mean {err.mean():.2e} m"
        )
    return grid


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--models", type=Path, default=ROOT.parent / "shared" / "models" / "paper")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--check", action="store_true", help="brute-force check of baked nodes")
    args = parser.parse_args(argv)
    env = args.models / "environments"
    if not env.is_dir():
        print(f"benchmark models not found at '{args.models}' (use --models)", file=sys.stderr)
        return 2
    print("== Grid baking (no cache) ==")
    bake(args.models, "environments/sofa/model.obj", None, args.check)
    fractal = bake(args.models, "environments/fractal/fractal.stl", (0.05, np.zeros(3)), args.check)
    bench_sdfs(fractal, args.repeat)
    bench_query(fractal, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
