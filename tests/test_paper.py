"""The paper's task schema (tasks.json) mapped onto our objects, and the Table I/II runner.

Tests on the paper's twelve tasks skip when the shared benchmark models are absent; the
schema and error tests use a tiny tasks.json written to tmp_path and always run.
"""

from __future__ import annotations

import copy
import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

from stocs_pin.bench import bench_main, parse_reference_times
from stocs_pin.geometry import GridSDF, HalfSpace, mass_properties, save_obj, shapes
from stocs_pin.paper import (
    PaperTaskError,
    closest_points_on_mesh,
    load_paper_tasks,
)

PAPER_DIR = Path(
    os.environ.get("STOCS_PAPER_MODELS", Path(__file__).parents[1].parent / "shared/models/paper")
)
STAND_INS = {"plane_koala", "fractal_koala", "shelf_basket"}

needs_paper = pytest.mark.skipif(
    not (PAPER_DIR / "tasks.json").is_file(),
    reason=f"paper models not found at {PAPER_DIR} (set STOCS_PAPER_MODELS)",
)


# --------------------------------------------------------------------------- helpers
def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), written out (no Pinocchio)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def unit_cube_off(path: Path) -> None:
    v = [[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)]
    f = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    lines = ["OFF", "8 6 0"] + [" ".join(map(str, r)) for r in v]
    lines += ["4 " + " ".join(map(str, r)) for r in f]
    path.write_text("\n".join(lines) + "\n")


def tiny_task(mesh="objects/box.obj", env_name="plane", env_mesh="env/cube.off") -> dict:
    """A valid task table of the schema (no paper_table_II): a 4 cm box pushed on the plane."""
    return {
        "environment": {
            "name": env_name, "mesh": env_mesh,
            "transform": {"scale": [1, 1, 0.25], "translation": [0, 0, -0.25]},
            "sdf_grid_resolution": 0.01,
        },
        "object": {
            "name": "box", "mesh": mesh, "scale": [1.0, 1.0, 1.0],
            "point_cloud_resolution": 0.005, "mass": 0.2, "com": None, "inertia": None,
        },
        "task": {
            "kind": "pushing",
            "start": {"quaternion_wxyz": [1, 0, 0, 0], "position": [0.5, 0.5, 0.02]},
            "goal": {"quaternion_wxyz": [0.9238795325, 0, 0, 0.3826834324],
                     "position": [0.5, 0.6, 0.02]},
            "start_relaxation": 0.002, "goal_relaxation": 0.003,
            "robot_contact_points": [[0.0, -0.02, 0.0], [0.01, -0.02, 0.0]],
            "robot_contact_inward_normals": [[0, 1, 0], [0, 2, 0]],
            "position_bounds": [[0, 0, 0], [1, 1, 1]],
            "velocity_bounds": [[-1, -1, -1], [1, 1, 1]],
        },
        "settings": {
            "time_steps_N": 7, "dt": 0.05, "mu_env": 0.5, "mu_robot": 0.8,
            "friction_pyramid_facets": 8, "complementarity_threshold": 1e-4,
            "velocity_complementarity": False, "dynamics": "quasi_static",
            "outer_iterations_max": 9, "force_bounds": [0, 5],
            "oracle": {"active_threshold": 0.02, "uniqueness_threshold": 0.002,
                       "time_smoothing_steps": 2, "spatial_disturbances": [0.01, 0.005]},
        },
    }  # fmt: skip


@pytest.fixture
def tiny_dir(tmp_path) -> Path:
    (tmp_path / "objects").mkdir()
    (tmp_path / "env").mkdir()
    box = shapes.box((0.04, 0.04, 0.04))  # centred at the origin: start z = 0.02 rests
    save_obj(box, tmp_path / "objects" / "box.obj")
    unit_cube_off(tmp_path / "env" / "cube.off")
    (tmp_path / "tasks.json").write_text(json.dumps({"tiny_push": tiny_task()}))
    return tmp_path


# --------------------------------------------------------------------------- schema (always runs)
def test_tiny_schema_maps_every_field(tiny_dir):
    tasks = load_paper_tasks(tiny_dir)
    assert list(tasks) == ["tiny_push"]
    p = tasks["tiny_push"]
    pr = p.problem
    assert p.paper is None and p.paper_points is None and not p.stand_in
    assert isinstance(pr.environment, HalfSpace) and p.environment_exact
    assert np.allclose(pr.environment.normal, [0, 0, 1]) and pr.environment.offset == 0.0
    assert pr.n_steps == 7 and pr.dt == 0.05 and pr.friction == 0.5 and pr.friction_edges == 8
    assert pr.sliding is False and pr.quasi_dynamic is False
    assert pr.start_tolerance == 0.002 and pr.goal_tolerance == 0.003
    assert pr.bounds.force == (0.0, 5.0)
    assert np.array_equal(pr.bounds.position, [[0, 0, 0], [1, 1, 1]])
    assert pr.robot.friction == 0.8
    assert np.allclose(pr.robot.normals[1], [0, 1, 0])  # normalised
    assert p.max_outer_iterations == 9 and p.complementarity_threshold == 1e-4
    o = p.task.oracle
    assert (o.d_max, o.uniqueness, o.time_smoothing, o.spatial_disturbances) == (
        0.02, 0.002, 2, (0.01, 0.005))
    opts = p.stocs_options()
    assert opts.max_outer_iterations == 9 and opts.oracle.d_max == 0.02
    # w, x, y, z -> a 45 degree yaw at the goal.
    assert np.allclose(pr.goal.rotation, quat_wxyz_to_matrix([0.9238795325, 0, 0, 0.3826834324]))
    assert np.allclose(pr.goal.translation, [0.5, 0.6, 0.02])
    # Mass properties from the mesh with the file's mass; our sampling rule for the count.
    assert pr.body.mass == 0.2
    assert np.allclose(pr.body.com, 0.0, atol=1e-12)
    assert np.allclose(pr.body.inertia, np.eye(3) * 0.2 * 0.04**2 / 6)
    assert p.n_points == round(6 * 0.04**2 / 0.005**2)
    assert p.start_check.ok and p.goal_check.ok and abs(p.start_check.clearance) < 1e-12


def test_tiny_schema_grid_environment(tiny_dir, tmp_path):
    """A non-plane environment is baked into a grid SDF of the transformed mesh."""
    table = tiny_task(env_name="slab")
    table["environment"]["transform"] = {"scale": [1, 1, 0.05], "translation": [0, 0, -0.05]}
    table["environment"]["sdf_grid_resolution"] = 0.02
    (tiny_dir / "tasks.json").write_text(json.dumps({"slab_push": table}))
    p = load_paper_tasks(tiny_dir, cache_dir=tmp_path / "cache")["slab_push"]
    sdf = p.problem.environment
    assert isinstance(sdf, GridSDF) and not p.environment_exact
    assert sdf.resolution == 0.02
    assert abs(float(sdf.distance(np.array([[0.5, 0.5, 0.01]]))[0]) - 0.01) < 1e-9
    assert abs(float(sdf.distance(np.array([[0.5, 0.5, -0.005]]))[0]) + 0.005) < 1e-9


def _mutated(path: Path, edit) -> None:
    data = {"tiny_push": tiny_task()}
    edit(data["tiny_push"])
    (path / "tasks.json").write_text(json.dumps(data))


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda t: t["settings"].pop("dt"), r"tiny_push.settings.dt is required"),
        (lambda t: t["settings"].update(dt=-0.1), r"tiny_push.settings.dt must be > 0"),
        (lambda t: t["task"]["start"].update(quaternion_wxyz=[1, 0, 0]),
         r"tiny_push.task.start.quaternion_wxyz must be a 4 array"),
        (lambda t: t["task"]["goal"].update(quaternion_wxyz=[1, 1, 0, 0]),
         r"tiny_push.task.goal.quaternion_wxyz must be a unit quaternion"),
        (lambda t: t.update(setings=t.pop("settings")),
         r"tiny_push.setings is an unknown key \(did you mean 'settings'\?\)"),
        (lambda t: t["settings"]["oracle"].update(active_threshold="big"),
         r"tiny_push.settings.oracle.active_threshold must be a finite number"),
        (lambda t: t["object"].update(mesh="objects/nope.obj"),
         r"tiny_push.object.mesh file 'objects/nope.obj' not found"),
        (lambda t: t["object"].update(mesh="objects/nope.obj", mesh_available=False),
         r"no stand-in for object 'box'"),
        (lambda t: t["task"].update(robot_contact_inward_normals=[[0, 1, 0]]),
         r"must have the same count"),
        (lambda t: t["settings"].update(dynamics="dynamic"),
         r"tiny_push.settings.dynamics must be one of quasi_dynamic, quasi_static"),
        (lambda t: t["task"]["goal"].update(position=[0.5, 1.5, 0.02]),
         r"tiny_push.task.goal.position .* lies outside tiny_push.task.position_bounds"),
        (lambda t: t.update(paper_table_II={"task": "push", "points": 10}),
         r"tiny_push.paper_table_II.outer_iters is required"),
    ],
)
def test_bad_tasks_json_names_file_and_key(tiny_dir, edit, expected):
    _mutated(tiny_dir, edit)
    with pytest.raises(PaperTaskError, match=expected) as info:
        load_paper_tasks(tiny_dir)
    assert str(tiny_dir / "tasks.json") in str(info.value)


def test_bad_files_and_names(tiny_dir, tmp_path):
    with pytest.raises(PaperTaskError, match="no task named 'tiny_psh' \\(did you mean 'tiny_push'"):
        load_paper_tasks(tiny_dir, ["tiny_psh"])
    (tiny_dir / "tasks.json").write_text("{not json")
    with pytest.raises(PaperTaskError, match="tasks.json: not valid JSON"):
        load_paper_tasks(tiny_dir)
    with pytest.raises(PaperTaskError, match="no tasks.json"):
        load_paper_tasks(tmp_path / "objects")
    assert bench_main(["--models", str(tmp_path / "missing"), "--out", str(tmp_path / "o"),
                       "-q"]) == 2  # fmt: skip
    assert bench_main(["--jobs", "0", "--models", str(tiny_dir)]) == 2
    assert bench_main(["--table", "III"]) == 2


def test_closest_points_on_mesh_exact():
    box = shapes.box((0.2, 0.2, 0.2))
    q = np.array([[0.0, 0.0, 0.3], [0.3, 0.3, 0.0], [0.05, 0.02, 0.09]])
    c, _, d, n = closest_points_on_mesh(box, q)
    assert np.allclose(c, [[0, 0, 0.1], [0.1, 0.1, 0.0], [0.05, 0.02, 0.1]])
    assert np.allclose(d, [0.2, np.sqrt(2) * 0.2, 0.01])
    assert np.allclose(n[0], [0, 0, 1]) and np.allclose(n[2], [0, 0, 1])


def test_parse_reference_times(tmp_path):
    (tmp_path / "ref.md").write_text(
        "text\n\n| task | success | outer iterations | avg index points | solve time (s) | "
        "paper time (s) |\n| --- | --- | --- | --- | --- | --- |\n"
        "| plane_cube | yes | 4 | 5.64 | 12.85 | 24.84 |\n| x | no | 1 | 2 | 3.5 | 4 |\n")
    ref = parse_reference_times(tmp_path / "ref.md")
    assert ref["plane_cube"] == {"success": True, "outer_iterations": 4.0, "avg_index_points": 5.64,
                                 "time_s": 12.85, "paper_time_s": 24.84}
    assert ref["x"]["success"] is False
    assert parse_reference_times(tmp_path / "missing.md") == {}


# --------------------------------------------------------------------------- the paper's tasks
@pytest.fixture(scope="module")
def paper_tasks():
    if not (PAPER_DIR / "tasks.json").is_file():
        pytest.skip(f"paper models not found at {PAPER_DIR} (set STOCS_PAPER_MODELS)")
    return load_paper_tasks(PAPER_DIR)


@pytest.fixture(scope="module")
def raw_tasks():
    return json.loads((PAPER_DIR / "tasks.json").read_text())


@needs_paper
def test_every_paper_task_rests_within_tolerance(paper_tasks, raw_tasks):
    assert set(paper_tasks) == set(raw_tasks) and len(paper_tasks) == 12
    for name, p in paper_tasks.items():
        for chk, tol in ((p.start_check, p.problem.start_tolerance),
                         (p.goal_check, p.problem.goal_tolerance)):
            assert chk.ok, f"{name}: {chk.describe()}"
            assert chk.clearance >= -max(tol, 1e-6)
            # Direct recomputation on the whole cloud.
            pose = p.problem.start if chk.pose == "start" else p.problem.goal
            world = p.points @ pose.rotation.T + pose.translation
            assert abs(float(p.problem.environment.distance(world).min()) - chk.clearance) < 1e-12


@needs_paper
def test_paper_quaternions_and_settings(paper_tasks, raw_tasks):
    for name, p in paper_tasks.items():
        raw = raw_tasks[name]
        for key, pose in (("start", p.problem.start), ("goal", p.problem.goal)):
            q = raw["task"][key]["quaternion_wxyz"]
            assert np.allclose(pose.rotation, quat_wxyz_to_matrix(q), atol=1e-7), (name, key)
            assert np.allclose(pose.translation, raw["task"][key]["position"])
        s = raw["settings"]
        pr = p.problem
        assert pr.n_steps == s["time_steps_N"] and pr.dt == s["dt"] and pr.friction == s["mu_env"]
        assert pr.robot.friction == s["mu_robot"] and pr.sliding == s["velocity_complementarity"]
        assert pr.start_tolerance == raw["task"]["start_relaxation"]
        assert p.task.oracle.d_max == s["oracle"]["active_threshold"]
        assert p.max_outer_iterations == s["outer_iterations_max"]
        assert p.paper.points == raw["paper_table_II"]["points"]


@needs_paper
def test_paper_environments(paper_tasks):
    for name, p in paper_tasks.items():
        env = p.problem.environment
        if p.environment_name == "plane":
            assert isinstance(env, HalfSpace) and p.environment_exact, name
            assert np.allclose(env.normal, [0, 0, 1]) and env.offset == 0.0
        else:
            assert isinstance(env, GridSDF) and not p.environment_exact, name
    assert paper_tasks["plate_plate"].problem.environment.resolution == 0.002
    assert paper_tasks["sofa_pillow"].problem.environment.resolution == 0.005


@needs_paper
def test_paper_mass_properties_from_mesh(paper_tasks, raw_tasks):
    for name, p in paper_tasks.items():
        mp = mass_properties(p.task.mesh, mass=raw_tasks[name]["object"]["mass"])
        assert p.problem.body.mass == raw_tasks[name]["object"]["mass"]
        assert np.allclose(p.problem.body.com, mp.com) and np.allclose(p.problem.body.inertia, mp.inertia)
        assert np.linalg.eigvalsh(p.problem.body.inertia).min() > 0
    # The cube: inertia about its centre (m a^2 / 6), not the file's placeholder about a corner.
    cube = paper_tasks["plane_cube"].problem.body
    assert np.allclose(cube.inertia, np.eye(3) * 0.1 * 0.05**2 / 6)
    assert not np.allclose(cube.inertia, raw_tasks["plane_cube"]["object"]["inertia"])


@needs_paper
def test_paper_stand_ins(paper_tasks):
    for name, p in paper_tasks.items():
        assert p.stand_in == (name in STAND_INS), name
        if not p.stand_in:
            continue
        assert abs(p.n_points - p.paper_points) <= 0.1 * p.paper_points
        assert any("STAND-IN" in n for n in p.notes)
        assert abs(p.start_check.clearance) < 1e-7  # shifted to rest at the start
        # Robot contacts projected onto the surface, inward normals = -surface normals.
        _, _, d, n = closest_points_on_mesh(p.task.mesh, p.problem.robot.points)
        assert d.max() < 1e-9
        assert np.allclose(p.problem.robot.normals, -n)
    assert paper_tasks["plane_koala"].n_points == 67359
    assert paper_tasks["shelf_basket"].n_points == 71961


@needs_paper
def test_paper_stand_ins_can_rest_at_start_and_goal(paper_tasks, load_tool):
    """The file's poses are rest poses of the real objects: the fitted stand-ins rest there.

    Independent check: the static-rest LP of tools/check_rest_poses.py at the file's own
    rotations. Unfitted (the generated shapes as they are), the koala's goal on the plane
    and the basket's goal on the shelf leave 1.6e-2 N and 7.2e-2 N unbalanced even at the
    best rotation inside the relaxation.
    """
    tool = load_tool("check_rest_poses")
    for name in sorted(STAND_INS):
        p = paper_tasks[name]
        assert p.start_check.ok and p.goal_check.ok, name
        for pose in (p.problem.start, p.problem.goal):
            residual, n_contacts = tool.rest_residual(
                p.problem, p.task.points, pose.rotation, pose.translation, 3e-4)
            assert residual < 1e-6 and n_contacts >= 3, (name, residual, n_contacts)
            if name == "shelf_basket":  # levelled: its whole base touches, not one edge (96)
                assert n_contacts >= 1000, n_contacts
    assert any("flattened" in n for n in paper_tasks["plane_koala"].notes)


@needs_paper
def test_quick_bench_end_to_end(tmp_path):
    out = tmp_path / "out"
    code = bench_main(["--quick", "--models", str(PAPER_DIR), "--out", str(out), "-q"])
    rows = list(csv.DictReader((out / "table2.csv").open()))
    assert [r["task"] for r in rows] == ["plane_cube", "plane_sphere"]
    for r in rows:
        # Both in true contact (plane_sphere rests on its touch point, the pole vertex that
        # its cloud misses: StocsOptions.touch_points).
        assert r["success"] == "true", r
        assert float(r["widest_loaded_gap_m"]) <= 5e-5, r
        assert float(r["penetration_m"]) <= 1e-3
        assert (out / "results" / f"{r['task']}_TAMVO+SD+TS.npz").is_file()
        assert (out / "results" / f"{r['task']}_TAMVO+SD+TS.json").is_file()
    assert code == (0 if all(r["success"] == "true" for r in rows) else 1)
    text = (out / "tables.md").read_text()
    assert "Table II" in text and "placeholders" in text


def test_table1_outputs_on_tiny_task(tiny_dir, tmp_path):
    """Table I with two oracles on the tiny task, each with the paper's Alg. 1 and our loop:
    CSV with true/false, Markdown with both columns per oracle, the PNGs per loop."""
    out = tmp_path / "out1"
    code = bench_main(["--models", str(tiny_dir), "--out", str(out), "--table", "both",
                       "--oracles", "MVO,TAMVO+SD+TS", "-q"])  # fmt: skip
    rows = list(csv.DictReader((out / "table1.csv").open()))
    assert [(r["task"], r["oracle"], r["loop"]) for r in rows] == [
        ("tiny_push", "MVO", "paper"), ("tiny_push", "MVO", "stocs_pin"),
        ("tiny_push", "TAMVO+SD+TS", "paper"), ("tiny_push", "TAMVO+SD+TS", "stocs_pin")]
    assert all(r["success"] in ("true", "false") for r in rows)
    for name in ("fig4_index_points.png", "fig4_time.png", "fig4_index_points_paper-loop.png",
                 "fig4_time_paper-loop.png", "tables.md", "table2.csv"):
        assert (out / name).stat().st_size > 0
    assert code == (0 if rows[3]["success"] == "true" else 1)  # Table II: our loop
    t1 = (out / "tables.md").read_text()
    assert "| Oracle | Paper | Alg. 1 as published (`--paper-loop`) | stocs_pin loop |" in t1
    for r in rows:  # each run's rate in its own column: 1/1 or 0/1
        assert (out / "results" / f"tiny_push_{r['oracle']}{'_paper-loop' if r['loop'] == 'paper' else ''}.json").is_file()
    mvo = next(line for line in t1.splitlines() if line.startswith("| MVO |"))
    assert mvo.split("|")[2].strip() == "0.75"
    assert [c.strip()[:4] for c in mvo.split("|")[3:5]] == [
        "1.00" if r["success"] == "true" else "0.00" for r in rows[:2]]
    # --resume reuses the recorded runs (no solve) and reproduces the same rows.
    journal = (out / "runs.jsonl").read_text().splitlines()
    assert len(journal) == 4
    assert bench_main(["--models", str(tiny_dir), "--out", str(out), "--table", "both",
                       "--oracles", "MVO,TAMVO+SD+TS", "--resume", "-q"]) == code  # fmt: skip
    again = list(csv.DictReader((out / "table1.csv").open()))
    assert again == rows
    assert "4 more reused with --resume" in (out / "tables.md").read_text()


def test_paper_loop_is_recorded_and_not_mixed_on_resume(tiny_dir, tmp_path):
    """--paper-loop runs are labelled, and --resume never reuses a run of the other loop."""
    out = tmp_path / "loop"
    args = ["--models", str(tiny_dir), "--out", str(out), "--oracles", "TAMVO+SD+TS", "-q"]
    bench_main(args)
    bench_main(args + ["--paper-loop", "--resume"])
    text = (out / "tables.md").read_text()
    assert "reused with --resume" not in text and "as published" in text
    journal = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert [r["loop"] for r in journal] == ["stocs_pin", "paper"]
    bench_main(args + ["--resume"])  # our loop again: reuses the first run only
    assert "1 more reused with --resume" in (out / "tables.md").read_text()


def test_resume_does_not_reuse_runs_of_other_code(tiny_dir, tmp_path, capsys):
    """A journal row written by other code (another fingerprint: package source, point
    rule, models folder) or by a bench that recorded none is run again, and the bench says
    how many it left out."""
    out = tmp_path / "fp"
    args = ["--models", str(tiny_dir), "--out", str(out), "--oracles", "TAMVO+SD+TS"]
    bench_main(args + ["-q"])
    journal = out / "runs.jsonl"
    row = json.loads(journal.read_text().splitlines()[0])
    assert len(row["fingerprint"]) == 16
    row["fingerprint"] = "0" * 16  # as if another version of the code had written it
    journal.write_text(json.dumps(row) + "\n")
    capsys.readouterr()
    bench_main(args + ["--resume"])
    printed = capsys.readouterr()
    assert "1 recorded by other code, point counts or models: not reused" in printed.out + printed.err
    assert "reused with --resume" not in (out / "tables.md").read_text()
    rows = [json.loads(line) for line in journal.read_text().splitlines()]
    assert rows[-1]["fingerprint"] != "0" * 16  # solved again, with this code's fingerprint


@needs_paper
def test_plane_drug_reaches_true_contact_after_a_tight_restart(paper_tasks):
    """The bottle rolls on its rim. Its homotopy from 1e-2 plans the rim sliding about 2 mm
    per step with the friction inside the cone, and no step at 1e-4 stops that slip; the
    tight restart (``StocsOptions.tight_restart``) starts again at 1e-4 and the plan obeys
    the friction law in true contact. Without the restart the plan fails the check, with
    forces across gaps."""
    from dataclasses import replace

    from stocs_pin.oracle import OracleKind
    from stocs_pin.stocs import solve
    from stocs_pin.verify import LOADED_GAP_TOLERANCE

    p = paper_tasks["plane_drug"]
    options = p.stocs_options(OracleKind("TAMVO+SD+TS"), time_limit=120)

    def run(opts):
        return solve(p.problem, p.points, opts, object_mesh=p.task.mesh, environment_parts=p.task.environment_parts)

    plain = run(replace(options, tight_restart=False))
    assert not plain.success and plain.status == "check_failed"
    assert plain.verification["widest_loaded_gap"] > LOADED_GAP_TOLERANCE

    r = run(options)
    assert r.success, r.message
    starts = [log.qps[0].eps for log in r.iterations if log.qps]
    assert starts[0] == pytest.approx(1e-2) and all(e == pytest.approx(1e-4) for e in starts[1:]), starts
    # What decided it: the pairs that kept the 1e-2 plan from tightening are the sliding ones.
    cert = r.iterations[0].tightening_certificate
    assert cert["friction"] > 2 * (cert["distance"] + cert["equality"]), cert
    # Recomputed here, not read from the check: at every step the loaded points touch.
    env, weight = p.problem.environment, p.problem.weight
    cloud = np.vstack([p.points, r.refined_points])  # with the touch points
    for pose, idx, forces in zip(r.poses, r.contact_indices, r.contact_forces):
        world = cloud[idx] @ pose.rotation.T + pose.translation
        loaded = np.linalg.norm(forces, axis=1) > 1e-2 * weight
        assert loaded.any()
        assert np.all(env.distance(world[loaded]) <= LOADED_GAP_TOLERANCE)
        assert env.distance(p.points @ pose.rotation.T + pose.translation).min() >= -1e-3
    assert r.verification["mesh_penetration"] <= 1e-3


@needs_paper
def test_a_plan_with_forces_across_millimetres_is_not_restarted(paper_tasks):
    """plane_sphere without its touch point (the pole vertex under the centre, which its
    2,362-point cloud misses by 0.2 mm) cannot rest at its start in true contact
    (tools/check_rest_poses.py): its relaxed plan carries load across more than the 1 mm
    penetration tolerance, so the tight restart does not fire (nor its LP run)."""
    from dataclasses import replace

    from stocs_pin.oracle import OracleKind
    from stocs_pin.stocs import solve

    p = paper_tasks["plane_sphere"]
    options = replace(p.stocs_options(OracleKind("TAMVO+SD+TS"), time_limit=120), touch_points=False)
    r = solve(p.problem, p.points, options, object_mesh=p.task.mesh, environment_parts=p.task.environment_parts)
    assert not r.success and r.status == "check_failed"
    assert r.verification["widest_loaded_gap"] > 1e-3
    # Its last inner solve ended relaxed (not for want of QPs): the rule was considered.
    assert r.iterations[-1].sqp_status == "relaxed"
    assert all(log.qps[0].eps == pytest.approx(1e-2) for log in r.iterations if log.qps)
    assert all(log.tightening_certificate is None for log in r.iterations)


@needs_paper
def test_plane_sphere_rests_on_its_touch_point_in_true_contact(paper_tasks):
    """With its touch point (StocsOptions.touch_points, the default) plane_sphere rests on
    the pole at the start, and the plan reaches true contact."""
    from stocs_pin.oracle import OracleKind
    from stocs_pin.stocs import solve
    from stocs_pin.verify import LOADED_GAP_TOLERANCE

    p = paper_tasks["plane_sphere"]
    touched = solve(p.problem, p.points, p.stocs_options(OracleKind("TAMVO+SD+TS"), time_limit=120),
                    object_mesh=p.task.mesh, environment_parts=p.task.environment_parts)
    assert touched.success, touched.message
    pole = p.problem.body.com - np.array([0.0, 0.0, 0.05])  # the sphere's radius is 5 cm
    assert len(touched.refined_points) >= 1 and np.linalg.norm(touched.refined_points - pole, axis=1).min() < 1e-6
    # Recomputed here: at the start, the load rests on the pole, in contact.
    start, idx, forces = touched.poses[0], touched.contact_indices[0], touched.contact_forces[0]
    cloud = touched.solver_cloud(p.points)
    loaded = np.linalg.norm(forces, axis=1) > 1e-2 * p.problem.weight
    world = cloud[idx[loaded]] @ start.rotation.T + start.translation
    assert np.all(p.problem.environment.distance(world) <= LOADED_GAP_TOLERANCE)
    assert np.linalg.norm(cloud[idx[loaded]] - pole, axis=1).min() < 1e-6


@needs_paper
def test_fractal_sphere_reaches_true_contact_on_the_faceted_terrain(paper_tasks, paper_models, raw_tasks):
    """fractal_sphere (a sphere pivoted over 8 mm facets of a fractal terrain) reaches true
    contact with TAMVO+SD+TS: the contact normals turn continuously across the terrain's
    smooth edges (geometry.exact.SMOOTH_EDGE_ANGLE), polishing, converging, may finish
    past its rounds, and a final pass puts the forces in the cones of the faces themselves.
    Recomputed here with Coal's own distance call on the terrain mesh: every loaded contact
    touches within 0.05 mm, inside the friction cone about its face's normal."""
    import coal

    from stocs_pin.oracle import OracleKind
    from stocs_pin.stocs import solve
    from stocs_pin.verify import LOADED_GAP_TOLERANCE

    p = paper_tasks["fractal_sphere"]
    res = solve(p.problem, p.points, p.stocs_options(OracleKind("TAMVO+SD+TS"), time_limit=120),
                object_mesh=p.task.mesh, environment_parts=p.task.environment_parts)
    assert res.success, res.message
    from stocs_pin.geometry.mesh import load_mesh

    env = raw_tasks["fractal_sphere"]["environment"]
    assert env["transform"]["translation"] == [0, 0, 0]
    terrain = load_mesh(paper_models / env["mesh"], scale=np.array(env["transform"]["scale"], dtype=float))
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(terrain.faces), len(terrain.vertices))
    bvh.addVertices(np.ascontiguousarray(terrain.vertices, dtype=np.float64))
    bvh.addTriangles(np.ascontiguousarray(terrain.faces, dtype=np.int64))
    bvh.endModel()
    tri = terrain.vertices[terrain.faces]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_normal /= np.linalg.norm(face_normal, axis=1, keepdims=True)
    cloud = res.solver_cloud(p.points)
    W, mu = p.problem.weight, p.problem.friction
    for pose, idx, forces in zip(res.poses, res.contact_indices, res.contact_forces):
        loaded = np.linalg.norm(forces, axis=1) > 1e-2 * W
        world = cloud[np.asarray(idx)[loaded]] @ pose.rotation.T + pose.translation
        for point, force in zip(world, np.asarray(forces)[loaded]):  # a handful per step
            tf = coal.Transform3s()
            tf.setTranslation(point)
            out = coal.DistanceResult()
            gap = coal.distance(bvh, coal.Transform3s(), coal.Sphere(0.0), tf, coal.DistanceRequest(), out)
            assert gap <= LOADED_GAP_TOLERANCE
            # In the friction cone about the normal of the face it touches (the terrain is
            # below: the face normal's upward orientation), not only about the smoothed one.
            n = face_normal[out.b1] * np.sign(face_normal[out.b1][2])
            f_n = force @ n
            assert np.linalg.norm(force - f_n * n) - mu * f_n <= 1e-6 * W
    assert res.verification["widest_loaded_gap_exact"] <= LOADED_GAP_TOLERANCE
