"""Oracles: which points each adds, at which steps, and that index sets only grow."""

import numpy as np
import pinocchio as pin
import pytest

from stocs_pin.geometry.sdf import HalfSpace
from stocs_pin.oracle import ClosestPoints, OracleKind, OracleOptions, select


def tilted_trajectory(T=5):
    """A unit-ish cloud whose lowest point changes along the trajectory."""
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.05, 0.05, size=(400, 3))
    angles = np.linspace(-0.6, 0.6, T)
    rotations = np.array([pin.exp3(np.array([a, 0.3 * a, 0.0])) for a in angles])
    positions = np.tile([0.0, 0.0, 0.06], (T, 1))
    return cloud, rotations, positions


def lowest(cloud, R, x):
    return int(np.argmin((cloud @ R.T + x)[:, 2]))


def run(kind, **kw):
    cloud, R, x = tilted_trajectory()
    closest = ClosestPoints(cloud, HalfSpace())
    empty = [np.zeros(0, np.int64)] * len(x)
    return cloud, R, x, select(OracleOptions(kind=kind, d_max=1.0, **kw), closest, R, x, empty)


def test_closest_points_matches_brute_force():
    cloud, R, x = tilted_trajectory()
    dist, idx = ClosestPoints(cloud, HalfSpace())(R, x)
    for t in range(len(x)):
        z = (cloud @ R[t].T + x[t])[:, 2]
        assert idx[t] == np.argmin(z) and dist[t] == pytest.approx(z.min(), abs=1e-12)


def test_tamvo_adds_the_closest_point_at_its_own_step_only():
    cloud, R, x, sets = run(OracleKind.TAMVO)
    for t in range(len(x)):
        assert list(sets[t]) == [lowest(cloud, R[t], x[t])]


def test_mvo_adds_every_steps_closest_point_everywhere():
    cloud, R, x, sets = run(OracleKind.MVO, uniqueness=0.0)
    expected = sorted({lowest(cloud, R[t], x[t]) for t in range(len(x))})
    for s in sets:
        assert sorted(s) == expected


def test_time_smoothing_shares_neighbouring_steps():
    cloud, R, x, sets = run(OracleKind.TAMVO_TS, uniqueness=0.0, time_smoothing=1)
    own = [lowest(cloud, R[t], x[t]) for t in range(len(x))]
    for t in range(len(x)):
        assert sorted(sets[t]) == sorted(set(own[max(0, t - 1) : t + 2]))


def test_spatial_disturbance_adds_the_perturbed_poses_closest_points():
    cloud, R, x, sets = run(OracleKind.TAMVO_SD, uniqueness=0.0, spatial_disturbances=(0.2,))
    for t in range(len(x)):
        expected = {lowest(cloud, R[t], x[t])}
        for axis in range(3):
            for sign in (1, -1):
                w = np.zeros(3)
                w[axis] = sign * 0.2
                expected.add(lowest(cloud, R[t] @ pin.exp3(w), x[t]))
                expected.add(lowest(cloud, R[t], x[t] + w))
        assert set(sets[t]) == expected


def test_uniqueness_and_growth_only():
    cloud, R, x = tilted_trajectory()
    closest = ClosestPoints(cloud, HalfSpace())
    opts = OracleOptions(kind=OracleKind.TAMVO_SD_TS, d_max=1.0, uniqueness=0.02)
    first = select(opts, closest, R, x, [np.zeros(0, np.int64)] * len(x))
    second = select(opts, closest, R + 0.0, x + np.array([0, 0, 0.001]), first)
    for a, b in zip(first, second):
        assert np.array_equal(b[: len(a)], a)  # old indices first, unchanged
        pts = cloud[a]
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(a))
        assert d.min() > 0.02


def test_a_deep_point_joins_despite_uniqueness_and_only_when_deep():
    """The index point at the origin sits on the plane; a point 4 mm from it (inside the
    5 mm uniqueness radius) is the step's closest point. Deeper than ``keep_deeper_than``
    it joins the index set anyway (the index point evidently does not keep it out);
    shallower, or with the paper's rule (None), uniqueness rejects it."""
    cloud = np.array([[0.0, 0.0, 0.0], [0.004, 0.0, -0.002], [0.05, 0.05, 0.05]])
    closest = ClosestPoints(cloud, HalfSpace())
    R, opts = np.eye(3)[None], OracleOptions(kind=OracleKind.TAMVO, d_max=0.01, uniqueness=0.005)
    old = [np.array([0], dtype=np.int64)]
    sunk = np.array([[0.0, 0.0, 0.0]])  # the second point 2 mm inside the plane
    assert select(opts, closest, R, sunk, old, keep_deeper_than=1e-3)[0].tolist() == [0, 1]
    assert select(opts, closest, R, sunk, old, keep_deeper_than=3e-3)[0].tolist() == [0]
    assert select(opts, closest, R, sunk, old)[0].tolist() == [0]


def test_d_max_filters_far_points():
    cloud, R, x = tilted_trajectory()
    closest = ClosestPoints(cloud, HalfSpace())
    sets = select(OracleOptions(kind=OracleKind.TAMVO, d_max=-1.0), closest, R, x, [np.zeros(0, np.int64)] * 5)
    assert all(len(s) == 0 for s in sets)


def test_all_adds_every_point():
    cloud, R, x, sets = run(OracleKind.ALL)
    assert all(len(s) == len(cloud) for s in sets)


def test_oracle_names_parse_and_bad_options_fail():
    assert OracleKind.parse("tamvo+sd+ts") is OracleKind.TAMVO_SD_TS
    assert OracleOptions(kind="MVO").kind is OracleKind.MVO
    with pytest.raises(ValueError, match="unknown oracle"):
        OracleKind.parse("best")
    with pytest.raises(ValueError, match="uniqueness"):
        OracleOptions(uniqueness=-1.0)
    with pytest.raises(ValueError, match="spatial_disturbances"):
        OracleOptions(spatial_disturbances=(0.0,))


def test_all_refuses_dense_clouds():
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(5000, 3))
    R = np.tile(np.eye(3), (3, 1, 1))
    x = np.zeros((3, 3))
    with pytest.raises(ValueError, match="ALL oracle"):
        select(OracleOptions(kind=OracleKind.ALL), ClosestPoints(cloud, HalfSpace()), R, x,
               [np.zeros(0, np.int64)] * 3)


def test_cancel_rate_is_the_best_force_in_the_cone():
    """Closed form against a dense sampling of unit forces inside each friction cone."""
    from stocs_pin.mpcc import tangent_basis
    from stocs_pin.oracle import cancel_rate

    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3))
    normals = rng.normal(size=(40, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    mu = 0.6
    rate = cancel_rate(v, 2.0 * normals, mu)  # the normals' length must not matter
    t1, t2 = tangent_basis(normals)
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    tilt = np.linspace(0, np.arctan(mu), 200)
    a, s = np.meshgrid(ang, tilt, indexing="ij")
    a, s = a.ravel(), s.ravel()
    for i in range(len(v)):
        F = (np.cos(s)[:, None] * normals[i] + np.sin(s)[:, None]
             * (np.cos(a)[:, None] * t1[i] + np.sin(a)[:, None] * t2[i]))
        sampled = np.max(-F @ v[i])
        assert sampled <= rate[i] + 1e-12
        assert sampled == pytest.approx(rate[i], abs=2e-4 * np.linalg.norm(v[i]))


def box_cloud(a=0.05, h=0.05, n=11):
    """Surface samples of the box [-a, a]^2 x [-h, h]."""
    g = np.linspace(-1, 1, n)
    u, w = np.meshgrid(g, g, indexing="ij")
    u, w = u.ravel(), w.ravel()
    faces = [np.c_[a * u, a * w, np.full_like(u, s * h)] for s in (-1, 1)]
    faces += [np.c_[np.full_like(u, s * a), a * u, h * w] for s in (-1, 1)]
    faces += [np.c_[a * u, np.full_like(u, s * a), h * w] for s in (-1, 1)]
    return np.unique(np.round(np.concatenate(faces), 12), axis=0)


def test_support_points_pick_the_corner_that_cancels_the_tipping_torque():
    """A box resting on one bottom corner: its weight tips it about that corner; the
    point that best cancels the torque is the opposite bottom corner. A balanced step
    gets nothing."""
    from stocs_pin.oracle import support_points

    a, h, m, g = 0.05, 0.05, 1.0, 9.81
    cloud = box_cloud(a, h)
    T = 2
    R = np.repeat(np.eye(3)[None], T, axis=0)
    x = np.tile([0.0, 0.0, h], (T, 1))
    corner = int(np.flatnonzero(np.all(np.isclose(cloud, [-a, -a, -h]), axis=1))[0])
    index_sets = [np.array([corner]), np.array([corner])]
    F = np.array([0.0, 0.0, m * g])  # the corner carries the weight: forces balance ...
    b = cloud[corner]
    net_force = np.zeros((T, 3))
    net_torque = np.stack([np.cross(b, F), np.zeros(3)])  # ... torques do not (step 0)
    closest = ClosestPoints(cloud, HalfSpace())
    out = support_points(closest, R, x, index_sets, net_force, net_torque, np.zeros(3), 0.5, m * g, 2 * a,
                         d_max=0.01, uniqueness=0.005, per_step=1)
    assert len(out[0]) == 2 and out[0][0] == corner
    np.testing.assert_allclose(cloud[out[0][1]], [a, a, -h])
    assert list(out[1]) == [corner]
    # Adding normal force at the chosen point reduces the residual torque.
    p = cloud[out[0][1]]
    assert np.linalg.norm(net_torque[0] + np.cross(p, [0, 0, 0.1 * m * g])) < np.linalg.norm(net_torque[0])
    # Two per step: distinct points, both farther than the uniqueness radius apart.
    two = support_points(closest, R, x, index_sets, net_force, net_torque, np.zeros(3), 0.5, m * g, 2 * a,
                         d_max=0.01, uniqueness=0.005, per_step=2)[0]
    assert len(two) == 3 and np.linalg.norm(cloud[two[1]] - cloud[two[2]]) > 0.005
    # Nothing near the plane (d_max) means nothing to add.
    far = support_points(closest, R, x + [0, 0, 0.1], index_sets, net_force, net_torque, np.zeros(3), 0.5,
                         m * g, 2 * a, d_max=0.01, uniqueness=0.005)
    assert list(far[0]) == [corner]


def test_deepest_penetration_answers_again_only_for_the_same_poses():
    """The one-entry memo of deepest_penetration: the same poses (and mode) give the same
    answer without a new query; other poses, the other mode, or the caller's array changed
    in place get a fresh one, and going back is right again."""
    cloud = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, -0.02]])
    closest = ClosestPoints(cloud, HalfSpace([0.0, 0.0, 1.0], 0.0))
    queries = []
    measure = closest._deepest_penetration
    closest._deepest_penetration = lambda *args: queries.append(1) or measure(*args)
    R = np.tile(np.eye(3), (2, 1, 1))
    high = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.03]])
    low = np.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.01]])
    assert closest.deepest_penetration(R, high) == 0.0
    assert closest.deepest_penetration(R, high.copy()) == 0.0 and len(queries) == 1  # the memo
    assert closest.deepest_penetration(R, low, exact=np.True_) == pytest.approx(0.01)
    assert closest.deepest_penetration(R, low, exact=True) == pytest.approx(0.01) and len(queries) == 2
    assert closest.deepest_penetration(R, low) == pytest.approx(0.01) and len(queries) == 3  # the other mode
    low[1, 2] = 0.005  # the caller's array changed in place: a new answer
    assert closest.deepest_penetration(R, low) == pytest.approx(0.015) and len(queries) == 4
    assert closest.deepest_penetration(R, high) == 0.0 and len(queries) == 5
