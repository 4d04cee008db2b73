"""The closest/deepest-point query is exact: it equals brute force on random clouds and
poses (penetrating ones included) for primitive and grid SDFs."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry import shapes
from stocs_pin.geometry.grid import GridSDF
from stocs_pin.geometry.query import (
    ClosestPointQuery,
    as_pose_arrays,
    brute_force_closest,
    transform_points,
)
from stocs_pin.geometry.sdf import Box, Capsule, HalfSpace, Sphere, Union


@pytest.fixture(scope="module")
def cloud():
    """A 3,000-point cloud of an irregular 10 cm object (object frame, centred at 0)."""
    rng = np.random.default_rng(3)
    mesh = shapes.blob(radius=0.05, subdivisions=3)
    tri = mesh.triangles
    face = rng.choice(len(tri), 3000, p=mesh.face_areas / mesh.area)
    w = rng.dirichlet(np.ones(3), 3000)
    pts = np.einsum("ij,ijk->ik", w, tri[face])
    return pts - pts.mean(axis=0)


@pytest.fixture(scope="module")
def grid_env():
    """A baked box grid standing in for a mesh environment (top face at z = 0)."""
    mesh = shapes.box((0.6, 0.6, 0.1))
    return GridSDF.from_mesh(mesh, 0.01, (1.0, [0.0, 0.0, -0.05]), use_cache=False)


def random_poses(rng, n: int, depth: float = 0.03) -> list[pin.SE3]:
    """Poses around the origin, from 3 cm penetrating to a few cm clear of z = 0."""
    return [
        pin.SE3(
            pin.exp3(rng.normal(size=3)),
            np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(-depth, 0.08)]),
        )
        for _ in range(n)
    ]


ENVIRONMENTS = {
    "halfspace": HalfSpace([0.1, -0.05, 1.0], 0.0),
    "sphere": Sphere([0.0, 0.0, -0.5], 0.5),
    "box": Box(
        pin.SE3(pin.exp3(np.array([0.05, -0.1, 0.2])), np.array([0, 0, -0.05])), [0.3, 0.3, 0.05]
    ),
    "capsule": Capsule([-0.3, 0.0, -0.05], [0.3, 0.1, -0.05], 0.05),
    "union": Union(
        [
            HalfSpace([0, 0, 1], -0.02),
            Sphere([0.05, 0.0, -0.03], 0.05),
            Capsule([0, -0.2, 0], [0, 0.2, 0], 0.02),
        ]
    ),
}


@pytest.mark.parametrize("name", list(ENVIRONMENTS) + ["grid"])
def test_query_equals_brute_force(name, cloud, grid_env):
    sdf = grid_env if name == "grid" else ENVIRONMENTS[name]
    rng = np.random.default_rng(hash(name) % 2**32)
    poses = random_poses(rng, 60)
    q = ClosestPointQuery(cloud, sdf)
    result = q.query(poses)
    brute = brute_force_closest(cloud, sdf, poses)
    np.testing.assert_array_equal(result.phi, brute.phi)
    np.testing.assert_array_equal(result.index, brute.index)
    np.testing.assert_array_equal(result.point_object, cloud[brute.index])
    np.testing.assert_array_equal(result.point_world, brute.point_world)
    np.testing.assert_array_equal(result.normal, sdf.evaluate(result.point_world)[1])
    assert (result.phi < 0).any() and (result.phi > 0).any()  # penetrating and clear poses
    assert result.n_evaluated < 0.5 * len(poses) * len(cloud)  # the pruning does prune


@pytest.mark.parametrize("leaf_size, top_depth, step", [(1, 0, 1), (4, 3, 2), (32, 8, 4)])
def test_query_exact_for_any_tree_shape(leaf_size, top_depth, step, cloud):
    sdf = ENVIRONMENTS["union"]
    poses = random_poses(np.random.default_rng(5), 20)
    q = ClosestPointQuery(cloud[:777], sdf, leaf_size=leaf_size, top_depth=top_depth, step=step)
    brute = brute_force_closest(cloud[:777], sdf, poses)
    result = q.query(poses)
    np.testing.assert_array_equal(result.phi, brute.phi)
    np.testing.assert_array_equal(result.index, brute.index)


def test_pose_formats_agree(cloud):
    sdf = ENVIRONMENTS["box"]
    poses = random_poses(np.random.default_rng(8), 5)
    q = ClosestPointQuery(cloud, sdf)
    ref = q.query(poses)
    R = np.stack([X.rotation for X in poses])
    t = np.stack([X.translation for X in poses])
    M = np.stack([X.homogeneous for X in poses])
    for form in ((R, t), M):
        other = q.query(form)
        np.testing.assert_array_equal(other.phi, ref.phi)
        np.testing.assert_array_equal(other.index, ref.index)
    single = q.query(poses[2])
    assert len(single) == 1 and single.index[0] == ref.index[2] and single.phi[0] == ref.phi[2]


def test_ties_resolve_to_the_smallest_index():
    # A flat square of points over a plane: all at the same height, every point ties.
    g = np.linspace(-0.05, 0.05, 11)
    pts = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), axis=-1).reshape(-1, 3)
    pts = np.concatenate([pts[::-1], pts])  # duplicates too
    q = ClosestPointQuery(pts, HalfSpace())
    result = q.query(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.01])))
    assert result.index[0] == 0 and result.phi[0] == pytest.approx(0.01)
    assert (
        result.index[0]
        == brute_force_closest(pts, HalfSpace(), pin.SE3(np.eye(3), np.array([0, 0, 0.01]))).index[
            0
        ]
    )


def test_points_below_equals_brute_force(cloud, grid_env):
    rng = np.random.default_rng(9)
    poses = random_poses(rng, 25)
    d_max = 0.01
    for sdf in (ENVIRONMENTS["halfspace"], grid_env):
        q = ClosestPointQuery(cloud, sdf)
        below = q.points_below(poses, d_max)
        R, t = as_pose_arrays(poses)
        for b in range(len(poses)):
            phi = sdf.distance(
                transform_points(R[[b]], t[[b]], cloud, np.zeros(len(cloud), dtype=np.int64))
            )
            expected = np.flatnonzero(phi <= d_max)
            np.testing.assert_array_equal(below.for_pose(b), expected)
            np.testing.assert_array_equal(below.phi[below.pose_index == b], phi[expected])
        assert below.counts.sum() == len(below.phi)
        assert np.all(np.diff(below.pose_index) >= 0)


def test_tiny_clouds():
    sdf = Sphere([0, 0, 0], 0.1)
    for n in (1, 2, 3):
        pts = np.random.default_rng(n).normal(size=(n, 3)) * 0.05
        poses = random_poses(np.random.default_rng(0), 4)
        q = ClosestPointQuery(pts, sdf)
        brute = brute_force_closest(pts, sdf, poses)
        np.testing.assert_array_equal(q.query(poses).index, brute.index)


def test_bad_input():
    pts = np.zeros((10, 3))
    with pytest.raises(ValueError, match="SignedDistanceField"):
        ClosestPointQuery(pts, "plane")
    with pytest.raises(ValueError, match="NaN"):
        ClosestPointQuery(np.full((4, 3), np.nan), HalfSpace())
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        ClosestPointQuery(np.zeros((4, 2)), HalfSpace())
    with pytest.raises(ValueError, match="at least one point"):
        ClosestPointQuery(np.zeros((0, 3)), HalfSpace())
    with pytest.raises(ValueError, match="leaf_size"):
        ClosestPointQuery(pts, HalfSpace(), leaf_size=0)
    q = ClosestPointQuery(pts, HalfSpace())
    with pytest.raises(ValueError, match=r"poses\[1\] rotation"):
        q.query((np.stack([np.eye(3), 2 * np.eye(3)]), np.zeros((2, 3))))
    with pytest.raises(ValueError, match="shapes"):
        q.query((np.eye(3), np.zeros(4)))
    with pytest.raises(ValueError, match="pin.SE3"):
        q.query(["not a pose"])
    with pytest.raises(ValueError, match="poses must be"):
        q.query(3.0)
    with pytest.raises(ValueError, match="d_max"):
        q.points_below(pin.SE3.Identity(), np.nan)
