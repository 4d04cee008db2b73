"""The offline HTML plays in a real browser (headless Chromium, WebGL on SwiftShader).

A solved built-in task is exported, rendered paused at the first and the last step, and
the screenshots are checked: the canvas is not blank, the object is where the camera
model projects its planned position at both times, and the two frames differ there and
not in the sky. Network access is refused, so rendering proves the page self-contained.

Outside CI (CI unset) the test skips when Chromium is missing; with CI set it must run
(`.ci/run` installs Debian's chromium).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from stocs_pin.stocs import solve_task
from stocs_pin.tasks import load_builtin
from stocs_pin.viz import scene_for_result
from stocs_pin.viz.browser import CameraView, find_chromium, screenshot

SIZE = (800, 600)


@pytest.fixture(scope="module")
def chromium():
    path = find_chromium()
    if path is None:
        if os.environ.get("CI"):
            pytest.fail("CI is set but chromium is missing: .ci/run must apt-get install chromium")
        pytest.skip("chromium not installed: apt-get update && apt-get install -y chromium")
    return path


def _blueness(img: np.ndarray) -> np.ndarray:
    """Pixels coloured like the object (blue well above red), as a mask."""
    r, g, b = (img[..., k].astype(float) for k in range(3))
    return (b - r > 45) & (b - g > 20)


def _redness(img: np.ndarray) -> np.ndarray:
    """Pixels of the robot's force lines (pure red, not seen through the blue object)."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return (r > 150) & (g < 90) & (b < 90)


def test_exported_plan_renders_and_moves(chromium, tmp_path):
    from PIL import Image

    task = load_builtin("box_push")
    result = solve_task(task)
    assert result.success
    scene = scene_for_result(task, result)
    html = scene.save_html(tmp_path / "plan.html")
    camera = CameraView(scene.camera_target, scene.camera_offset, SIZE)
    first, last = 0, len(result.pose_array) - 1
    images, centres = {}, {}
    for t in (first, last):
        png = screenshot(html, scene.time_of_step(t), tmp_path / f"t{t}.png", SIZE, chromium=chromium)
        images[t] = np.asarray(Image.open(png).convert("RGB"))
        centres[t] = camera.pixel(result.pose_array[t, :3])
    assert images[first].shape == (SIZE[1], SIZE[0], 3)

    for t, img in images.items():
        # Not blank: a real picture has spread and many colours.
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 100, f"step {t} looks blank"
    half_size = 0.5 * float(np.max(task.mesh.extents))
    for t, img in images.items():
        (u, v), depth = centres[t]
        assert 0 <= u < SIZE[0] and 0 <= v < SIZE[1], f"step {t}: object projects outside the view at {u, v}"
        r = max(3, int(0.6 * camera.radius_px(half_size, depth)))
        window = (slice(int(v) - r, int(v) + r), slice(int(u) - r, int(u) + r))
        other = last if t == first else first
        # The object is in view where the camera puts it, and absent there in the other frame.
        assert _blueness(img[window]).mean() > 0.5, f"step {t}: object not found at its projected position"
        assert _blueness(images[other][window]).mean() < 0.2, f"step {other}: object still at step {t}'s place"
        diff = np.abs(img[window].astype(float) - images[other][window].astype(float)).mean()
        assert diff > 20, f"frames differ by only {diff:.1f} levels where the object moved"
    # The robot's force lines (red) are drawn to scale: the plan's robot force at the last
    # step is several times that at the first, and so is the length of red line in view.
    force = np.linalg.norm(result.robot_forces.sum(axis=1), axis=1)
    assert force[last] > 3 * force[first]
    red = {t: int(_redness(img).sum()) for t, img in images.items()}
    assert red[last] > 15 and red[first] < red[last] / 2, red
    # Nothing else moved: the sky band (top rows, left of meshcat's controls) is identical.
    sky = (slice(30, 120), slice(0, 400))
    assert np.abs(images[first][sky].astype(float) - images[last][sky].astype(float)).max() <= 2
