#!/usr/bin/env python3
"""The README's picture of the Panda pushing the box: box_push solved, mapped onto the
Panda at the task file's base, drawn by ``Scene.add_arm_plan`` and rendered in headless
Chromium at the last step (Debian ``chromium``), written as a small PNG.

    python tools/readme_arm_image.py [--out docs/images/box_push_panda.png] [--size 640x400]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from stocs_pin.robot import Arm, map_to_robot
from stocs_pin.stocs import solve_task
from stocs_pin.tasks import load_builtin
from stocs_pin.viz import scene_for_result
from stocs_pin.viz.browser import screenshot


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images/box_push_panda.png"))
    parser.add_argument("--size", default="640x400", help="W x H pixels")
    parser.add_argument("--step", type=int, default=None, help="time step shown (default: the last)")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    task = load_builtin("box_push")
    result = solve_task(task)
    arm = Arm.load("panda")
    plan = map_to_robot(result, task, arm)
    print(plan.message)
    scene = scene_for_result(task, result)
    scene.add_arm_plan(plan, arm)
    step = len(result.pose_array) - 1 if args.step is None else args.step
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        html = scene.save_html(Path(tmp) / "arm.html")
        png = screenshot(html, scene.time_of_step(step), Path(tmp) / "arm.png", (width, height))
        # A palette PNG keeps the README image small (the picture has few colours).
        image = Image.open(png).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        image.save(args.out, optimize=True)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} kB, {width}x{height}, step {step})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
