"""V4CForecastEnv: end-to-end forecasting on imperfect perception, as a Gymnasium environment.

The class composes the parts: `Episode.build` at reset (episode.py), then per frame `frame_state`
and `observe` (observation.py), `frame_info` (targets.py), `check_action` and `frame_predictions`
(actions.py). Its own state is the episode, the current frame, the tracker and the forecasts so far.
"""

from __future__ import annotations

from collections import OrderedDict

import gymnasium as gym
import numpy as np

from v4c_env.env.actions import action_space, check_action, concatenate, frame_predictions, official
from v4c_env.env.config import EnvConfig
from v4c_env.env.episode import Episode, FrameState, MapArrays, SceneTruth
from v4c_env.env.observation import frame_state, observation_space, observe
from v4c_env.env.targets import frame_info
from v4c_env.env.view import FrameView, frame_view
from v4c_env.geometry import FRAME_STRIDE
from v4c_env.metrics.forecasting import GroundTruthAgents, PredictionArrays, headline_metrics
from v4c_env.metrics.forecasting_core import ScoredTruth, evaluate_scored
from v4c_env.perception.config import PerceptionConfig
from v4c_env.perception.detector import detect_scene
from v4c_env.perception.tracker import Tracker, TrackerConfig
from v4c_env.scene import Scene
from v4c_env.worlds import SceneSource


class V4CForecastEnv(gym.Env):
    """Forecast the futures of tracked objects from the imperfect pasts a detector and tracker give.

    ## Description

    The modular end-to-end forecasting pipeline of Valeo4Cast: each episode is one scene (a synthetic
    city by default, or a real Argoverse 2 log). Its ground truth goes through a simulated LiDAR
    detector (three models, ensembled; `PerceptionConfig`) and the AB3DMOT tracker with gap
    interpolation, online at 10 Hz. At every 2 Hz frame of the Argoverse 2 end-to-end forecasting
    protocol the agent sees the tracked pasts and forecasts every track; the forecasts are scored
    against the ground truth with the official metric (mAP_f), misses and false positives included.

    ## Action Space

    `Dict`: `trajectories` `Box(-bound, bound, (max_tracks, K, 6, 2), float32)`, the positions at
    +0.5 ... +3.0 s of each mode in metres, in the ego frame of the current sweep; `scores`
    `Box(0, 1, (max_tracks, K), float32)`, the modes' scores (the metric ranks modes by them; they
    need not sum to 1). Slot i answers track slot i of the observation; padded slots are ignored. A
    live slot needs a positive score somewhere.

    ## Observation Space

    `Dict`, everything in the ego frame of the current sweep (x forward, y left), padded with masks,
    never NaN; tracks are sorted nearest to the ego first and fill slots 0..n-1 (map polylines too,
    nearest first), padding after them. Features are `FEATURES` = x, y, heading, vx, vy, length,
    width, height.

    - `tracks` (max_tracks, history_steps, 8) float32, oldest step first, the last one now;
      `tracks_mask` (max_tracks, history_steps) int8: the track has a box at that step (detected or
      interpolated across a short gap).
    - `track_valid` (max_tracks,) int8; `track_class` (max_tracks,) int64, index into
      taxonomy.CATEGORIES; `track_score` (max_tracks,) float32, the mean detection score;
      `track_id` (max_tracks,) int64, stable over the episode.
    - `ego` (history_steps, 8) float32 and `ego_mask` (history_steps,) int8.
    - with `include_map`: `map` (max_map_polylines, map_points, 2) float32, `map_mask`
      (max_map_polylines, map_points) int8, `map_type` (max_map_polylines,) int64 (index into
      `MAP_TYPES`), the polylines nearest the ego.

    ## Rewards

    A Python float per step for the forecasts of the step's frame (`reward="frame_map"`): the mAP_f of
    the official metric on that frame alone, the nanmean over its (profile, class) cells, 0 when no
    ground truth is in range. Ignoring a track costs recall, a wild forecast costs both recall and
    precision, and a false positive costs precision in the profile of its top-scored mode, as in the
    challenge; the mean reward of an episode ranks forecasters as the episode's mAP_f does.

    ## Starting State

    The first 2 Hz frame of a scene drawn with `self.np_random` (its past is only the current sweep;
    the rest is masked). `reset(options={"scene_index": i})` picks scene i.

    ## Episode End

    Terminated after the last frame that still has ground-truth futures (about 31 steps for a 15.5 s
    log). There is no truncation.

    ## Info

    Every `reset` and `step` returns, for the observation it returns: `frame`, `sweep`,
    `timestamp_ns`, `num_tracks` (tracks output by the tracker), `overflow` (tracks beyond
    max_tracks), and (with `include_targets`) `targets[strategy]` for each of
    `matching.STRATEGIES`: `matched` (max_tracks,) bool, `gt_class` (max_tracks,) int64 (-1
    unmatched), `distance` (max_tracks,) float32 (inf unmatched), `future` (max_tracks, 6, 2)
    float32 and `future_mask` (max_tracks, 6) bool (the 2 Hz ground-truth future of the protocol,
    ego frame), `future_10hz` (max_tracks, 30, 2) and `future_10hz_mask` (max_tracks, 30). A
    `step` adds `frame_metrics` (the frame's mAP_f, ADE, FDE) and, at the end, `episode_metrics`:
    mAP_f, non-linear mAP_f, ADE, FDE of the episode's forecasts, identical to `v4c evaluate` on
    them.

    ## Public accessors

    `scene`, `scene_count`, `episode` (the frozen `Episode` of the current reset: scene, detections,
    frames, ground truth), `current_frame` (the `FrameState` of the observation last returned),
    `perception` (used from the next reset; `set_perception` changes it), `frame_view()` (what
    `render` draws: a `FrameView` with the tracks, ground truth, map and forecasts in the ego
    frame), `episode_ground_truth()`, `episode_predictions()`,
    `official_predictions()`, `episode_metrics()`.

    ## Rendering

    `render_mode="rgb_array"`: `render()` is a (640, 640, 3) uint8 bird's-eye image of
    `frame_view()` (env/render.py): after a step, the frame the action answered, its forecasts drawn
    from the tracked boxes, with the ground truth, the map, track ids, top-mode scores, the scene
    time, a legend and a scale bar. `v4c render` writes an episode of them as a .gif or .mp4.

    ## Arguments

    See `EnvConfig`: `gym.make("V4CForecast-v0", scenes="av2:/data/val", perception="noisy",
    num_modes=6, max_tracks=64, include_map=False, render_mode="rgb_array")`.

    ## Version History

    - v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, render_mode: str | None = None, **kwargs):
        self.config = EnvConfig.from_kwargs(**kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._source = SceneSource(self.config.scenes, self.config.num_scenes, self.config.scene_cache)
        self._perception = self.config.perception_config
        self._tracker = Tracker(TrackerConfig(history=self.config.history_steps))
        self._episode: Episode | None = None
        self._map: MapArrays | None = None  # the last episode's map, reused by the next on the same map
        self._truths: OrderedDict[int, SceneTruth] = OrderedDict()  # by scene index, the last scene_cache
        self._state: FrameState | None = None  # the frame of the last observation returned
        self._answered: tuple[FrameState, PredictionArrays] | None = None  # the last step's frame, forecasts
        self._predictions: list[PredictionArrays] = []  # index = episode frame
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config)

    # ------------------------------------------------------------------ accessors

    def set_perception(self, perception: str | PerceptionConfig) -> None:
        """Use another perception configuration from the next reset on (noise schedules)."""
        self._perception = (
            perception if isinstance(perception, PerceptionConfig) else PerceptionConfig.preset(perception)
        )

    @property
    def perception(self) -> PerceptionConfig:
        """The perception configuration the next reset uses."""
        return self._perception

    @property
    def scene_count(self) -> int:
        """How many scenes `reset(options={"scene_index": i})` can pick from."""
        return len(self._source)

    @property
    def scene(self) -> Scene | None:
        """The scene of the current episode."""
        return None if self._episode is None else self._episode.scene

    @property
    def episode(self) -> Episode | None:
        """The current episode's frozen data (scene, detections, frames, ground truth); None before reset."""
        return self._episode

    @property
    def current_frame(self) -> FrameState | None:
        """The frame of the observation last returned (tracks, slots, their past); None before reset."""
        return self._state

    def frame_view(self, answered: bool = True) -> FrameView | None:
        """The frame `render` draws, None before reset.

        After a step, the frame that step's action answered, with its forecasts (they start at the
        boxes shown); after reset, the first frame, without forecasts. `answered=False` gives the
        frame of the observation last returned instead (its forecasts are not given yet).
        """
        if self._episode is None:
            return None
        if answered and self._answered is not None:
            state, predictions = self._answered
        else:
            state, predictions = self._state, None
        return frame_view(self.config, self._episode, state, predictions)

    # ------------------------------------------------------------------ episode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        index = options.pop("scene_index", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}; valid options: ['scene_index']")
        if index is None:
            index = int(self.np_random.integers(len(self._source)))
        elif isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self._source):
            raise ValueError(f"options['scene_index'] must be an integer in 0..{len(self._source) - 1}, got {index!r}")
        scene = self._source[int(index)]
        perception_rng = np.random.default_rng(self.np_random.integers(2**63))
        self._episode = None  # a scene whose perception fails leaves no half-built episode behind
        detections = detect_scene(scene, self._perception, perception_rng)
        episode = Episode.build(scene, detections, self.config, self._truth(int(index), scene))
        self._episode, self._map = episode, episode.map
        self._predictions = []
        self._answered = None
        self._tracker.reset()
        tracks = self._tracker.step(episode.detections[0])
        self._state = frame_state(self.config, episode, self._tracker, tracks, frame=0, sweep=0)
        return observe(self.config, episode, self._state), frame_info(self.config, episode, self._state)

    def _truth(self, index: int, scene: Scene) -> SceneTruth:
        """Scene `index`'s truth, from the cache when this very scene was played recently."""
        truth = self._truths.get(index)
        if truth is None or truth.scene is not scene:
            truth = SceneTruth.of(scene, self.config, self._map)
        self._truths[index] = truth
        self._truths.move_to_end(index)
        while len(self._truths) > max(1, self.config.scene_cache):
            self._truths.popitem(last=False)
        return truth

    def step(self, action):
        if self._episode is None:
            raise ValueError("step() called before reset()")
        episode, state = self._episode, self._state
        if state.frame > episode.last_frame:
            raise ValueError("step() called after the episode ended; call reset()")
        trajectories, scores = check_action(self.config, action, live=len(state.slots))
        frame_pred = frame_predictions(episode, state, trajectories, scores)  # frame 0 of this frame's truth
        self._predictions.append(frame_pred)
        self._answered = (state, frame_pred)
        frame_metrics = headline_metrics(self._evaluate(frame_pred, episode.truth.frame_scored[state.frame]))
        reward = 0.0 if not np.isfinite(frame_metrics["mAP_F"]) else frame_metrics["mAP_F"]

        frame = state.frame + 1
        terminated = frame > episode.last_frame
        self._state = self._advance(episode, state, frame)
        obs = observe(self.config, episode, self._state)
        info = frame_info(self.config, episode, self._state)
        info["frame_metrics"] = frame_metrics
        if terminated:
            info["episode_metrics"] = self.episode_metrics()
        return obs, float(reward), terminated, False, info

    def _advance(self, episode: Episode, state: FrameState, frame: int) -> FrameState:
        """Track the sweeps up to `frame`'s (the last sweep, for a scene whose futures end there)."""
        target = min(frame * FRAME_STRIDE, episode.scene.num_sweeps - 1)
        sweep, tracks = state.sweep, state.tracks
        while sweep < target:
            sweep += 1
            tracks = self._tracker.step(episode.detections[sweep])
        return frame_state(self.config, episode, self._tracker, tracks, frame, sweep)

    # ------------------------------------------------------------------ forecasts and metrics

    def episode_metrics(self) -> dict:
        """mAP_f, non-linear mAP_f, ADE and FDE of the episode's forecasts so far."""
        if self._episode is None:
            raise ValueError("episode_metrics() called before reset()")
        return headline_metrics(self._evaluate(self.episode_predictions(), self._episode.truth.scored))

    def episode_ground_truth(self) -> GroundTruthAgents:
        """The ground truth of the whole episode (every frame with futures), as the metric takes it."""
        if self._episode is None:
            raise ValueError("episode_ground_truth() called before reset()")
        return self._episode.ground_truth

    def episode_predictions(self) -> PredictionArrays:
        """The episode's forecasts so far, city frame, as the forecasting metric takes them."""
        return concatenate(self._predictions, self.config.num_modes)

    def official_predictions(self) -> dict:
        """The episode's forecasts in the official format `{log_id: {timestamp_ns: [agent, ...]}}`."""
        if self._episode is None:
            raise ValueError("official_predictions() called before reset()")
        return official(self._episode, self.episode_predictions())

    def _evaluate(self, predictions: PredictionArrays, truth: ScoredTruth):
        return evaluate_scored(predictions, truth, top_k=self.config.top_k, compat=self.config.compat)

    # ------------------------------------------------------------------ rendering

    def render(self):
        if self.render_mode != "rgb_array" or self._episode is None:
            return None
        from v4c_env.env.render import render_frame

        return render_frame(self.frame_view())
