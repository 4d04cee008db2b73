"""The bench's structured channel (JSON lines from the solving process), its point-count
rule, and the honest tables (stand-in block, index points, both loops)."""

from __future__ import annotations

import csv
import json
import time

import pytest
from test_paper import PAPER_DIR, needs_paper, tiny_dir, tiny_task  # noqa: F401 - fixture

from stocs_pin.bench import bench_main, markdown_table2, read_channel, runner
from stocs_pin.bench.runner import Job, RunChannel, channel_iterations, failed_row, run_jobs
from stocs_pin.paper import load_paper_tasks


def _with_paper_row(tiny_dir, points):  # noqa: F811
    table = tiny_task()
    table["paper_table_II"] = {"task": "Push", "points": points, "outer_iters": 2,
                               "avg_index_points": 4.0, "time_s": 10.0}
    (tiny_dir / "tasks.json").write_text(json.dumps({"tiny_push": table}))


def test_channel_round_trip_skips_a_cut_line(tmp_path):
    channel = RunChannel(tmp_path / "c" / "run.jsonl")
    channel.write("start", task="t", points=3)

    class Entry:  # the fields of an OuterIterationLog, plus its QP logs (not written)
        def __init__(self, k):
            self.iteration, self.index_points, self.sqp_iterations = k, 2.5 * k, 3
            self.sqp_status, self.penetration, self.complementarity = "converged", 1e-4, float("inf")
            self.balance, self.time, self.qps = 1e-9, 0.5, ["not written"]

    channel.outer_iteration(Entry(1), 10)
    channel.outer_iteration(Entry(2), 10)
    channel.close()
    with (tmp_path / "c" / "run.jsonl").open("a") as f:
        f.write('{"event": "outer_iteration", "iteration": 3, "index_po')  # killed mid-write
    events = read_channel(tmp_path / "c" / "run.jsonl")
    assert [e["event"] for e in events] == ["start", "outer_iteration", "outer_iteration"]
    its = channel_iterations(tmp_path / "c" / "run.jsonl")
    assert [it["iteration"] for it in its] == [1, 2] and its[1]["index_points"] == 5.0
    assert its[0]["complementarity"] == float("inf") and "qps" not in its[0]
    assert read_channel(tmp_path / "missing.jsonl") == []


def test_killed_run_is_recovered_from_its_channel(tiny_dir, tmp_path, monkeypatch):  # noqa: F811
    """A run whose process hangs after its first outer iteration is killed at the backstop;
    its row carries that iteration, read from the channel the child wrote (no log parsing)."""
    ptasks = load_paper_tasks(tiny_dir)
    original = RunChannel.outer_iteration

    def hang_after_first(self, entry, cap=None):
        original(self, entry, cap)
        time.sleep(120)  # the forked child hangs here; the parent kills it

    monkeypatch.setattr(RunChannel, "outer_iteration", hang_after_first)
    monkeypatch.setattr(runner, "backstop", lambda limit: 3.0)
    monkeypatch.setattr(runner, "_TASKS", dict(ptasks))
    job = Job("tiny_push", "TAMVO+SD+TS", "stocs_pin", str(tmp_path), 0, time_limit=60.0)
    rows = []
    t0 = time.monotonic()
    run_jobs([job], 1, rows.append)
    assert time.monotonic() - t0 < 30
    (row,) = rows
    assert row["status"] == "time_limit" and not row["success"]
    assert row["outer_iterations"] == 1 and "after 1 completed outer iterations" in row["message"]
    it = row["iterations"][0]
    assert it["iteration"] == 1 and it["sqp_status"] in ("converged", "iteration_limit", "infeasible",
                                                         "interrupted")
    assert row["avg_index_points"] == it["index_points"] > 0
    events = read_channel(tmp_path / "channel" / "tiny_push_TAMVO+SD+TS.jsonl")
    assert [e["event"] for e in events] == ["start", "outer_iteration"]  # never finished
    assert not (tmp_path / "results" / "tiny_push_TAMVO+SD+TS.json").exists()
    # The row of a job that left no channel at all.
    bare = failed_row(Job("tiny_push", "MVO", "paper", str(tmp_path)), "error", "died", 1.0)
    assert bare["outer_iterations"] == 0 and bare["iterations"] == [] and bare["loop"] == "paper"


def test_time_limited_bench_run_stops_cleanly_and_resumes(tiny_dir, tmp_path):  # noqa: F811
    """With --time-limit the solver stops itself (status time_limit), its plan saved and its
    channel complete; --resume reuses that run for the same limit only."""
    out = tmp_path / "tl"
    args = ["--models", str(tiny_dir), "--out", str(out), "--oracles", "MVO", "--table", "I",
            "--loops", "stocs_pin", "-q"]
    assert bench_main(args + ["--time-limit", "0.001"]) == 1
    (row,) = list(csv.DictReader((out / "table1.csv").open()))
    assert row["status"] == "time_limit" and row["success"] == "false"
    assert (out / "results" / "tiny_push_MVO.json").is_file()
    events = read_channel(out / "channel" / "tiny_push_MVO.jsonl")
    assert events[0]["event"] == "start" and events[-1]["event"] == "finished"
    assert events[-1]["status"] == "time_limit"
    assert int(row["outer_iterations"]) == sum(e["event"] == "outer_iteration" for e in events)
    assert bench_main(args + ["--time-limit", "0.001", "--resume"]) == 1
    assert "1 more reused with --resume" in (out / "tables.md").read_text()
    bench_main(args + ["--time-limit", "0.002", "--resume"])  # another limit: solved again
    assert "reused with --resume" not in (out / "tables.md").read_text()


def test_point_count_rule(tiny_dir):  # noqa: F811
    _with_paper_row(tiny_dir, 500)
    by_paper = load_paper_tasks(tiny_dir)["tiny_push"]
    by_resolution = load_paper_tasks(tiny_dir, point_count="resolution")["tiny_push"]
    assert by_paper.n_points == 500 and by_paper.point_count_rule == "paper"
    assert by_resolution.n_points == 384  # round(area / resolution^2): 6 * 0.04^2 / 0.005^2
    assert any("sampled to the paper's count 500" in n for n in by_paper.notes)
    with pytest.raises(ValueError, match="point_count must be one of paper, resolution"):
        load_paper_tasks(tiny_dir, point_count="area")


def test_index_points_are_averaged_over_outer_iterations(tiny_dir, tmp_path):  # noqa: F811
    """The Table II index points are the mean over outer iterations of the per-step index
    points (the paper's "for each iteration"), recomputed here from the saved iterations."""
    out = tmp_path / "idx"
    bench_main(["--models", str(tiny_dir), "--out", str(out), "--oracles", "MVO", "--table", "I",
                "--loops", "stocs_pin", "-q"])
    row = json.loads((out / "runs.jsonl").read_text().splitlines()[0])
    per_iteration = [it["index_points"] for it in row["iterations"]]
    assert len(per_iteration) == row["outer_iterations"] >= 2  # MVO needs several here
    assert row["avg_index_points"] == pytest.approx(sum(per_iteration) / len(per_iteration))
    assert row["final_index_points"] == pytest.approx(per_iteration[-1])


def test_table2_puts_stand_ins_in_their_own_block():
    def row(task, stand_in, fit=""):
        return {"task": task, "environment": "Plane", "object": task, "paper_task": "push",
                "stand_in": stand_in, "stand_in_fit": fit, "points": 10, "paper_points": 10,
                "outer_iterations": 1, "paper_outer_iterations": 1, "avg_index_points": 4.0,
                "paper_avg_index_points": 5.0, "time_s": 1.0, "paper_time_s": 2.0,
                "reference_time_s": None, "reference_over_ours": None, "paper_over_ours": 2.0,
                "success": True, "widest_loaded_gap_m": 1e-5, "loaded_gap_force_N": 0.01,
                "mesh_penetration_m": 1e-4}

    text = markdown_table2([row("a", False), row("k", True, "levelled; moved"), row("b", False)])
    real, stand = text.split("Stand-in tasks")
    assert "| Plane | a |" in real and "| Plane | b |" in real and "| Plane | k" not in real
    assert "| Plane | k † |" in stand and "k †" not in real
    assert stand.strip().endswith("- k: levelled; moved")
    assert "Widest loaded gap (m)" in real and "Mesh penetr. (m)" in real
    assert "1.0e-05 (0.01 N)" in real
    assert "Index points per step, mean over outer iters" in real


@needs_paper
def test_stand_in_fits_are_summarised():
    ptasks = load_paper_tasks(PAPER_DIR, ["fractal_koala", "plane_koala", "shelf_basket", "plane_cube"])
    assert ptasks["plane_cube"].stand_in_fit is None
    basket = ptasks["shelf_basket"].stand_in_fit.summary()
    assert "levelled at the start" in basket and "robot contacts moved" in basket
    koala = ptasks["plane_koala"].stand_in_fit
    assert koala.levelled_tilt_deg is None and koala.flattened_vertices > 0
    assert 3e-3 < koala.flattened_depth < 5e-3  # the 3.9 mm of the notes
    assert "vertices projected onto the surface" in koala.summary()
    for p in ptasks.values():  # every real mesh at the paper's count by default
        assert p.n_points == p.paper_points
