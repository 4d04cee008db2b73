"""Exact primitive SDFs: values, gradients (finite differences), union, bad input."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.sdf import Box, Capsule, HalfSpace, Sphere, Union, as_points

RNG_SEED = 7


def central_difference(sdf, points: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(n, 3) central-difference gradient of ``sdf.distance``."""
    grad = np.empty_like(points)
    for a in range(3):
        step = np.zeros(3)
        step[a] = eps
        grad[:, a] = (sdf.distance(points + step) - sdf.distance(points - step)) / (2 * eps)
    return grad


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


@pytest.fixture
def box():
    placement = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.5])), np.array([0.1, -0.2, 0.3]))
    return Box(placement, [0.2, 0.1, 0.05])


# ------------------------------------------------------------------ values
def test_halfspace_values_and_gradient():
    plane = HalfSpace([0, 0, 2.0], 0.5)  # the normal is normalised: z <= 0.5
    phi, grad = plane.evaluate(np.array([[0, 0, 1.0], [3, 4, 0.5], [0, 0, -1.0]]))
    np.testing.assert_allclose(phi, [0.5, 0.0, -1.5])
    np.testing.assert_allclose(grad, np.tile([0, 0, 1.0], (3, 1)))


def test_box_axis_aligned_known_values():
    b = Box(pin.SE3.Identity(), [1.0, 2.0, 3.0])
    pts = np.array(
        [
            [0.0, 0.0, 0.0],  # centre: nearest face is x (half extent 1)
            [0.5, 0.0, 0.0],
            [2.0, 0.0, 0.0],  # outside a face
            [2.0, 3.0, 0.0],  # outside an edge
            [2.0, 3.0, 5.0],  # outside a corner
        ]
    )
    phi, grad = b.evaluate(pts)
    np.testing.assert_allclose(phi, [-1.0, -0.5, 1.0, np.sqrt(2.0), np.sqrt(6.0)])
    np.testing.assert_allclose(grad[0], [1, 0, 0])
    np.testing.assert_allclose(grad[2], [1, 0, 0])
    np.testing.assert_allclose(grad[3], [1 / np.sqrt(2), 1 / np.sqrt(2), 0])
    np.testing.assert_allclose(grad[4], np.array([1, 1, 2]) / np.sqrt(6))
    # On the surface the gradient is the face normal.
    phi_s, grad_s = b.evaluate(np.array([[0.2, -2.0, 0.1]]))
    assert phi_s[0] == 0.0
    np.testing.assert_allclose(grad_s[0], [0, -1, 0])


def test_box_is_the_axis_aligned_box_in_its_frame(box, rng):
    p = rng.uniform(-0.5, 0.5, (500, 3))
    local = (p - box.translation) @ box.rotation
    aligned = Box(pin.SE3.Identity(), box.half_extents)
    np.testing.assert_allclose(box.distance(p), aligned.distance(local), atol=1e-15)
    phi_w, grad_w = box.evaluate(p)
    phi_l, grad_l = aligned.evaluate(local)
    np.testing.assert_allclose(phi_w, phi_l, atol=1e-15)
    np.testing.assert_allclose(grad_w, grad_l @ box.rotation.T, atol=1e-14)


def test_sphere_and_capsule_known_values():
    s = Sphere([1.0, 0.0, 0.0], 0.5)
    np.testing.assert_allclose(s.distance(np.array([[1, 0, 2.0], [1, 0, 0.0]])), [1.5, -0.5])
    c = Capsule([0, 0, 0], [0, 0, 1.0], 0.1)
    pts = np.array([[0.3, 0, 0.5], [0, 0, 1.5], [0, 0, -0.5], [0, 0, 0.5]])
    phi, grad = c.evaluate(pts)
    np.testing.assert_allclose(phi, [0.2, 0.4, 0.4, -0.1])
    np.testing.assert_allclose(grad[:3], [[1, 0, 0], [0, 0, 1], [0, 0, -1]], atol=1e-15)
    # On the axis: any unit vector perpendicular to it.
    assert abs(np.linalg.norm(grad[3]) - 1) < 1e-12 and abs(grad[3, 2]) < 1e-12
    # A degenerate capsule is a sphere.
    ball = Capsule([1, 2, 3], [1, 2, 3], 0.2)
    np.testing.assert_allclose(ball.distance(np.array([1, 2, 4.0])), [0.8])


# ------------------------------------------------------------------ gradients
def _off_medial(sdf, p: np.ndarray, margin: float) -> np.ndarray:
    """Points whose gradient does not change within ``margin`` (off the medial axis and
    off the surface): the analytic gradient is the same at p +- margin along each axis."""
    _, g0 = sdf.evaluate(p)
    ok = np.ones(len(p), dtype=bool)
    for a in range(3):
        for s in (-1, 1):
            step = np.zeros(3)
            step[a] = s * margin
            ok &= np.all(np.abs(sdf.evaluate(p + step)[1] - g0) < 1e-3, axis=1)
    return ok & (np.abs(sdf.distance(p)) > margin)


@pytest.mark.parametrize(
    "sdf",
    [
        HalfSpace([0.3, -0.2, 1.0], 0.1),
        Sphere([0.1, 0.2, -0.1], 0.3),
        Capsule([-0.2, 0.1, 0.0], [0.3, -0.1, 0.2], 0.15),
        Box(
            pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.5])), np.array([0.1, -0.2, 0.3])),
            [0.2, 0.1, 0.05],
        ),
    ],
    ids=["halfspace", "sphere", "capsule", "box"],
)
def test_gradient_matches_central_differences(sdf, rng):
    p = rng.uniform(-0.6, 0.6, (3000, 3))
    ok = _off_medial(sdf, p, 1e-4)
    assert ok.sum() > 1000
    p = p[ok]
    phi, grad = sdf.evaluate(p)
    np.testing.assert_allclose(phi, sdf.distance(p), atol=0, rtol=0)
    np.testing.assert_allclose(grad, central_difference(sdf, p), atol=2e-6)
    np.testing.assert_allclose(np.linalg.norm(grad, axis=1), 1.0, atol=1e-12)
    assert sdf.lipschitz == 1.0


def test_primitive_is_1_lipschitz(box, rng):
    p, q = rng.uniform(-1, 1, (2, 5000, 3))
    for sdf in (box, Sphere([0, 0, 0], 0.3), Capsule([0, 0, 0], [0.2, 0, 0], 0.05)):
        diff = np.abs(sdf.distance(p) - sdf.distance(q))
        assert np.all(diff <= np.linalg.norm(p - q, axis=1) + 1e-12)


def test_large_batches_are_chunked_consistently(box, rng):
    p = rng.uniform(-0.5, 0.5, (40_000, 3))  # > one internal chunk
    phi, grad = box.evaluate(p)
    phi_small = np.concatenate([box.distance(p[i : i + 1000]) for i in range(0, len(p), 1000)])
    np.testing.assert_array_equal(phi, phi_small)
    np.testing.assert_array_equal(phi, box.distance(p))
    assert grad.shape == (40_000, 3)


# ------------------------------------------------------------------ union
def test_union_is_min_with_argmin_gradient(box, rng):
    parts = [
        box,
        Sphere([0.5, 0, 0], 0.2),
        Capsule([0, 0.5, 0], [0, 0.5, 0.4], 0.05),
        HalfSpace([0, 0, 1], -0.5),
    ]
    u = Union(parts)
    p = rng.uniform(-0.8, 0.8, (4000, 3))
    phi, grad = u.evaluate(p)
    all_phi = np.stack([s.distance(p) for s in parts])
    np.testing.assert_array_equal(phi, all_phi.min(axis=0))
    np.testing.assert_array_equal(u.distance(p), phi)
    k = all_phi.argmin(axis=0)
    for j, s in enumerate(parts):
        np.testing.assert_array_equal(grad[k == j], s.evaluate(p[k == j])[1])
    assert u.lipschitz == 1.0


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Box(np.eye(4), [1, 1, 1]), "pin.SE3"),
        (lambda: Box(pin.SE3.Identity(), [1, 0, 1]), "half_extents"),
        (lambda: Box(pin.SE3.Identity(), [1, np.nan, 1]), "half_extents"),
        (lambda: Box(pin.SE3.Identity(), [1, 1]), "half_extents"),
        (lambda: Sphere([0, 0, 0], -1.0), "radius"),
        (lambda: Sphere([0, 0], 1.0), "center"),
        (lambda: Sphere([0, 0, np.inf], 1.0), "center"),
        (lambda: Capsule([0, 0, 0], [1, 0, 0], 0.0), "radius"),
        (lambda: Capsule([0, 0, 0], "abc", 0.1), "p1"),
        (lambda: HalfSpace([0, 0, 0]), "normal"),
        (lambda: HalfSpace([0, 0, 1], np.nan), "offset"),
        (lambda: Union([]), "non-empty"),
        (lambda: Union([Sphere([0, 0, 0], 1), "plane"]), r"parts\[1\]"),
    ],
)
def test_bad_constructor_input_names_the_value(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_points_shape():
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        Sphere([0, 0, 0], 1).distance(np.zeros((4, 2)))
    assert as_points([1, 2, 3]).shape == (1, 3)
