"""Touch points (stocs_pin.touch): the support polygon and the static-balance LP that decide
whether the mesh vertices an object rests on join its cloud."""

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.pointcloud import sample_surface
from stocs_pin.tasks import load_builtin
from stocs_pin.touch import holds_statically, support_offset, touch_vertices
from stocs_pin.verify import LOADED_GAP_TOLERANCE as BAND

UP = np.array([0.0, 0.0, 1.0])


def test_support_offset_is_the_distance_to_the_hull_in_the_contact_plane():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0]], dtype=float)
    assert support_offset(square, UP, np.array([0.3, 0.6, 5.0])) == 0.0  # height along the normal does not count
    assert support_offset(square, UP, np.array([1.5, 0.5, -2.0])) == pytest.approx(0.5)
    assert support_offset(square, UP, np.array([2.0, 2.0, 0.0])) == pytest.approx(np.sqrt(2.0))
    segment = np.array([[0, 0, 0], [1, 0, 0], [0.4, 0, 0]], dtype=float)  # collinear: the hull is a segment
    assert support_offset(segment, UP, np.array([0.5, 0.3, 0.0])) == pytest.approx(0.3)
    assert support_offset(segment, UP, np.array([1.5, 0.0, 0.0])) == pytest.approx(0.5)
    assert support_offset(square[:1], UP, np.array([0.3, 0.4, 1.0])) == pytest.approx(0.5)
    tilted = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)  # projection along the given normal
    assert support_offset(square[:1], tilted, np.array([1.0, 0.0, 1.0])) == pytest.approx(0.0, abs=1e-12)


def _bottom_corners(task, pose):
    V = task.mesh.vertices
    bottom = V[V[:, 2] < V[:, 2].min() + 1e-9]
    return bottom @ pose.rotation.T + pose.translation


def test_static_balance_of_a_box_on_its_corners():
    """box_push at rest on the plane: its four bottom corners hold it. Two corners of one
    edge cannot, whatever their friction: every force there has no moment about that edge,
    and gravity, acting through the centre, has one. The robot's contact is on the side
    face at mid-height: pushing it (into the box) cannot lift the far side either."""
    task = load_builtin("box_push")
    p = task.problem
    corners = _bottom_corners(task, p.start)
    assert len(corners) == 4
    normals = np.tile(UP, (4, 1))
    assert holds_statically(p, 0, corners, normals)
    assert holds_statically(p, p.n_steps - 1, _bottom_corners(task, p.goal), normals)
    edge = corners[np.isclose(corners[:, 0], corners[:, 0].min())]
    assert len(edge) == 2
    assert not holds_statically(p, 0, edge, normals[:2])
    assert not holds_statically(p, 0, np.zeros((0, 3)), np.zeros((0, 3)))
    # A lower force bound applies to the solver's index points, not to every touching point:
    # the bottom face's hundreds of cloud points still hold it.
    strict = replace(p, bounds=replace(p.bounds, force=(0.01, 10.0)))
    face = task.points[task.points[:, 2] < task.points[:, 2].min() + 1e-9] @ p.start.rotation.T + p.start.translation
    assert len(face) * 0.01 > p.body.mass * 9.81
    assert holds_statically(strict, 0, face, np.tile(UP, (len(face), 1)))
    with pytest.raises(ValueError, match="start"):
        holds_statically(p, 3, corners, normals)


def test_a_dense_spheres_touching_point_beside_the_pole_gets_the_pole():
    """sphere_roll with its cloud at 0.7x the resolution: at the start the cloud's lowest
    point lies within the loaded-gap band of the floor and still about 1 mm beside the pole,
    so the cloud touches but cannot hold the sphere at rest there (the solve then loaded a
    point 1 mm up; tools/task_variants.py ``dense``). The pole vertex joins. At the file's own
    resolution the goal's touching point is 0.8 mm off, where the LP finds the robot and
    friction enough: no vertex is added there."""
    task = load_builtin("sphere_roll")
    p, V = task.problem, task.mesh.vertices
    dense = sample_surface(task.mesh, 0.7 * 0.0035, seed=0)
    world = dense @ p.start.rotation.T + p.start.translation
    height = p.environment.distance(world)
    lowest = int(np.argmin(height))
    radius = 0.05

    def pole(pose):  # object frame of the lowest surface point at ``pose``
        return p.body.com + pose.rotation.T @ np.array([0.0, 0.0, -radius])
    assert height[lowest] <= BAND  # it touches by the band ...
    beside = np.linalg.norm((world[lowest] - (p.start.rotation @ p.body.com + p.start.translation))[:2])
    assert beside > 5e-4  # ... and lies well off the line of gravity through the centre
    got = touch_vertices(p, V, dense, BAND)
    assert np.linalg.norm(got - pole(p.start), axis=1).min() < 1e-6

    own = touch_vertices(p, V, task.points, BAND)
    assert np.linalg.norm(own - pole(p.goal), axis=1).min() > 1e-3


def test_a_box_in_a_bowl_rests_on_its_corners():
    """box_bowl: the box rests on the bowl's curved floor on its four bottom corners; only
    two cloud points come within the band, and they cannot hold it: the corners join."""
    task = load_builtin("box_bowl")
    p, V = task.problem, task.mesh.vertices
    got = touch_vertices(p, V, task.points, BAND)
    bottom = V[V[:, 2] < V[:, 2].min() + 1e-9]
    assert len(bottom) == 4
    for g in bottom:
        assert np.linalg.norm(got - g, axis=1).min() < 1e-12
