"""Scene contents, offline HTML, plots, the result format /2 and `stocs-pin show` outputs.

The scene is checked through the meshcat commands it records (decoded from msgpack):
what the browser receives is what these tests read.
"""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pinocchio as pin
import pytest
import umsgpack

from stocs_pin.cli import main
from stocs_pin.stocs import StocsResult, solve_task
from stocs_pin.tasks import load_builtin
from stocs_pin.viz import Scene, scene_for_result


@pytest.fixture(scope="module")
def box_push():
    task = load_builtin("box_push")
    result = solve_task(task)
    assert result.success
    return task, result


def _animation(scene) -> dict:
    scene.publish()
    anim = umsgpack.unpackb(scene.window.tree.animation)
    return {a["path"]: {tr["name"]: tr["keys"] for tr in a["clip"]["tracks"]} for a in anim["animations"]}


def _node(scene, *path):
    return scene.window.tree.find(["meshcat", "stocs_pin", *path])


def test_object_track_follows_the_planned_poses(box_push):
    task, result = box_push
    tracks = _animation(scene_for_result(task, result))["/meshcat/stocs_pin/object"]
    times = [k["time"] for k in tracks[".position"]]
    assert times == list(range(len(result.pose_array)))
    positions = np.array([k["value"] for k in tracks[".position"]])
    quats = np.array([k["value"] for k in tracks[".quaternion"]])  # three.js order x, y, z, w
    np.testing.assert_allclose(positions, result.pose_array[:, :3], atol=1e-12)
    dots = np.abs(np.sum(quats * result.pose_array[:, 3:], axis=1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)


def test_index_points_include_the_solvers_own_points(box_push):
    """Index sets refer to the solver's cloud (the task's, then the result's refined points:
    touch points, mesh refinement); the viewer draws a refined point at its place."""
    import copy

    task, result = box_push
    result = copy.deepcopy(result)
    extra = np.array([[0.0, 0.0, -0.03]])  # a point below the cube's bottom face
    result.refined_points = extra
    result.index_history[0][0] = np.array([len(task.points)])  # only that point at step 0
    scene = scene_for_result(task, result, index_iteration=1)
    scene.publish()
    node = _node(scene, "object", "index_points", "step_000")
    geometry = umsgpack.unpackb(node.object)["object"]["geometries"][0]
    drawn = np.frombuffer(geometry["data"]["attributes"]["position"]["array"].data, dtype=np.float32)
    np.testing.assert_allclose(drawn, extra.ravel(), atol=1e-7)  # object frame, moving with it


def test_each_steps_contacts_are_visible_during_that_step_only(box_push):
    task, result = box_push
    scene = scene_for_result(task, result, index_iteration=1)
    anim = _animation(scene)
    n = len(result.pose_array)
    for group in ("contacts/environment", "contacts/robot", "object/index_points"):
        for t in range(n):
            keys = anim[f"/meshcat/stocs_pin/{group}/step_{t:03d}"][".visible"]
            shown = {k["time"]: k["value"] for k in keys}
            visible_at = [s for s in range(n) if shown[max(k for k in shown if k <= s)]]
            assert visible_at == [t], (group, t, shown)
    # Each step's marker points are the active environment contacts of that step.
    for t, (points, forces) in enumerate(result.active_contacts()):
        node = _node(scene, "contacts", "environment", f"step_{t:03d}", "points")
        assert (node.object is not None) == (len(points) > 0)


def test_force_lines_scale_with_force(box_push):
    task, result = box_push
    scene = scene_for_result(task, result)
    lengths, magnitudes = [], []
    for t, (points, forces) in enumerate(result.active_contacts()):
        if not len(points):
            continue
        obj = umsgpack.unpackb(_node(scene, "contacts", "environment", f"step_{t:03d}", "forces").object)
        pos = obj["object"]["geometries"][0]["data"]["attributes"]["position"]
        ends = np.frombuffer(pos["array"].data, dtype=np.float32).reshape(-1, 3)
        np.testing.assert_allclose(ends[0::2], points, atol=1e-6)
        lengths.append(np.linalg.norm(ends[1::2] - ends[0::2], axis=1))
        magnitudes.append(np.linalg.norm(forces, axis=1))
    lengths, magnitudes = np.concatenate(lengths), np.concatenate(magnitudes)
    ratio = lengths / magnitudes
    big = np.argmax(magnitudes)
    # Endpoints are float32 (~3e-8 m at 0.5 m): lines of small forces are checked in length.
    np.testing.assert_allclose(lengths, ratio[big] * magnitudes, rtol=1e-4, atol=1e-6)
    robot_max = np.max(np.linalg.norm(result.robot_forces, axis=2))
    # The largest force of the plan is drawn as long as the object's size.
    assert max(lengths.max(), ratio[big] * robot_max) == pytest.approx(task.problem.body.size, rel=1e-4)


def test_half_space_slab_top_is_the_plane(box_push):
    task, result = box_push
    scene = scene_for_result(task, result)
    node = _node(scene, "environment", "part_0")
    geometry = umsgpack.unpackb(node.object)["object"]["geometries"][0]
    assert geometry["type"] == "BoxGeometry"
    thickness = geometry["depth"]
    matrix = np.array(umsgpack.unpackb(node.transform)["matrix"]).reshape(4, 4).T
    top = matrix[:3, 3] + matrix[:3, :3] @ [0.0, 0.0, thickness / 2]
    assert abs(top[2]) < 1e-12  # the plane z = 0
    # The slab extends under the whole trajectory.
    xy = result.pose_array[:, :2]
    assert np.all(np.abs(xy - matrix[:2, 3]) < geometry["width"] / 2)


def test_html_is_one_self_contained_page(box_push, tmp_path):
    task, result = box_push
    scene = scene_for_result(task, result)
    text = scene.save_html(tmp_path / "plan.html").read_text()
    assert "<script src" not in text and "<link" not in text
    assert "MeshCat.Viewer" in text and "handle_command_bytearray" in text
    blobs = re.findall(r'^"([A-Za-z0-9+/=]+)",?$', text, flags=re.M)
    commands = [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]
    kinds = [c["type"] for c in commands]
    assert kinds[-1] == "set_animation" and kinds.count("set_animation") == 1
    assert sum(c["type"] == "set_object" for c in commands) >= 2 + len(result.pose_array)


def test_robot_drops_into_the_same_animation():
    example_robot_data = pytest.importorskip("example_robot_data")
    robot = example_robot_data.load("panda")
    model, visual = robot.model, robot.visual_model
    pin.seed(0)
    q = np.array([pin.randomConfiguration(model) for _ in range(3)])
    scene = Scene(3, 0.1)
    scene.add_robot(model, visual, q, name="arm")
    anim = _animation(scene)
    data, gdata = model.createData(), pin.GeometryData(visual)
    for t in range(3):
        pin.forwardKinematics(model, data, q[t])
        pin.updateGeometryPlacements(model, data, visual, gdata)
        for i, geom in enumerate(visual.geometryObjects):
            keys = anim[f"/meshcat/stocs_pin/arm/visuals/{geom.name}"][".position"]
            np.testing.assert_allclose(keys[t]["value"], gdata.oMg[i].translation, atol=1e-9)
    with pytest.raises(ValueError, match=r"q must have shape \(3, 9\)"):
        scene.add_robot(model, visual, q[:, :7])


def test_scene_rejects_bad_input(box_push):
    task, result = box_push
    with pytest.raises(ValueError, match="seconds_per_step"):
        Scene(3, 0.0)
    with pytest.raises(ValueError, match="index_iteration must be in 1..1"):
        scene_for_result(task, result, index_iteration=2)
    with pytest.raises(ValueError, match="placements must have 3"):
        Scene(3, 0.1).add_object(result.poses, mesh=task.mesh)


def test_plots_are_written_and_clearance_matches_the_task(box_push, tmp_path):
    pytest.importorskip("matplotlib")
    from stocs_pin.viz.plots import clearance_per_step, write_plots

    task, result = box_push
    paths = write_plots(result, task, tmp_path)
    assert [p.name for p in paths] == ["forces.png", "clearance.png", "index_points.png", "convergence.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    expected = [task.clearance(pose) for pose in result.poses]
    np.testing.assert_allclose(clearance_per_step(result, task), expected, atol=1e-12)


def test_result_v2_round_trip_keeps_provenance_and_qp_logs(box_push, tmp_path):
    task, result = box_push
    result.save(tmp_path / "r")
    back = StocsResult.load(tmp_path / "r.json")
    assert back.provenance == result.provenance
    assert back.provenance.task_name == "box_push" and len(back.provenance.task_digest) == 64
    assert back.provenance.options["oracle"]["kind"] == "TAMVO+SD+TS"
    assert [len(i.qps) for i in back.iterations] == [i.sqp_iterations for i in result.iterations]
    assert back.iterations[0].qps == result.iterations[0].qps
    summary = json.loads((tmp_path / "r.json").read_text())
    assert summary["format"] == "stocs_pin.result/2"


def test_format_1_still_loads(box_push, tmp_path):
    task, result = box_push
    result.save(tmp_path / "r")
    summary = json.loads((tmp_path / "r.json").read_text())
    summary["format"] = "stocs_pin.result/1"
    del summary["provenance"]
    for it in summary["iterations"]:
        del it["qps"]
    (tmp_path / "r.json").write_text(json.dumps(summary))
    old = StocsResult.load(tmp_path / "r")
    assert old.provenance is None and all(not i.qps for i in old.iterations)
    np.testing.assert_array_equal(old.pose_array, result.pose_array)


@pytest.mark.parametrize("damage", ["truncated npz", "truncated json", "missing key", "missing array"])
def test_corrupt_results_are_exit_code_2_naming_the_file(box_push, tmp_path, capsys, damage):
    task, result = box_push
    npz, js = result.save(tmp_path / "r")
    if damage == "truncated npz":
        npz.write_bytes(npz.read_bytes()[:2000])
    elif damage == "truncated json":
        js.write_text(js.read_text()[:300])
    elif damage == "missing key":
        summary = json.loads(js.read_text())
        del summary["penetration"]
        js.write_text(json.dumps(summary))
    else:
        with np.load(npz) as data:
            arrays = {k: data[k] for k in data.files if k != "twists"}
        np.savez(npz, **arrays)
    with pytest.raises(ValueError, match=r"r\.(npz|json)"):
        StocsResult.load(tmp_path / "r")
    assert main(["show", str(js)]) == 2
    assert "r." in capsys.readouterr().err


def test_show_writes_html_and_plots(box_push, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    task, result = box_push
    result.save(tmp_path / "box_push")
    out_html = tmp_path / "out.html"
    assert main(["show", str(tmp_path / "box_push.json"), "--html", str(out_html), "--plots",
                 str(tmp_path / "plots"), "--index-points", "1"]) == 0
    assert out_html.stat().st_size > 500_000  # meshcat's viewer is inlined
    assert len(list((tmp_path / "plots").glob("*.png"))) == 4
    assert "provenance  task box_push" in capsys.readouterr().out
    # Another task than the one solved is refused, naming both digests.
    assert main(["show", str(tmp_path / "box_push.json"), "--html", str(out_html), "--task", "box_pivot"]) == 2
    assert "differs from the one solved" in capsys.readouterr().err


def test_solve_calls_the_progress_hook_once_per_outer_iteration():
    task = load_builtin("box_push")
    calls = []
    result = solve_task(task, progress=lambda log, cap: calls.append((log.iteration, cap)))
    assert calls == [(k, 20) for k in range(1, result.outer_iterations + 1)]


def test_progress_bars_only_on_a_terminal(monkeypatch):
    import io

    from stocs_pin import progress

    monkeypatch.delenv("STOCS_PIN_PROGRESS", raising=False)
    assert not progress.on_terminal(io.StringIO())
    monkeypatch.setattr("sys.stderr", io.StringIO())
    assert progress.bar(10).disable
    monkeypatch.setenv("STOCS_PIN_PROGRESS", "1")
    assert progress.on_terminal(io.StringIO())


def test_task_without_environment_parts_draws_its_primitives(box_push):
    import dataclasses

    task, result = box_push
    bare = dataclasses.replace(task, environment_parts=())
    scene = scene_for_result(bare, result)
    geometry = umsgpack.unpackb(_node(scene, "environment", "part_0").object)["object"]["geometries"][0]
    assert geometry["type"] == "BoxGeometry"  # the half-space slab


def test_live_scene_reaches_the_meshcat_server(box_push):
    """`show --open`: the same commands go to a real meshcat server, which serves them."""
    task, result = box_push
    scene = scene_for_result(task, result, live=True)
    try:
        scene.publish()
        assert scene.url().startswith("http://127.0.0.1:")
        served = scene.window.live.get_scene()  # the server's own static page of its scene tree
        recorded = scene.html()
        n_served = served.count("data:application/octet-binary;base64,")
        n_recorded = len(re.findall(r'^"([A-Za-z0-9+/=]+)",?$', recorded, flags=re.M))
        assert n_served == n_recorded > 20
    finally:
        scene.close()
    assert scene.window.live.server_proc.poll() is not None


def test_meshes_are_drawn_faceted_so_creases_and_edges_shade():
    """Meshes (the object's here; environment meshes go through the same helper) reach the viewer with three vertices of their own
    per face (three.js then shades each face with its normal; shared vertices would blend a
    floor and a wall into one smooth surface), at the mesh's own corners."""
    from stocs_pin.geometry import shapes

    box = shapes.box((0.05, 0.05, 0.05))
    scene = Scene(n_steps=1, seconds_per_step=0.1)
    scene.add_object([pin.SE3.Identity()], mesh=box)
    geometry = umsgpack.unpackb(_node(scene, "object", "mesh").object)["object"]["geometries"][0]
    # Typed arrays travel as msgpack extensions (their bytes in .data).
    position = np.frombuffer(geometry["data"]["attributes"]["position"]["array"].data, dtype=np.float32)
    position = position.reshape(-1, 3)
    index = np.frombuffer(geometry["data"]["index"]["array"].data, dtype=np.uint32)
    assert len(position) == 3 * box.n_faces and np.array_equal(np.sort(index), np.arange(3 * box.n_faces))
    np.testing.assert_allclose(position[index].reshape(-1, 3, 3), box.triangles, atol=1e-7)
