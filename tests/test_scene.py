"""The scene model and the ground-truth side of the forecasting protocol, on hand-built scenes."""

import numpy as np
import pytest

from v4c_env.scene import Scene, SceneMap, forecast_frames, motion_profile
from v4c_env.taxonomy import CATEGORY_TO_ID, LINEAR, NON_LINEAR, STATIC


def make_scene(xy, present, class_name="REGULAR_VEHICLE"):
    """A scene of one track per column of xy (T, N, 2); present (T, N) bool."""
    xy = np.asarray(xy, float)
    t, n = xy.shape[:2]
    boxes = np.zeros((t, n, 7))
    boxes[..., :2] = xy
    boxes[..., 3:6] = (4.0, 2.0, 1.5)
    valid = np.asarray(present, bool)
    boxes[~valid] = 0
    return Scene(
        scene_id="hand",
        city="none",
        timestamps_ns=np.arange(t, dtype=np.int64) * 100_000_000,
        ego_translation=np.zeros((t, 3)),
        ego_rotation=np.repeat(np.eye(3)[None], t, axis=0),
        boxes=boxes,
        velocities=np.zeros((t, n, 3)),
        valid=valid,
        visibility=valid.astype(np.int32) * 10,
        track_ids=np.array([f"t{i}" for i in range(n)], dtype=object),
        class_ids=np.full(n, CATEGORY_TO_ID[class_name], dtype=np.int16),
        map=SceneMap.empty(),
    )


def test_frames_are_every_fifth_sweep_and_futures_stop_at_the_first_gap():
    t = 41  # 9 frames at 2 Hz
    xy = np.zeros((t, 1, 2))
    xy[:, 0, 0] = np.arange(t) * 0.5  # 5 m/s along x
    present = np.ones((t, 1), bool)
    present[15, 0] = False  # frame 3 is missing
    frames = forecast_frames(make_scene(xy, present))
    assert frames.sweeps.tolist() == [0, 5, 10, 15, 20, 25, 30, 35, 40]
    assert frames.num_future[:, 0].tolist() == [2, 1, 0, 0, 4, 3, 2, 1, 0]
    np.testing.assert_allclose(frames.future_xy[0, 0, :2, 0], [2.5, 5.0])
    assert (frames.future_xy[0, 0, 2:] == 0).all()
    assert frames.profile[2, 0] == -1 and frames.profile[4, 0] == LINEAR


def test_invisible_boxes_do_not_count():
    xy = np.zeros((11, 1, 2))
    scene = make_scene(xy, np.ones((11, 1), bool))
    visibility = scene.visibility.copy()
    visibility[5] = 0
    scene = Scene(**{**scene.__dict__, "visibility": visibility})
    frames = forecast_frames(scene)
    assert frames.present[:, 0].tolist() == [True, False, True]
    assert frames.num_future[0, 0] == 0


def test_motion_profiles_follow_the_official_rules():
    current = np.zeros((3, 2))
    future = np.zeros((3, 6, 2))
    steps = np.arange(1, 7) * 0.5
    future[1, :, 0] = steps * 10  # 10 m/s straight
    future[2, :, 0] = steps * 10
    future[2, :, 1] = (steps * 4) ** 2 / 4  # curving away
    classes = np.full(3, CATEGORY_TO_ID["REGULAR_VEHICLE"])
    out = motion_profile(current, future, np.full(3, 6), classes)
    assert out.tolist() == [STATIC, LINEAR, NON_LINEAR]


def test_motion_profile_matches_the_official_code_on_random_agents():
    utils = pytest.importorskip("av2.evaluation.forecasting.utils")
    from av2.evaluation.forecasting.constants import CATEGORY_TO_VELOCITY_M_PER_S

    from v4c_env.taxonomy import CATEGORIES

    rng = np.random.default_rng(0)
    m = 400
    current = rng.normal(0, 5, (m, 2))
    future = current[:, None] + np.cumsum(rng.normal(0, 1.5, (m, 6, 2)) * rng.uniform(0, 2, (m, 1, 1)), axis=1)
    n = rng.integers(1, 7, m)
    classes = rng.integers(0, len(CATEGORIES), m)
    ours = motion_profile(current, future, n, classes)
    names = {"static": STATIC, "linear": LINEAR, "non-linear": NON_LINEAR}
    for i in range(m):
        agent = {
            "current_translation_m": current[i],
            "future_translation_m": future[i, : n[i]],
            "name": CATEGORIES[classes[i]],
        }
        agent["velocity_m_per_s"] = utils.agent_velocity_m_per_s(agent)
        assert names[utils.trajectory_type(agent, CATEGORY_TO_VELOCITY_M_PER_S)] == ours[i]


def test_bad_scenes_are_rejected_with_the_field_named():
    xy = np.zeros((3, 1, 2))
    scene = make_scene(xy, np.ones((3, 1), bool))
    boxes = scene.boxes.copy()
    boxes[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="boxes"):
        Scene(**{**scene.__dict__, "boxes": boxes})
    with pytest.raises(ValueError, match="timestamps_ns"):
        Scene(**{**scene.__dict__, "timestamps_ns": np.zeros(3, dtype=np.int64)})
    with pytest.raises(ValueError, match="class_ids"):
        Scene(**{**scene.__dict__, "class_ids": np.array([99], dtype=np.int16)})


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.longdouble])
def test_a_scene_of_another_float_dtype_is_widened_to_float64_and_runs_through_the_env(dtype):
    import dataclasses

    import gymnasium as gym

    import v4c_env  # noqa: F401

    t = 41
    xy = np.zeros((t, 2, 2))
    xy[:, 0, 0] = np.arange(t) * 0.5
    xy[:, 1, 1] = 8.0
    wide = make_scene(xy, np.ones((t, 2), bool))
    narrow = dataclasses.replace(wide, boxes=wide.boxes.astype(dtype), velocities=wide.velocities.astype(dtype))
    assert narrow.boxes.dtype == np.float64 and narrow.velocities.dtype == np.float64
    np.testing.assert_array_equal(narrow.boxes, wide.boxes.astype(dtype).astype(np.float64))
    rewards = []
    for scene in (wide, narrow):
        env = gym.make("V4CForecast-v0", scenes=(scene,), max_tracks=4, max_map_polylines=4)
        obs, _ = env.reset(seed=0)
        space = env.action_space
        action = {"trajectories": np.zeros(space["trajectories"].shape, np.float32)}
        action["scores"] = np.ones(space["scores"].shape, np.float32)
        rewards.append(env.step(action)[1])
    assert rewards[0] == rewards[1]  # the positions are exact in every dtype tried
