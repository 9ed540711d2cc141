"""The city's compiled polyline kernels equal the numpy calls they replaced (the oracles below):
resampling by spacing, and the vector map's lane pieces with their boundaries."""

import numpy as np
import pytest

from v4c_env.worlds.city import LANE_WIDTH_M, City, Lane, build_city, resample_by_spacing


def _numpy_resample_by_spacing(points, spacing):
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    points, seg = points[keep], seg[seg > 1e-9]
    if len(points) < 2:
        return np.repeat(points[:1], 2, axis=0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.arange(0.0, s[-1], spacing)
    if s[-1] - target[-1] > 1e-6:
        target = np.append(target, s[-1])
    return np.stack([np.interp(target, s, points[:, k]) for k in range(2)], axis=1)


def _numpy_resample(points, num):
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.linspace(0, s[-1], num)
    return np.stack([np.interp(target, s, points[:, k]) for k in range(2)], axis=1)


def _numpy_lane_pieces(lanes):
    """Each lane cut into pieces of about 20 m, 10 points each, and the boundaries beside them."""
    centres, lefts, rights = [], [], []
    for points in lanes:
        length = np.linalg.norm(np.diff(points, axis=0), axis=1).sum()
        cuts = np.linspace(0, len(points) - 1, max(1, int(round(length / 20.0))) + 1).round().astype(int)
        for a, b in zip(cuts[:-1], cuts[1:]):
            piece = _numpy_resample(points[a : b + 1], 10)
            tangent = np.gradient(piece, axis=0)
            tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
            normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) * (LANE_WIDTH_M / 2)
            centres.append(piece)
            lefts.append(piece + normal)
            rights.append(piece - normal)
    return np.array(centres), np.array(lefts), np.array(rights)


def _random_polyline(rng, n):
    points = np.cumsum(rng.normal(0, rng.choice([0.01, 1.0, 5.0]), (n, 2)), axis=0)
    repeat = rng.random(n) < 0.2  # repeated points: zero-length segments
    repeat[0] = False
    points[repeat] = points[np.nonzero(repeat)[0] - 1]
    return points


@pytest.mark.parametrize("seed", range(6))
def test_resample_by_spacing_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 3, 17, 200):
        points = _random_polyline(rng, n)
        for spacing in (0.5, 1.0, 0.37):
            expected = _numpy_resample_by_spacing(points, spacing)
            assert np.array_equal(resample_by_spacing(points, spacing), expected)
    same = np.zeros((4, 2)) + 3.0  # no length at all: the point twice
    assert np.array_equal(resample_by_spacing(same, 0.5), np.full((2, 2), 3.0))


@pytest.mark.parametrize("seed", [0, 1])
def test_map_lanes_equal_the_numpy_pieces(seed):
    city = build_city(np.random.default_rng(seed), (3, 3), (70.0, 110.0), 0.5, 0.75, 0.15)
    scene_map = city.scene_map()
    centres, lefts, rights = _numpy_lane_pieces([lane.points for lane in city.lanes])
    assert np.array_equal(scene_map.lanes.points[..., :2], centres)
    assert np.array_equal(scene_map.lane_left_boundaries.points[..., :2], lefts)
    assert np.array_equal(scene_map.lane_right_boundaries.points[..., :2], rights)
    assert scene_map.lanes.mask.all() and not scene_map.lanes.points[..., 2].any()
    # A lane's pieces chain into each other, its last into the first piece of each successor lane.
    pieces = [max(1, int(round(np.linalg.norm(np.diff(la.points, axis=0), axis=1).sum() / 20.0))) for la in city.lanes]
    first = np.concatenate([[0], np.cumsum(pieces)[:-1]])
    for li, lane in enumerate(city.lanes):
        chain = scene_map.lane_successors[first[li] : first[li] + pieces[li]]
        assert [row[0] for row in chain[:-1]] == list(range(first[li] + 1, first[li] + pieces[li]))
        assert set(chain[-1][chain[-1] >= 0].tolist()) == {int(first[s]) for s in lane.successors}
        assert (scene_map.lane_is_intersection[first[li] : first[li] + pieces[li]] == lane.is_intersection).all()


def test_lane_pieces_on_awkward_lanes_equal_numpy():
    rng = np.random.default_rng(9)
    lanes = [_random_polyline(rng, n) for n in (2, 3, 9, 60, 301)]
    for n in (42, 44):  # two pieces of 20.5 and 21.5 points: cuts at exact halves, rounded to even
        lanes.append(np.column_stack([np.arange(float(n)), np.zeros(n)]))
    lanes_of = [Lane(p, False) for p in lanes]
    city = City(np.zeros((1, 2)), np.ones(1), [], lanes_of, [], [], [], [], np.zeros((0, 4)), np.zeros((0, 3)), [])
    scene_map = city.scene_map()
    centres, lefts, _ = _numpy_lane_pieces(lanes)
    assert np.array_equal(scene_map.lanes.points[..., :2], centres)
    assert np.array_equal(scene_map.lane_left_boundaries.points[..., :2], lefts)
