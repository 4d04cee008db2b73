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
