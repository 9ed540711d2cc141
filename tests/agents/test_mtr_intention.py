"""Intention points: deterministic k-means and per-group fitting from target endpoints."""

from __future__ import annotations

import numpy as np
import pytest

from agents.mtr.data import collect_frames
from agents.mtr.intention import NUM_GROUPS, endpoints, fit_intentions, kmeans
from v4c_env.taxonomy import GROUPS
from v4c_env.worlds import synthetic


def _blobs(seed=0):
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [20.0, 0.0], [10.0, 15.0]])
    return centres, np.concatenate([c + rng.normal(0, 0.3, (50, 2)) for c in centres])


def test_kmeans_finds_separated_clusters():
    centres, points = _blobs()
    found = kmeans(points, 3, seed=0)
    dist = np.linalg.norm(found[:, None] - centres[None], axis=-1)
    assert np.all(dist.min(axis=0) < 0.2)  # every true centre has a centre within 0.2 m


def test_kmeans_is_deterministic_and_ordered():
    _, points = _blobs(1)
    a, b = kmeans(points, 7, seed=3), kmeans(points, 7, seed=3)
    np.testing.assert_array_equal(a, b)
    radius = np.round(np.hypot(a[:, 0], a[:, 1]), 6)
    assert np.all(np.diff(radius) >= 0)  # sorted by distance from the origin


def test_kmeans_caps_centres_at_distinct_points():
    points = np.array([[1.0, 1.0], [1.0, 1.0], [2.0, 0.0]])
    found = kmeans(points, 64)
    assert found.shape == (2, 2)
    assert {tuple(p) for p in found} == {(1.0, 1.0), (2.0, 0.0)}


@pytest.mark.parametrize(
    "points, k, message",
    [(np.zeros((0, 2)), 3, "non-empty"), (np.zeros((4, 3)), 3, r"\(N, 2\)"), (np.full((2, 2), np.nan), 1, "NaN"),
     (np.zeros((4, 2)), 0, "k must")],
)  # fmt: skip
def test_kmeans_bad_inputs(points, k, message):
    with pytest.raises(ValueError, match=message):
        kmeans(points, k)


def test_endpoints_are_full_futures_in_agent_frame(frames):
    xy, groups = endpoints(frames)
    full = sum(int((f.targets["matched"] & f.targets["future_mask"].all(1)).sum()) for f in frames)
    assert xy.shape == (full, 2) and groups.shape == (full,)
    # A 3 s endpoint of a vehicle in its own frame lies ahead of it, not tens of metres behind.
    assert np.all(np.abs(xy) < 60)


def test_moving_vehicle_endpoints_lie_ahead_in_the_agent_frame():
    """With a track history (frames after the first: the scene's first sweep has no motion yet), the
    endpoints of moving vehicles lie ahead (x > |y|) at their displacement's distance from the agent."""
    scene = synthetic.generate_scene("train", 0, synthetic.SyntheticWorldConfig(num_sweeps=41))
    frames = collect_frames(1, "many_to_one_past", seed=0, scenes=(scene,), perception="valeo4cast", max_tracks=32,
                            max_map_polylines=8)[1:]  # fmt: skip
    xy, groups = endpoints(frames)
    moving = (groups == GROUPS.index("vehicle")) & (np.linalg.norm(xy, axis=1) > 5)
    assert moving.sum() >= 5
    assert (xy[moving, 0] > np.abs(xy[moving, 1])).mean() >= 0.8
    # distances are those of the futures from the tracks' current positions (origin at the agent)
    dist = []
    for f in frames:
        full = f.targets["matched"] & f.targets["future_mask"].all(axis=1)
        last = np.array([np.flatnonzero(m)[-1] for m in f.obs["tracks_mask"][full].astype(bool)], dtype=np.int64)
        now = f.obs["tracks"][full][np.arange(full.sum()), last, :2]
        dist.append(np.linalg.norm(f.targets["future"][full][:, -1] - now, axis=1))
    np.testing.assert_allclose(np.linalg.norm(xy, axis=1), np.concatenate(dist), atol=1e-3)


def test_fit_intentions_per_group(frames):
    points, mask = fit_intentions(frames, num_points=4, seed=0)
    assert points.shape == (NUM_GROUPS, 4, 2) and mask.shape == (NUM_GROUPS, 4)
    assert mask.any(axis=1).all()  # every group has a query
    xy, groups = endpoints(frames)
    for g in range(NUM_GROUPS):
        distinct = len(np.unique(xy[groups == g], axis=0))
        assert mask[g].sum() == (min(4, distinct) if distinct else 1)
        if not distinct:
            np.testing.assert_array_equal(points[g, 0], [0.0, 0.0])  # no data: the stationary point
    again = fit_intentions(frames, num_points=4, seed=0)
    np.testing.assert_array_equal(points, again[0])
