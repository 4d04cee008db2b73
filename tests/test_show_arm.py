"""The arm in the viewer: :meth:`Scene.add_arm_plan` and ``stocs-pin show RESULT --html``
drawing the arm plan saved next to the result (or given by ``--arm``).

Checked through the meshcat commands the page carries (decoded from its base64 msgpack):
every Panda link's key frames are the world placements that forward kinematics of the
plan's joint path gives at the plan's base, recomputed here with Pinocchio.
"""

from __future__ import annotations

import base64
import re

import numpy as np
import pinocchio as pin
import pytest
import umsgpack

from stocs_pin.cli import main
from stocs_pin.robot import Arm, map_to_robot, plan_mismatch
from stocs_pin.sqp import PAPER_SCHOLTES, SQPOptions
from stocs_pin.stocs import solve_task, stocs_options_for
from stocs_pin.tasks import load_builtin
from stocs_pin.viz import scene_for_result
from stocs_pin.viz.browser import CameraView


@pytest.fixture(scope="module")
def panda():
    return Arm.load("panda")


@pytest.fixture(scope="module")
def mapped(panda):
    """box_push and box_pivot solved and mapped onto the Panda at their files' bases."""
    out = {}
    for name in ("box_push", "box_pivot"):
        task = load_builtin(name)
        # About the arm, not contact quality: the loose relaxation (issue 12: the default
        # homotopy does not reach true contact on box_pivot yet).
        result = solve_task(task, stocs_options_for(
            task, sqp=SQPOptions(scholtes=PAPER_SCHOLTES), loaded_gap_tolerance=float("inf")))
        assert result.success, result.message
        plan = map_to_robot(result, task, panda)
        assert plan.ok, plan.message
        out[name] = (task, result, plan)
    return out


def _page_commands(html: str) -> list[dict]:
    blobs = re.findall(r'^"([A-Za-z0-9+/=]+)",?$', html, flags=re.M)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


def _arm_tracks(commands) -> dict:
    anim = [c for c in commands if c["type"] == "set_animation"][-1]
    return {a["path"]: {tr["name"]: tr["keys"] for tr in a["clip"]["tracks"]}
            for a in anim["animations"] if "/stocs_pin/arm/" in a["path"]}


def _check_arm_keyframes(tracks, panda, plan):
    """Each visual geometry's key frame t sits at plan.base * (FK of plan.q[t])."""
    model, data = panda.model, panda.data
    visual = panda.visual_model
    gdata = pin.GeometryData(visual)
    assert len(tracks) == len(visual.geometryObjects)
    for t, q in enumerate(plan.q):
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, visual, gdata)
        for i, geom in enumerate(visual.geometryObjects):
            keys = tracks[f"/meshcat/stocs_pin/arm/visuals/{geom.name}"]
            oMg = plan.base * gdata.oMg[i]
            np.testing.assert_allclose(keys[".position"][t]["value"], oMg.translation, atol=1e-9)
            quat = pin.Quaternion(oMg.rotation).coeffs()  # x, y, z, w like three.js
            assert abs(abs(np.dot(keys[".quaternion"][t]["value"], quat)) - 1.0) < 1e-9


def test_add_arm_plan_animates_the_links_at_the_plan_base(panda, mapped):
    task, result, plan = mapped["box_push"]
    scene = scene_for_result(task, result)
    scene.add_arm_plan(plan, panda)
    _check_arm_keyframes(_arm_tracks(_page_commands(scene.html())), panda, plan)
    # The camera now frames the arm (every joint origin at every step) and the object.
    camera = CameraView(scene.camera_target, scene.camera_offset, (800, 600))
    for q in plan.q:
        pin.forwardKinematics(panda.model, panda.data, q)
        for j in range(1, panda.model.njoints):
            (u, v), depth = camera.pixel(plan.base * panda.data.oMi[j].translation)
            assert depth > 0 and 0 <= u < 800 and 0 <= v < 600, (j, u, v)
    for p in result.pose_array[:, :3]:
        (u, v), depth = camera.pixel(p)
        assert depth > 0 and 0 <= u < 800 and 0 <= v < 600


def test_add_arm_plan_rejects_another_robot(mapped):
    task, result, plan = mapped["box_push"]
    scene = scene_for_result(task, result)
    with pytest.raises(ValueError, match="for robot 'panda'.*not 'ur5'"):
        scene.add_arm_plan(plan, Arm.load("ur5"))


def test_plan_mismatch_tells_plans_of_other_results_apart(mapped):
    _, push_result, push_plan = mapped["box_push"]
    _, pivot_result, pivot_plan = mapped["box_pivot"]
    assert plan_mismatch(push_plan, push_result) is None
    assert plan_mismatch(pivot_plan, pivot_result) is None
    assert "maps another result" in plan_mismatch(push_plan, pivot_result)
    assert "maps another result" in plan_mismatch(pivot_plan, push_result)


def test_show_draws_the_arm_plan_saved_next_to_the_result(panda, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["solve", "box_push", "--robot", "panda", "--out", str(out)]) == 0
    assert (out / "box_push_arm.npz").is_file() and (out / "box_push_arm.json").is_file()
    from stocs_pin.robot import ArmPlan

    plan = ArmPlan.load(out / "box_push_arm")
    capsys.readouterr()
    assert main(["show", str(out / "box_push.json"), "--html", str(tmp_path / "a.html")]) == 0
    assert "arm         panda from" in capsys.readouterr().out
    tracks = _arm_tracks(_page_commands((tmp_path / "a.html").read_text()))
    _check_arm_keyframes(tracks, panda, plan)
    # --no-arm leaves it out; the page is otherwise the same plan.
    assert main(["show", str(out / "box_push"), "--html", str(tmp_path / "b.html"), "--no-arm"]) == 0
    assert _arm_tracks(_page_commands((tmp_path / "b.html").read_text())) == {}


def test_show_refuses_an_arm_plan_of_another_result(mapped, tmp_path, capsys):
    _, push_result, push_plan = mapped["box_push"]
    _, pivot_result, _ = mapped["box_pivot"]
    push_plan.save(tmp_path / "push_arm")
    pivot_result.save(tmp_path / "box_pivot")
    # Explicit: an error (exit 2) naming the file.
    code = main(["show", str(tmp_path / "box_pivot"), "--html", str(tmp_path / "x.html"),
                 "--arm", str(tmp_path / "push_arm")])
    assert code == 2
    assert "push_arm: its tool targets do not move with" in capsys.readouterr().err
    # Found next to the result: a note, and the page is written without the arm.
    push_plan.save(tmp_path / "box_pivot_arm")
    assert main(["show", str(tmp_path / "box_pivot"), "--html", str(tmp_path / "y.html")]) == 0
    assert "arm         not drawn: arm plan" in capsys.readouterr().out
    assert _arm_tracks(_page_commands((tmp_path / "y.html").read_text())) == {}
    # A missing explicit plan is a clear error too.
    assert main(["show", str(tmp_path / "box_pivot"), "--html", str(tmp_path / "z.html"),
                 "--arm", str(tmp_path / "nope")]) == 2
    assert "nope.npz does not exist" in capsys.readouterr().err
