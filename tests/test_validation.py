"""The validation core shared by the TOML and tasks.json readers: one set of helpers, one
quaternion tolerance, one oracle options type, one rest helper."""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest
from test_paper import tiny_dir, tiny_task  # noqa: F401 - the fixture and its table
from test_tasks import base_task, write

from stocs_pin import tasks, validation
from stocs_pin.paper import schema
from stocs_pin.paper.stand_ins import _rest_shift
from stocs_pin.geometry.sdf import HalfSpace, Sphere
from stocs_pin.oracle import OracleKind, OracleOptions
from stocs_pin.paper import PaperTaskError, load_paper_tasks
from stocs_pin.stocs import stocs_options_for
from stocs_pin.tasks import TaskError, TaskOracleParameters, clearance, load_task, rest_placement
from stocs_pin.validation import QUATERNION_TOLERANCE, array_shape, describe, did_you_mean, is_number


def test_helpers():
    assert is_number(1) and is_number(2.5) and not is_number(True) and not is_number("1")
    assert array_shape([1, 2, 3]) == (3,)
    assert array_shape([[1, 2], [3, 4], [5, 6]]) == (3, 2)
    assert array_shape([]) == (0,)
    for ragged in ([[1, 2], [3]], [[1, 2], 3], [1, "a"], 1.0, [[True, 1]]):
        assert array_shape(ragged) is None, ragged
    assert describe({"a": 1}) == "a table" and describe(True) == "a boolean"
    assert describe("x") == "a str ('x')" and describe([1, 2]) == "[1, 2]"
    assert describe([1, 2], lists=False) == "an array"
    assert describe(None, "json") == "null" and describe([1, 2], "json") == "[1, 2]"
    assert describe(list(range(40)), "json").endswith("...")
    assert describe(3, "json") == "int 3"
    with pytest.raises(ValueError, match="syntax"):
        describe(1, "yaml")
    assert did_you_mean("setings", {"settings", "task"}) == " (did you mean 'settings'?)"
    assert did_you_mean("zzz", {"settings"}) == ""


def test_unit_quaternion_normalises_within_the_one_tolerance():
    q, norm = validation.unit_quaternion([0.0, 0.0, 0.0, 1.0 + 0.5 * QUATERNION_TOLERANCE])
    assert q is not None and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    q, norm = validation.unit_quaternion([0.0, 0.0, 0.0, 1.0 + 2 * QUATERNION_TOLERANCE])
    assert q is None and norm == pytest.approx(1.0 + 2 * QUATERNION_TOLERANCE)


def test_both_readers_share_the_helpers_and_the_tolerance():
    for module in (tasks, schema):
        assert module.QUATERNION_TOLERANCE is validation.QUATERNION_TOLERANCE
        assert module.is_number is validation.is_number
        assert module.array_shape is validation.array_shape
        assert not hasattr(module, "_is_number") and not hasattr(module, "_array_shape")


@pytest.mark.parametrize("factor, accepted", [(0.5, True), (2.0, False)])
def test_toml_and_json_readers_agree_on_quaternion_norms(tmp_path, tiny_dir, factor, accepted):  # noqa: F811
    w = 1.0 + factor * QUATERNION_TOLERANCE
    data = base_task()
    data["goal"]["quaternion_xyzw"] = [0.0, 0.0, 0.0, w]
    path = write(tmp_path, data, "q.toml")
    table = tiny_task()
    table["task"]["goal"]["quaternion_wxyz"] = [w, 0.0, 0.0, 0.0]
    (tiny_dir / "tasks.json").write_text(json.dumps({"tiny_push": table}))
    if accepted:
        assert np.allclose(load_task(path).problem.goal.rotation, np.eye(3), atol=1e-12)
        assert np.allclose(load_paper_tasks(tiny_dir)["tiny_push"].problem.goal.rotation, np.eye(3),
                           atol=1e-12)
    else:
        with pytest.raises(TaskError, match=r"\[goal\] quaternion_xyzw must be a unit quaternion"):
            load_task(path)
        with pytest.raises(PaperTaskError, match=r"tiny_push.task.goal.quaternion_wxyz must be a unit"):
            load_paper_tasks(tiny_dir)


def test_one_oracle_options_type(tmp_path, tiny_dir):  # noqa: F811
    assert TaskOracleParameters is OracleOptions
    toml_task = load_task(write(tmp_path, base_task(), "o.toml"))
    json_task = load_paper_tasks(tiny_dir)["tiny_push"].task
    assert isinstance(toml_task.oracle, OracleOptions) and isinstance(json_task.oracle, OracleOptions)
    assert toml_task.oracle.d_max == 0.02  # from [oracle] d_max
    assert json_task.oracle == OracleOptions(d_max=0.02, uniqueness=0.002, time_smoothing=2,
                                             spatial_disturbances=(0.01, 0.005))
    options = stocs_options_for(json_task, OracleKind.MVO)
    assert options.oracle == OracleOptions(kind=OracleKind.MVO, d_max=0.02, uniqueness=0.002,
                                           time_smoothing=2, spatial_disturbances=(0.01, 0.005))
    # The [oracle] keys keep their messages (the readers check signs before the type does).
    data = base_task()
    data["oracle"] = {"d_max": -1.0}
    with pytest.raises(TaskError, match=r"\[oracle\] d_max must be > 0 m"):
        load_task(write(tmp_path, data, "bad_oracle.toml"))


def test_rest_helper_on_a_tilted_pose_and_a_curved_surface():
    """The stand-in fit's object-frame shift is rest_placement's world move, expressed in the
    object frame: the shifted cloud touches at the unchanged pose."""
    rng = np.random.default_rng(3)
    points = rng.normal(size=(200, 3)) * 0.03
    pose = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.5])), np.array([0.1, 0.0, 0.4]))
    for environment in (HalfSpace(), Sphere((0.1, 0.0, -1.0), 1.0)):
        shift = _rest_shift(environment, points, pose)
        assert abs(clearance(environment, points + shift, pose)) <= 1e-9
        rest = rest_placement(environment, points, pose)
        assert np.allclose(pose.rotation @ shift, rest.translation - pose.translation, atol=1e-15)
        assert np.allclose(np.cross(pose.rotation @ shift, [0, 0, 1]), 0.0, atol=1e-15)  # along world z
