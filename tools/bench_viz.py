#!/usr/bin/env python3
"""Cost of seeing a plan: scene build, offline HTML export and its size, the four plots,
and (with --browser) one headless-Chromium screenshot, per built-in task.

    python tools/bench_viz.py [--tasks box_push,blob_pivot] [--browser]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from stocs_pin.stocs import solve_task
from stocs_pin.tasks import builtin_tasks, load_builtin
from stocs_pin.viz import scene_for_result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(builtin_tasks()), help="comma-separated built-in tasks")
    parser.add_argument("--browser", action="store_true", help="also time one Chromium screenshot")
    args = parser.parse_args(argv)
    try:
        from stocs_pin.viz.plots import write_plots
    except ImportError:
        write_plots = None
    print(f"{'task':14s} {'points':>7s} {'solve s':>8s} {'scene s':>8s} {'html s':>7s} {'html MB':>8s} "
          f"{'plots s':>8s} {'shot s':>7s}")
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.tasks.split(","):
            task = load_builtin(name)
            t0 = time.perf_counter()
            result = solve_task(task)
            t_solve = time.perf_counter() - t0
            t0 = time.perf_counter()
            scene = scene_for_result(task, result, index_iteration=1)
            t_scene = time.perf_counter() - t0
            t0 = time.perf_counter()
            html = scene.save_html(Path(tmp) / f"{name}.html")
            t_html = time.perf_counter() - t0
            t_plots = float("nan")
            if write_plots is not None:
                t0 = time.perf_counter()
                write_plots(result, task, Path(tmp) / name)
                t_plots = time.perf_counter() - t0
            t_shot = float("nan")
            if args.browser:
                from stocs_pin.viz.browser import screenshot

                t0 = time.perf_counter()
                screenshot(html, scene.duration / 2, Path(tmp) / f"{name}.png")
                t_shot = time.perf_counter() - t0
            print(f"{name:14s} {task.n_points:7d} {t_solve:8.2f} {t_scene:8.3f} {t_html:7.3f} "
                  f"{html.stat().st_size / 1e6:8.2f} {t_plots:8.2f} {t_shot:7.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
