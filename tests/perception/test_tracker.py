"""AB3DMOT tracker: backend equality (random and real AV2 streams), scenarios, determinism, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from v4c_env.geometry import wrap_angle
from v4c_env.perception.detections import Detections
from v4c_env.perception.interpolation import fill_gap, interpolate_boxes
from v4c_env.perception.tracker import (
    SweepTracks,
    Tracker,
    TrackerConfig,
    orientation_correction,
    run_tracker,
)
from v4c_env.perf.tracker import detection_stream
from v4c_env.taxonomy import CATEGORY_TO_ID, NUM_CLASSES

CAR = CATEGORY_TO_ID["REGULAR_VEHICLE"]
PED = CATEGORY_TO_ID["PEDESTRIAN"]
T0 = 1_000_000_000


def dets(sweep: int, boxes, classes, scores=None) -> Detections:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    classes = np.broadcast_to(np.asarray(classes, dtype=np.int16), (n,)).copy()
    scores = np.full(n, 0.8) if scores is None else np.asarray(scores, dtype=np.float64)
    return Detections(T0 + sweep * 100_000_000, boxes, classes, scores, np.full(n, -1, np.int32))


def car(x, y, yaw=0.0, z=0.0):
    return [x, y, z, 4.5, 1.9, 1.6, yaw]


def random_stream(seed: int, num_sweeps: int, num_objects: int = 40, fp: int = 15) -> list[Detections]:
    """Moving objects of several classes with noise, 10 % misses, 5 % flipped headings, duplicates
    and false positives; objects appear and leave during the stream."""
    rng = np.random.default_rng(seed)
    cls = rng.choice(
        [CAR, PED, CATEGORY_TO_ID["BOLLARD"], CATEGORY_TO_ID["BUS"], CATEGORY_TO_ID["BICYCLE"]], num_objects
    )
    size = np.column_stack(
        [rng.uniform(0.4, 10, num_objects), rng.uniform(0.4, 2.8, num_objects), rng.uniform(0.8, 3.5, num_objects)]
    )
    pos = np.column_stack([rng.uniform(-50, 50, (num_objects, 2)) + [3000.0, -800.0], rng.uniform(-1, 1, num_objects)])
    vel = np.column_stack([rng.normal(0, 0.6, (num_objects, 2)), np.zeros(num_objects)])
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    start = rng.integers(0, num_sweeps // 2, num_objects)
    stop = start + rng.integers(5, num_sweeps, num_objects)
    out = []
    for t in range(num_sweeps):
        alive = (t >= start) & (t < stop) & (rng.random(num_objects) > 0.1)
        k = int(alive.sum())
        flip = np.pi * (rng.random(k) < 0.05)
        b = np.column_stack(
            [
                pos[alive] + t * vel[alive] + rng.normal(0, 0.15, (k, 3)),
                size[alive] * rng.uniform(0.95, 1.05, (k, 3)),
                wrap_angle(yaw[alive] + rng.normal(0, 0.05, k) + flip),
            ]
        )
        c = cls[alive]
        dup = rng.random(k) < 0.05  # redundant detections of the same object
        b = np.vstack([b, b[dup] + rng.normal(0, 0.2, (int(dup.sum()), 7)) * [1, 1, 0, 0, 0, 0, 1]])
        c = np.concatenate([c, c[dup]])
        nf = rng.poisson(fp)
        fb = np.column_stack(
            [
                rng.uniform(-60, 60, (nf, 2)) + [3000.0, -800.0],
                rng.uniform(-1, 1, nf),
                rng.uniform(0.4, 6, (nf, 3)),
                rng.uniform(-4, 4, nf),
            ]
        )
        fc = rng.integers(0, NUM_CLASSES, nf)
        boxes = np.vstack([b, fb])
        classes = np.concatenate([c, fc])
        order = rng.permutation(len(classes))
        out.append(dets(t, boxes[order], classes[order], rng.uniform(0.05, 1.0, len(classes))))
    return out


def stream_from_scene(scene, seed: int) -> list[Detections]:
    """Detections from a real scene's ground truth: noise, misses (more for few-point objects),
    flipped headings, false positives near the ego."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(scene.num_sweeps):
        seen = scene.valid[t] & (scene.visibility[t] > 0)
        seen &= rng.random(scene.num_tracks) > np.where(scene.visibility[t] < 10, 0.3, 0.05)
        b = scene.boxes[t, seen].copy()
        k = len(b)
        b[:, :3] += rng.normal(0, 0.2, (k, 3))
        b[:, 3:6] *= rng.uniform(0.9, 1.1, (k, 3))
        b[:, 6] = wrap_angle(b[:, 6] + rng.normal(0, 0.08, k) + np.pi * (rng.random(k) < 0.05))
        nf = rng.poisson(20)
        ego = scene.ego_translation[t]
        fb = np.column_stack(
            [
                ego[:2] + rng.uniform(-60, 60, (nf, 2)),
                ego[2] + rng.uniform(-1, 1, nf),
                rng.uniform(0.4, 5, (nf, 3)),
                rng.uniform(-np.pi, np.pi, nf),
            ]
        )
        classes = np.concatenate([scene.class_ids[seen], rng.choice(scene.class_ids, nf)])
        scores = np.concatenate([rng.uniform(0.3, 1, k), rng.uniform(0.05, 0.5, nf)])
        gt = np.concatenate([np.nonzero(seen)[0], np.full(nf, -1)]).astype(np.int32)
        out.append(Detections(int(scene.timestamps_ns[t]), np.vstack([b, fb]), classes.astype(np.int16), scores, gt))
    return out


def assert_same_tracks(stream, check_every: int = 25, config: TrackerConfig | None = None):
    fast, ref = Tracker(config, backend="batched"), Tracker(config, backend="filterpy")
    for i, d in enumerate(stream):
        a, b = fast.step(d), ref.step(d)
        np.testing.assert_array_equal(a.track_ids, b.track_ids, err_msg=f"sweep {i}")
        np.testing.assert_array_equal(a.class_ids, b.class_ids)
        np.testing.assert_array_equal(a.hits, b.hits)
        for name in ("boxes", "scores", "velocities"):
            np.testing.assert_allclose(
                getattr(a, name), getattr(b, name), rtol=0, atol=1e-9, err_msg=f"{name} at sweep {i}"
            )
        assert len(fast.fills) == len(ref.fills)
        for fa, fb in zip(fast.fills, ref.fills):
            assert fa.sweep_index == fb.sweep_index and fa.timestamp_ns == fb.timestamp_ns
            np.testing.assert_array_equal(fa.track_ids, fb.track_ids)
            np.testing.assert_allclose(fa.boxes, fb.boxes, rtol=0, atol=1e-9)
            np.testing.assert_allclose(fa.velocities, fb.velocities, rtol=0, atol=1e-9)
        if i % check_every == 0 or i == len(stream) - 1:
            sa, sb = fast.state(), ref.state()
            np.testing.assert_array_equal(sa.track_ids, sb.track_ids)
            np.testing.assert_array_equal(sa.time_since_update, sb.time_since_update)
            np.testing.assert_allclose(sa.x, sb.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(sa.P, sb.P, rtol=0, atol=1e-9)
            ha, hb = fast.history(), ref.history()
            np.testing.assert_array_equal(ha.valid, hb.valid)
            np.testing.assert_array_equal(ha.interpolated, hb.interpolated)
            np.testing.assert_array_equal(ha.timestamps_ns, hb.timestamps_ns)
            np.testing.assert_allclose(ha.boxes, hb.boxes, rtol=0, atol=1e-9)
    return fast


# -- backend equality --------------------------------------------------------------------------------


def test_backends_identical_on_long_random_stream():
    tracker = assert_same_tracks(random_stream(seed=3, num_sweeps=400))
    assert tracker.num_sweeps == 400


def test_backends_identical_on_benchmark_stream():
    assert_same_tracks(detection_stream(num_sweeps=150, seed=1))


@pytest.mark.parametrize(
    "config",
    [
        TrackerConfig(max_gap=1),  # gaps longer than max_gap are not filled
        TrackerConfig(max_age=5, max_gap=4, history=3),  # fills older than the history ring
        TrackerConfig(max_age=5, max_gap=3, history=8),  # gaps of 1..3 sweeps, one short of max_age
        TrackerConfig(max_gap=50),  # longer than any gap a live track can have (max_age - 1)
    ],
)
def test_backends_identical_with_other_gap_and_history_settings(config):
    assert_same_tracks(random_stream(seed=5, num_sweeps=120), check_every=10, config=config)


def test_backends_identical_on_real_av2_streams(av2_scenes):
    for i, scene in enumerate(av2_scenes):
        stream = stream_from_scene(scene, seed=10 + i)
        assert np.mean([len(d) for d in stream]) > 60  # real density
        tracker = assert_same_tracks(stream)
        assert tracker.num_sweeps == scene.num_sweeps


def test_real_stream_tracks_follow_ground_truth(av2_scenes):
    # On noisy real detections, most visible vehicles keep one track id over the log (small objects
    # fragment: with 0.2 m noise their 3-D IoU with the prediction often falls under 0.1).
    scene = av2_scenes[0]
    log = run_tracker(stream_from_scene(scene, seed=0))
    assert len(log) == scene.num_sweeps
    flat = log.flat()
    assert flat["interpolated"].any()
    assert (flat["scores"] >= 0).all() and (flat["scores"] <= 1).all()
    ids_per_object = []
    for n in np.nonzero(scene.boxes[..., 3].max(axis=0) > 3.5)[0]:
        ids = set()
        for t, sweep in enumerate(log.sweeps):
            if not (scene.valid[t, n] and scene.visibility[t, n] >= 10) or not len(sweep):
                continue
            d = np.linalg.norm(sweep.boxes[:, :2] - scene.boxes[t, n, :2], axis=1)
            j = int(np.argmin(d))
            if d[j] < 0.7 and sweep.class_ids[j] == scene.class_ids[n]:
                ids.add(int(sweep.track_ids[j]))
        if ids:
            ids_per_object.append(len(ids))
    assert np.median(ids_per_object) == 1


# -- scenarios ---------------------------------------------------------------------------------------


def test_two_crossing_objects_keep_their_ids():
    # Two cars on perpendicular paths through the same point at the same sweep.
    tracker = Tracker()
    seen: dict[int, list[int]] = {0: [], 1: []}
    for t in range(30):
        a = car(-15 + t, 0.0, 0.0)  # 1 m/sweep east
        b = car(0.0, -15 + t, math.pi / 2)  # 1 m/sweep north
        out = tracker.step(dets(t, [a, b], CAR))
        for obj, truth in enumerate((a, b)):
            # at the crossing sweep both sit at the origin: the heading tells them apart
            gap = np.linalg.norm(out.boxes[:, :2] - truth[:2], axis=1) + np.abs(wrap_angle(out.boxes[:, 6] - truth[6]))
            j = int(np.argmin(gap))
            seen[obj].append(int(out.track_ids[j]))
    assert set(seen[0]) == {0} and set(seen[1]) == {1}
    np.testing.assert_allclose(tracker.state().x[:, 7:9], [[1, 0], [0, 1]], atol=1e-3)


def test_object_missed_for_two_sweeps_keeps_id_and_past_is_interpolated():
    tracker = Tracker()
    boxes = {t: car(2.0 * t, 0.5 * t, 0.2) for t in range(16)}
    for t in range(16):
        out = tracker.step(dets(t, [boxes[t]] if t not in (10, 11) else [], CAR))
        if t in (10, 11):
            assert len(out) == 0
            assert tracker.state().track_ids.tolist() == [0]
        else:
            assert out.track_ids.tolist() == [0]
        if t == 9:
            before = out.boxes[0]
        if t == 12:
            after = out.boxes[0]
            fills = tracker.fills
            hist = tracker.history(horizon=13)
    assert [f.sweep_index for f in fills] == [10, 11]
    assert all(f.track_ids.tolist() == [0] and f.interpolated.all() for f in fills)
    np.testing.assert_allclose(fills[0].boxes[0], interpolate_boxes(before, after, 1 / 3), atol=1e-12)
    np.testing.assert_allclose(fills[1].boxes[0], interpolate_boxes(before, after, 2 / 3), atol=1e-12)
    np.testing.assert_allclose(fills[0].velocities[0], (after[:3] - before[:3]) / 3 * 10, atol=1e-12)
    assert fills[0].timestamp_ns == T0 + 10 * 100_000_000
    # History at sweep 12: sweeps 0..12, all valid, 10 and 11 interpolated.
    assert hist.valid.all()
    assert hist.interpolated[0].nonzero()[0].tolist() == [10, 11]
    np.testing.assert_allclose(hist.boxes[0, 10], fills[0].boxes[0])
    np.testing.assert_allclose(hist.boxes[0, 12], after)
    np.testing.assert_array_equal(hist.timestamps_ns, T0 + np.arange(13) * 100_000_000)
    # The fill is close to where the object really was.
    assert np.linalg.norm(hist.boxes[0, 10, :2] - np.array(boxes[10][:2])) < 0.5
    # The whole-log view has the fills in the earlier sweeps.
    log = run_tracker([dets(t, [boxes[t]] if t not in (10, 11) else [], CAR) for t in range(16)])
    assert [len(s) for s in log.sweeps] == [1] * 16
    assert log.sweeps[10].interpolated.tolist() == [True]
    assert log.sweeps[9].interpolated.tolist() == [False]
    assert set(log.flat()["track_ids"].tolist()) == {0}


def test_track_ends_after_three_missed_sweeps():
    tracker = Tracker()
    for t in range(14):
        missed = t in (10, 11, 12)
        out = tracker.step(dets(t, [] if missed else [car(1.0 * t, 0.0)], CAR))
        if t == 11:
            assert tracker.state().track_ids.tolist() == [0]  # two misses: still alive
        if t == 12:
            assert len(tracker.state().track_ids) == 0  # third miss: gone
    assert out.track_ids.tolist() == [1]  # the object comes back as a new track
    assert tracker.fills == ()
    assert tracker.history().valid[0].sum() == 1


def test_classes_are_tracked_separately_and_ids_are_global():
    tracker = Tracker()
    for t in range(5):
        out = tracker.step(dets(t, [car(t, 0), car(t, 0)], [CAR, PED]))
        assert out.track_ids.tolist() == [0, 1]
        assert out.class_ids.tolist() == [CAR, PED]


def test_nearly_aligned_pairs_take_the_vertex_kernel_and_match_the_reference():
    # relative yaws of 1e-7 rad: the compiled step defers these IoUs to boxes.paired_iou_3d
    stream = [
        dets(t, [car(0.3 * t, 0.0, 1e-7 * (t % 2)), car(20.0, 3.0, math.pi / 2 + 3e-7 * (t % 3))], CAR)
        for t in range(6)
    ]
    tracker = assert_same_tracks(stream, check_every=1)
    assert tracker.step(dets(6, [car(1.8, 0.0, 2e-7)], CAR)).track_ids.tolist() == [0]


def test_orientation_flip_and_seam_keep_the_track():
    tracker = Tracker()
    yaws = [math.pi - 0.02, -math.pi + 0.01, math.pi - 0.01, 0.01 + 0.0, math.pi - 0.015]
    # sweep 3 observes the reversed heading (a detector's flip), the others straddle the seam
    yaws[3] = wrap_angle(yaws[2] + math.pi + 0.01)
    for t, yaw in enumerate(yaws):
        out = tracker.step(dets(t, [car(-0.5 * t, 0.0, yaw)], CAR))
        assert out.track_ids.tolist() == [0]
        assert -math.pi <= out.boxes[0, 6] < math.pi
        # the updated heading stays within a few degrees of the observation's axis
        diff = abs(wrap_angle(out.boxes[0, 6] - yaw))
        assert min(diff, math.pi - diff) < 0.05


def test_score_is_mean_of_matched_detection_scores_and_velocity_in_m_per_s():
    tracker = Tracker()
    scores = [0.9, 0.5, 0.7, 0.3]
    for t, s in enumerate(scores):
        out = tracker.step(dets(t, [car(0.8 * t, 0.0)], CAR, [s]))
        assert out.scores[0] == pytest.approx(np.mean(scores[: t + 1]))
        assert out.hits[0] == t + 1
    assert out.velocities[0, 0] == pytest.approx(tracker.state().x[0, 7] * 10)
    assert 5.0 < out.velocities[0, 0] < 9.0  # 0.8 m per sweep = 8 m/s, the filter converging


def test_first_sweep_output_is_the_detections():
    d = dets(0, [car(1, 2, 4.0), car(30, 2, -1.0)], [CAR, PED], [0.3, 0.6])
    out = Tracker().step(d)
    expected = d.boxes.copy()
    expected[:, 6] = wrap_angle(expected[:, 6])
    np.testing.assert_allclose(out.boxes, expected)
    np.testing.assert_allclose(out.velocities, 0)
    np.testing.assert_allclose(out.scores, [0.3, 0.6])
    np.testing.assert_allclose(Tracker().state().P.shape, (0, 10, 10))


# -- determinism and whole-log runs ------------------------------------------------------------------


def test_deterministic_and_run_tracker_matches_online():
    stream = random_stream(seed=7, num_sweeps=120)
    a, b = run_tracker(stream), run_tracker(stream)
    for sa, sb in zip(a.sweeps, b.sweeps):
        np.testing.assert_array_equal(sa.track_ids, sb.track_ids)
        np.testing.assert_array_equal(sa.boxes, sb.boxes)
    tracker = Tracker()
    fills = 0
    for i, d in enumerate(stream):
        out = tracker.step(d)
        merged = a.sweeps[i]
        live = ~merged.interpolated
        np.testing.assert_array_equal(merged.track_ids[live], out.track_ids)
        fills += sum(len(f) for f in tracker.fills)
        assert np.all(np.diff(merged.track_ids) > 0)  # sorted, one row per track
    flat = a.flat()
    assert flat["interpolated"].sum() == fills > 0
    assert len(flat["track_ids"]) == sum(len(s) for s in a.sweeps)
    assert flat["boxes"].shape == (len(flat["track_ids"]), 7)
    # reset starts over
    tracker.reset()
    assert tracker.num_sweeps == 0
    np.testing.assert_array_equal(tracker.step(stream[0]).track_ids, a.sweeps[0].track_ids)
    # the filterpy backend gives the same whole-log output
    ref = run_tracker(stream[:60], backend="filterpy")
    for sa, sb in zip(a.sweeps[:50], ref.sweeps[:50]):
        np.testing.assert_array_equal(sa.track_ids, sb.track_ids)


def test_history_shapes_and_errors():
    tracker = Tracker(TrackerConfig(history=5))
    for t in range(8):
        tracker.step(dets(t, [car(t, 0)], CAR))
    h = tracker.history()
    assert h.boxes.shape == (1, 5, 7) and h.valid.all() and not h.interpolated.any()
    np.testing.assert_allclose(h.boxes[0, :, 0], np.arange(3, 8), atol=0.2)
    assert tracker.history(horizon=2).boxes.shape == (1, 2, 7)
    assert tracker.history(track_ids=[]).boxes.shape == (0, 5, 7)
    with pytest.raises(ValueError, match="horizon"):
        tracker.history(horizon=6)
    with pytest.raises(ValueError, match="not live"):
        tracker.history(track_ids=[42])
    fresh = Tracker()
    assert len(fresh.history()) == 0
    out = fresh.step(dets(0, [car(0, 0)], CAR))
    h = fresh.history()
    assert h.valid[0].tolist() == [False] * 20 + [True]
    assert (h.timestamps_ns[:20] == 0).all() and h.timestamps_ns[20] == T0
    assert (h.boxes[0, :20] == 0).all()
    assert out.track_ids.tolist() == [0]


@pytest.mark.parametrize("backend", ["batched", "filterpy"])
def test_history_of_unknown_ids_raises(backend):
    tracker = Tracker(backend=backend)
    tracker.step(dets(0, [car(0, 0), car(30, 0)], CAR))
    with pytest.raises(ValueError, match=r"track_ids \[7\] are not live"):
        tracker.history(track_ids=[1, 7])


def test_a_track_in_a_reused_row_has_no_past_of_the_ended_one():
    tracker = Tracker()
    for t in range(6):
        tracker.step(dets(t, [car(t, 0)], CAR))
    for t in range(6, 9):  # missed for max_age sweeps: track 0 ends, its row is free
        tracker.step(dets(t, [], CAR))
    out = tracker.step(dets(9, [car(50, 0)], CAR))
    assert out.track_ids.tolist() == [1]
    h = tracker.history()
    assert h.valid[0].tolist() == [False] * 20 + [True]
    assert (h.boxes[0, :20] == 0).all() and h.boxes[0, 20, 0] == 50


# -- bad input ---------------------------------------------------------------------------------------


def _corrupt(field: str, value, row: int = 0, col: int = 0) -> Detections:
    d = dets(1, [car(0, 0), car(10, 0)], CAR)
    getattr(d, field)[(row, col) if field == "boxes" else row] = value  # arrays stay writable
    return d


@pytest.mark.parametrize("backend", ["batched", "filterpy"])
@pytest.mark.parametrize(
    "bad, field",
    [
        (lambda: _corrupt("boxes", np.nan), "boxes"),
        (lambda: _corrupt("boxes", np.inf, 1, 6), "boxes"),
        (lambda: _corrupt("boxes", -1.0, 0, 4), "boxes"),
        (lambda: _corrupt("boxes", 0.0, 1, 3), "boxes"),
        (lambda: _corrupt("class_ids", NUM_CLASSES), "class_ids"),
        (lambda: _corrupt("class_ids", -1), "class_ids"),
        (lambda: _corrupt("scores", np.nan), "scores"),
        (lambda: _corrupt("scores", np.inf, 1), "scores"),
        (lambda: _corrupt("scores", -0.5), "scores"),
        (
            lambda: Detections(T0 - 5, np.zeros((0, 7)), np.zeros(0, np.int16), np.zeros(0), np.zeros(0, np.int32)),
            "timestamp_ns",
        ),
        (lambda: dets(0, [car(0, 0)], CAR), "timestamp_ns"),  # same timestamp as sweep 0
    ],
)
def test_bad_input_raises_naming_field_and_sweep(bad, field, backend):
    tracker = Tracker(backend=backend)
    tracker.step(dets(0, [car(0, 0)], CAR))
    with pytest.raises(ValueError, match=rf"sweep 1 .*{field}"):
        tracker.step(bad())
    # the failed sweep changed nothing: the next good one is sweep 1
    out = tracker.step(dets(1, [car(1, 0)], CAR))
    assert out.track_ids.tolist() == [0] and tracker.num_sweeps == 2


def test_wrong_shapes_raise():
    d = dets(0, [car(0, 0)], CAR)
    object.__setattr__(d, "boxes", np.zeros((1, 6)))
    with pytest.raises(ValueError, match="sweep 0 .*boxes has shape"):
        Tracker().step(d)


@pytest.mark.parametrize("backend", ["batched", "filterpy"])
def test_empty_sweeps_work(backend):
    tracker = Tracker(backend=backend)
    out = tracker.step(Detections.empty(T0))
    assert len(out) == 0 and out.boxes.shape == (0, 7) and tracker.fills == ()
    tracker.step(dets(1, [car(0, 0)], CAR))
    for t in range(2, 6):
        out = tracker.step(Detections.empty(T0 + t * 100_000_000))
        assert len(out) == 0
    assert len(tracker.state().track_ids) == 0  # aged out after max_age empty sweeps
    log = run_tracker([Detections.empty(T0 + t) for t in range(3)], backend=backend)
    assert [len(s) for s in log.sweeps] == [0, 0, 0]
    assert log.flat()["boxes"].shape == (0, 7)


def test_thousands_of_boxes_in_a_sweep():
    rng = np.random.default_rng(0)
    n = 4000
    boxes = np.column_stack(
        [
            rng.uniform(-150, 150, (n, 2)),
            np.zeros(n),
            rng.uniform(0.3, 5, (n, 2)),
            np.full(n, 1.5),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    classes = rng.integers(0, 4, n)
    tracker = Tracker()
    first = tracker.step(dets(0, boxes, classes))
    assert len(first) == n
    moved = boxes.copy()
    moved[:, 0] += 0.05
    second = tracker.step(dets(1, moved, classes))
    assert len(second) == n
    # nearly every box continues its own track (a few overlapping same-class boxes may swap)
    assert np.mean(second.track_ids < n) > 0.97
    # all on one class, densely packed: every box overlaps many
    dense = np.column_stack(
        [rng.uniform(-20, 20, (2000, 2)), np.zeros(2000), np.full((2000, 3), 2.0), rng.uniform(-np.pi, np.pi, 2000)]
    )
    t2 = Tracker()
    t2.step(dets(0, dense, PED))
    assert len(t2.step(dets(1, dense, PED))) == 2000


def test_config_validation():
    for kwargs in (
        {"iou_threshold": -0.1},
        {"iou_threshold": 0.0},
        {"iou_threshold": float("nan")},
        {"max_age": 0},
        {"max_gap": -1},
        {"history": 0},
        {"sweep_hz": 0.0},
        {"max_age": 2.5},
        {"iou_threshold": "0.1"},
        {"sweep_hz": None},
    ):
        with pytest.raises(ValueError, match="TrackerConfig"):
            TrackerConfig(**kwargs)
    with pytest.raises(TypeError):
        TrackerConfig(min_hits=3)  # unknown keys are errors
    with pytest.raises(ValueError, match="backend"):
        Tracker(backend="gpu")
    # no interpolation when max_gap = 0
    tracker = Tracker(TrackerConfig(max_gap=0))
    for t in range(6):
        tracker.step(dets(t, [] if t in (2, 3) else [car(t, 0)], CAR))
        assert tracker.fills == ()
    assert tracker.history().valid[0, -6:].tolist() == [True, True, False, False, True, True]


# -- building blocks ---------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.floats(-3 * math.pi, 3 * math.pi), st.floats(-3 * math.pi, 3 * math.pi))
def test_orientation_correction(pred, obs):
    p, o = orientation_correction(pred, obs)
    assert -math.pi <= o < math.pi
    assert abs(float(o) - float(p)) <= math.pi / 2 + 1e-9  # innovation within 90 degrees
    # p is the prediction's axis (theta or theta + pi), modulo 2 pi
    d = wrap_angle(float(p) - pred)
    assert min(abs(d), abs(abs(d) - math.pi)) < 1e-9
    assert -math.pi <= wrap_angle(p) < math.pi


def test_interpolation_takes_the_short_arc():
    a = np.array([0, 0, 0, 4, 2, 1.5, math.pi - 0.1])
    b = np.array([3, 0, 0, 4, 2, 1.5, -math.pi + 0.1])
    mid = interpolate_boxes(a, b, 0.5)
    assert abs(abs(mid[6]) - math.pi) < 1e-12 and mid[0] == 1.5
    # a reversed heading across the gap is a detector flip, not a U-turn in 0.3 s
    flipped = b.copy()
    flipped[6] = 0.2
    quarter = interpolate_boxes(a, flipped, 0.25)
    turn = wrap_angle(0.2 + math.pi - a[6])  # the axis rotates by 0.3 rad
    assert quarter[6] == pytest.approx(wrap_angle(a[6] + 0.25 * turn))
    assert interpolate_boxes(a, flipped, 0.25, reversible=False)[6] == pytest.approx(
        wrap_angle(a[6] + 0.25 * wrap_angle(0.2 - a[6]))
    )
    filled = fill_gap(a, b, 2)
    assert filled.shape == (2, 7)
    np.testing.assert_allclose(filled[:, 0], [1, 2])
    assert fill_gap(np.stack([a, b]), np.stack([b, a]), 1).shape == (1, 2, 7)
    with pytest.raises(ValueError):
        fill_gap(a, b, -1)


def test_sweep_tracks_concatenate_sorts_by_id():
    e = SweepTracks.empty(3, 7)
    one = SweepTracks(
        3,
        7,
        np.array([5]),
        np.ones((1, 7)),
        np.array([1], np.int16),
        np.array([0.5]),
        np.zeros((1, 3)),
        np.array([2]),
        np.array([True]),
    )
    two = SweepTracks(
        3,
        7,
        np.array([2]),
        np.zeros((1, 7)),
        np.array([1], np.int16),
        np.array([0.4]),
        np.zeros((1, 3)),
        np.array([1]),
        np.array([False]),
    )
    merged = SweepTracks.concatenate([e, one, two])
    assert merged.track_ids.tolist() == [2, 5] and merged.interpolated.tolist() == [False, True]


def test_not_detections_raises():
    with pytest.raises(ValueError, match="sweep 0 .*expected a Detections"):
        Tracker().step({"boxes": np.zeros((0, 7))})


def test_fill_timestamps_with_short_history():
    tracker = Tracker(TrackerConfig(history=1))
    for t in range(5):
        tracker.step(dets(t, [] if t in (2, 3) else [car(t, 0)], CAR))
    assert [(f.sweep_index, f.timestamp_ns) for f in tracker.fills] == [(2, T0 + 200_000_000), (3, T0 + 300_000_000)]
    assert tracker.history().valid.shape == (1, 1)


@st.composite
def tie_heavy_streams(draw):
    """Short streams on a coarse grid of positions, sizes and headings (seam and flips included), so
    that exact duplicates, IoU ties and contested matches are common."""
    sweeps = draw(st.integers(1, 12))
    out = []
    for t in range(sweeps):
        k = draw(st.integers(0, 6))
        boxes = [
            [
                draw(st.sampled_from([0.0, 0.5, 1.0, 3.0])),
                draw(st.sampled_from([0.0, 0.5, 2.0])),
                0.0,
                draw(st.sampled_from([1.0, 4.0])),
                draw(st.sampled_from([1.0, 2.0])),
                1.5,
                draw(st.sampled_from([0.0, math.pi / 2, -math.pi, math.pi - 1e-9, 3.0, -2.0])),
            ]
            for _ in range(k)
        ]
        classes = [draw(st.sampled_from([CAR, PED])) for _ in range(k)]
        scores = [draw(st.sampled_from([0.2, 0.9])) for _ in range(k)]
        out.append(dets(t, boxes, classes, scores))
    return out


@settings(max_examples=40, deadline=None)
@given(tie_heavy_streams())
def test_backends_identical_on_tie_heavy_streams(stream):
    assert_same_tracks(stream, check_every=1)


def test_gap_fill_across_a_heading_flip_keeps_the_box_axis():
    tracker = Tracker()
    for t in range(6):
        yaw = 0.3 if t < 5 else 0.3 + math.pi  # re-detected after the gap with a reversed heading
        tracker.step(dets(t, [] if t == 4 else [car(1.0 * t, 0.0, yaw)], CAR))
    (fill,) = tracker.fills
    assert fill.sweep_index == 4
    assert abs(wrap_angle(fill.boxes[0, 6] - 0.3)) < 0.05  # not a 90-degree sideways box


@pytest.mark.parametrize("backend", ["batched", "filterpy"])
def test_copied_and_pickled_trackers_continue_identically(backend):
    import copy
    import pickle

    stream = random_stream(seed=11, num_sweeps=60)
    tracker = Tracker(backend=backend)
    for d in stream[:30]:
        tracker.step(d)
    clones = [copy.deepcopy(tracker), pickle.loads(pickle.dumps(tracker))]
    for d in stream[30:]:
        out = tracker.step(d)
        for clone in clones:
            other = clone.step(d)
            np.testing.assert_array_equal(out.track_ids, other.track_ids)
            np.testing.assert_array_equal(out.boxes, other.boxes)
    for clone in clones:
        np.testing.assert_array_equal(clone.history().boxes, tracker.history().boxes)
        np.testing.assert_array_equal(clone.state().P, tracker.state().P)
