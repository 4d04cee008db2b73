"""Write the built-in procedural models to models/objects and models/environments.

Usage: ``python tools/make_models.py [--out models]``. The output is deterministic (the
same bytes on every run), so the committed files can be checked with ``--check``, which
regenerates in memory and fails if anything differs. Also writes ``models/README.md``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stocs_pin.geometry import shapes
from stocs_pin.geometry.mass import mass_properties
from stocs_pin.geometry.mesh import TriangleMesh, save_obj

#: Hard cap on any committed model file.
MAX_FILE_BYTES = 2 * 1024 * 1024


@dataclass(frozen=True)
class ModelSpec:
    relative_path: str
    make: Callable[[], TriangleMesh]
    call: str  # the generator call, as written in the README
    description: str


MODELS: tuple[ModelSpec, ...] = (
    ModelSpec("objects/box.obj", lambda: shapes.box((0.05, 0.05, 0.05)),
              "box((0.05, 0.05, 0.05))", "5 cm cube centred at the origin (the paper's box size)"),
    ModelSpec("objects/sphere.obj", lambda: shapes.icosphere(0.05, 4),
              "icosphere(0.05, 4)", "sphere of radius 5 cm centred at the origin"),
    ModelSpec("objects/cylinder.obj", lambda: shapes.cylinder(0.03, 0.1, 48),
              "cylinder(0.03, 0.1, 48)", "can-like cylinder, base on z = 0"),
    ModelSpec("objects/bottle.obj", lambda: shapes.bottle(0.035, 0.2, 48),
              "bottle(0.035, 0.2, 48)", "bottle with shoulder and neck, base on z = 0"),
    ModelSpec("objects/l_tool.obj", lambda: shapes.l_tool(0.15, 0.06, 0.02, 0.015),
              "l_tool(0.15, 0.06, 0.02, 0.015)", "flat L-shaped tool, base on z = 0"),
    ModelSpec("objects/blob.obj", lambda: shapes.blob(0.07, 5, 0.2, seed=0),
              "blob(0.07, 5, 0.2, seed=0)",
              "irregular scan-like closed surface, stand-in for the paper's koala "
              "(not available); base on z = 0"),
    ModelSpec("objects/basket.obj", lambda: shapes.open_basket((0.36, 0.24, 0.2), 0.005),
              "open_basket((0.36, 0.24, 0.2), 0.005)",
              "thin-walled open basket, stand-in for the paper's basket (not available); "
              "base on z = 0"),
    ModelSpec("objects/flat_box.obj", lambda: shapes.box((0.06, 0.1, 0.02)),
              "box((0.06, 0.1, 0.02))", "flat box (a book) 6 x 10 x 2 cm, centred at the origin"),
    ModelSpec("objects/slanted_box.obj", lambda: shapes.slanted_box((0.05, 0.05, 0.05), 15.0),
              "slanted_box((0.05, 0.05, 0.05), 15.0)",
              "5 cm cube whose +y side leans in by 15 deg: against a wall only its bottom +y edge touches"),
    ModelSpec("environments/plane.obj", lambda: shapes.plane_slab(1.0, 0.25),
              "plane_slab(1.0, 0.25)", "table [0,1]^2 x [-0.25, 0], top at z = 0"),
    ModelSpec("environments/step.obj", lambda: shapes.step(0.03, 0.5),
              "step(0.03, 0.5)", "floor z = 0, 3 cm step up at x = 0.5"),
    ModelSpec("environments/slope.obj", lambda: shapes.slope(15.0, 0.3, 0.7),
              "slope(15.0, 0.3, 0.7)", "floor z = 0, 15 degree ramp from x = 0.3 to 0.7, plateau"),
    ModelSpec("environments/bowl.obj", lambda: shapes.bowl(0.1, resolution=41),
              "bowl(0.1, resolution=41)", "paraboloid dish, z = 0 at the centre, 0.1 mid-side"),
    ModelSpec("environments/curve.obj", lambda: shapes.curve(0.03, 0.5, resolution=41),
              "curve(0.03, 0.5, resolution=41)", "undulating floor z = 0.03 sin(2 pi x / 0.5)"),
    ModelSpec("environments/board.obj", lambda: shapes.cell_union(
                  [0.2, 0.8], [0.3, 0.7], [0.285, 0.3], [[[True]]], source="board"),
              "cell_union([0.2, 0.8], [0.3, 0.7], [0.285, 0.3], [[[True]]])",
              "free 15 mm board 0.6 x 0.4 m, top at z = 0.3 (the board A/B of the mesh-environments issue)"),
    ModelSpec("environments/wall.obj", lambda: shapes.wall(0.6, 0.05, 0.15),
              "wall(0.6, 0.05, 0.15)", "floor z = 0 and a 15 cm wall along x from y = 0.6 (concave edge)"),
    ModelSpec("environments/corner.obj", lambda: shapes.corner(0.7, 0.6, 0.05, 0.15),
              "corner(0.7, 0.6, 0.05, 0.15)",
              "floor and two 15 cm walls (from y = 0.6 and from x = 0.7) meeting in a corner"),
    ModelSpec("environments/shelf.obj", lambda: shapes.shelf(0.3, 0.015, (0.2, 0.8), (0.3, 0.7), 0.02, 0.2),
              "shelf(0.3, 0.015, (0.2, 0.8), (0.3, 0.7), 0.02, 0.2)",
              "free shelf: 15 mm board, top at z = 0.3, back wall from y = 0.7 rising 0.2 m"),
)  # fmt: skip

#: Paper-like resolutions (m) shown in the README, plus the "dense" class of ~70k points.
README_RESOLUTIONS = (0.005, 0.002)
DENSE_POINT_TARGET = 70_000


def _readme(rows: list[tuple[ModelSpec, TriangleMesh, int]]) -> str:
    lines = [
        "# Built-in models",
        "",
        "Generated by `python tools/make_models.py` from `stocs_pin.geometry.shapes`",
        "(deterministic: rerunning gives identical bytes; `--check` verifies the committed",
        "files). Plain OBJ (`v`/`f` lines), metres, faces counter-clockwise seen from outside;",
        "every mesh is watertight with positive volume. Environments have a 1 m x 1 m",
        "footprint [0, 1]^2 and are solid down to z = -0.25.",
        "",
        "Point counts: `sample_surface(mesh, r)` draws round(area / r^2) points. "
        f"`r for {DENSE_POINT_TARGET // 1000}k` is the resolution that gives about "
        f"{DENSE_POINT_TARGET:,} points (the paper's dense koala/basket class).",
        "",
        "| file | generator call | vertices | faces | size | area (m^2) | volume (m^3) "
        "| points @ 5 mm | points @ 2 mm | r for 70k | description |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for spec, mesh, size in rows:
        counts = [max(1, round(mesh.area / r**2)) for r in README_RESOLUTIONS]
        dense_resolution = np.sqrt(mesh.area / DENSE_POINT_TARGET)
        lines.append(
            f"| `{spec.relative_path}` | `{spec.call}` | {mesh.n_vertices} | {mesh.n_faces} | "
            f"{size / 1024:.1f} KiB | {mesh.area:.4g} | {mesh.signed_volume:.4g} | "
            f"{counts[0]:,} | {counts[1]:,} | {dense_resolution * 1000:.2f} mm | "
            f"{spec.description} |"
        )
    lines += [
        "",
        "The paper's own benchmark meshes are not copied here; they are read from the shared",
        "benchmark folder (see its SOURCES.md).",
        "",
    ]
    return "\n".join(lines)


def write_models(out: Path) -> list[Path]:
    """Generate every model into ``out`` and write ``out/README.md``; return the paths."""
    rows = []
    written = []
    for spec in MODELS:
        mesh = spec.make()
        if not mesh.is_watertight() or mass_properties(mesh, density=1.0).volume <= 0:
            raise RuntimeError(f"{spec.relative_path}: generated mesh is not a closed solid")
        path = out / spec.relative_path
        path.parent.mkdir(parents=True, exist_ok=True)
        save_obj(mesh, path, header=f"stocs_pin built-in model: shapes.{spec.call}")
        size = path.stat().st_size
        if size >= MAX_FILE_BYTES:
            raise RuntimeError(f"{path}: {size} bytes exceeds the {MAX_FILE_BYTES} byte limit")
        rows.append((spec, mesh, size))
        written.append(path)
    readme = out / "README.md"
    readme.write_text(_readme(rows), encoding="utf-8")
    written.append(readme)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "models")
    parser.add_argument("--check", action="store_true", help="fail if committed files differ")
    args = parser.parse_args(argv)
    if not args.check:
        for path in write_models(args.out):
            print(f"wrote {path} ({path.stat().st_size} bytes)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = write_models(Path(tmp))
        stale = [
            p.relative_to(tmp) for p in fresh
            if not (args.out / p.relative_to(tmp)).is_file()
            or (args.out / p.relative_to(tmp)).read_bytes() != p.read_bytes()
        ]  # fmt: skip
    for p in stale:
        print(f"out of date: {args.out / p}")
    return 1 if stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
