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
    # The robot's force lines (red, drawn on the robot's side of the contact) are to scale:
    # of the two frames, the one whose robot forces are longer in total shows more red.
    # The plan's own forces at the two steps may be alike, so they are rescaled (a rendering
    # test: the physics is tested elsewhere): the last step's largest robot force becomes the
    # plan's largest force (drawn one object size long), the first step's a quarter of it.
    largest = max(float(np.linalg.norm(f, axis=1).max()) for f in list(result.contact_forces) + list(result.robot_forces)
                  if len(f))
    for t, share in ((last, 1.0), (first, 0.25)):
        result.robot_forces[t] *= share * largest / np.linalg.norm(result.robot_forces[t], axis=1).max()
    scene = scene_for_result(task, result)
    html = scene.save_html(tmp_path / "scaled.html")
    red = {}
    for t in (first, last):
        png = screenshot(html, scene.time_of_step(t), tmp_path / f"s{t}.png", SIZE, chromium=chromium)
        red[t] = int(_redness(np.asarray(Image.open(png).convert("RGB"))).sum())
    assert red[last] > 15 and red[first] < red[last] / 2, red
    # Nothing else moved: the sky band (top rows, left of meshcat's controls) is identical.
    sky = (slice(30, 120), slice(0, 400))
    assert np.abs(images[first][sky].astype(float) - images[last][sky].astype(float)).max() <= 2


def test_page_with_the_arm_shows_it_where_forward_kinematics_puts_it(chromium, tmp_path):
    """The Panda mapped from box_push, drawn by Scene.add_arm_plan: against the same page
    with the arm's node hidden, the pixels change along the arm's projected skeleton
    (base, joint origins, tool frame by Pinocchio FK at the plan's base) and nowhere far
    from it; the pushed box stays in view."""
    from PIL import Image

    import pinocchio as pin
    from scipy.spatial import cKDTree

    from stocs_pin.robot import Arm, map_to_robot

    task = load_builtin("box_push")
    result = solve_task(task)
    assert result.success
    arm = Arm.load("panda")
    plan = map_to_robot(result, task, arm)
    assert plan.ok, plan.message
    with_arm = scene_for_result(task, result)
    with_arm.add_arm_plan(plan, arm)
    # The same page with the arm's node hidden: same camera, same (wider) table slab.
    without = scene_for_result(task, result)
    without.add_arm_plan(plan, arm)
    without.root["arm"].set_property("visible", False)
    t = len(result.pose_array) - 1
    images = {}
    for key, scene in (("arm", with_arm), ("none", without)):
        html = scene.save_html(tmp_path / f"{key}.html")
        png = screenshot(html, scene.time_of_step(t), tmp_path / f"{key}.png", SIZE, chromium=chromium)
        images[key] = np.asarray(Image.open(png).convert("RGB"))
    for key, img in images.items():
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 100, f"{key} looks blank"
    camera = CameraView(with_arm.camera_target, with_arm.camera_offset, SIZE)
    model, data = arm.model, arm.data
    pin.framesForwardKinematics(model, data, plan.q[t])
    skeleton = [plan.base.translation]
    skeleton += [plan.base * data.oMi[j].translation for j in range(1, model.njoints)]
    skeleton.append(plan.base * data.oMf[arm.tool_frame_id].translation)
    uv = np.array([camera.pixel(p)[0] for p in skeleton])
    assert np.all((uv >= 0) & (uv < SIZE)), f"the arm projects outside the view: {uv.round()}"
    samples = np.concatenate([np.linspace(uv[i], uv[i + 1], 20) for i in range(len(uv) - 1)])
    changed = np.abs(images["arm"].astype(int) - images["none"].astype(int)).max(axis=2) > 30
    v, u = np.mgrid[0 : SIZE[1], 0 : SIZE[0]]
    dist = cKDTree(samples).query(np.column_stack([u.ravel(), v.ravel()]))[0].reshape(u.shape)
    near = changed[dist < 20].mean()
    far = changed[dist > 120].mean()
    hit = np.mean([changed[int(b) - 5 : int(b) + 5, int(a) - 5 : int(a) + 5].mean() > 0.5 for a, b in samples])
    assert near > 0.6 and hit > 0.8, f"the arm is not drawn along its skeleton ({near:.2f} near, {hit:.2f} hit)"
    assert far < 1e-3, f"pixels changed {far:.4f} far from the arm's skeleton"
    # The box is still seen where the camera puts it (not hidden by the hand).
    (a, b), depth = camera.pixel(result.pose_array[t, :3])
    r = max(3, int(0.5 * camera.radius_px(0.5 * float(np.max(task.mesh.extents)), depth)))
    window = (slice(int(b) - r, int(b) + r), slice(int(a) - r, int(a) + r))
    blue = _blueness(images["arm"][window]).mean()
    assert blue > 0.3, f"the box is hidden in the page with the arm ({blue:.2f} of its window blue)"
