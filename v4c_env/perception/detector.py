"""The detector error model: from a Scene's ground truth, the detections of the seed's ensemble, per sweep.

Each of the `PerceptionConfig.models` (by default the seed's three BEVFusion-L detectors: 54 m grid,
75 m grid, 54 m grid with richer features) is simulated from the ground truth, then their boxes are
merged per sweep by the seed's greedy confidence-weighted ensembling (`ensemble.ensemble`), which
keeps duplicates.

Error mechanisms of one simulated detector, per ground-truth object and sweep:

- Field of view: nothing outside the model's square bird's-eye-view grid (ego frame) is detected.
- Misses: detection probability is a logistic of the LiDAR points on the object in the detector's
  multi-sweep input (`visibility` averaged over the last `accumulated_sweeps` sweeps, so occlusion
  and range act through it), a mild range term and the class (rare classes are missed more);
  objects with no point in those sweeps are found only rarely, objects in crowds (other objects
  within 1.5 m) less; see `detection_probability` for the published figures behind the curve.
  Every other error (localisation, flips, scores) reads the same accumulated points. Whether an
  object is found is decided by a latent
  AR(1) process per object (a Gaussian copula with the probability as marginal), part of it shared
  by the models, so an object lost in one sweep stays lost for a few and tends to be lost by all.
- Localisation: centre, size and yaw errors are AR(1) processes per object (correlated in time),
  with standard deviations growing with range and with fewer points; headings of classes without a
  visible front (cones, bollards, pedestrians) are noisier.
- Yaw flips by pi and class confusion (within groups of similar classes, rare ones more often) are
  two-state Markov chains per object, so they last a few sweeps. Confusion can be shared by the
  models (`confusion_share`: same training data, the same objects confused by all), which costs
  tracking much more than detection; calibrated, it is per model.
- False positives: clutter (static hallucinations that live a few sweeps, uniform over the grid's
  area, hence more at range) and ghosts (an extra box near a detected object, more at range), both
  scored below true positives.
- Scores rank like a real detector's: a logistic of visibility, range and the box's own error.

All randomness comes from the numpy Generator passed in, in a fixed order: the same seed gives the
same detections. The per-object processes are drawn only over each object's span of sweeps (first
to last annotation), in one Generator call per kind and model, and the per-box numbers (score
noise, ghosts) only for the boxes output. The arithmetic runs as compiled loops (`detector_kernels`) between numpy's
transcendental ufuncs; tests/perception/detector_oracle.py keeps the plain-numpy version, which
gives the same detections bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.special import expit, ndtr

from v4c_env.geometry import wrap_angle
from v4c_env.perception import detector_kernels as kernels
from v4c_env.perception.config import (
    CLASS_CONFUSION_WEIGHT_BY_ID,
    CLASS_DETECTION_LOGIT_BY_ID,
    CLASS_MEAN_SIZE_BY_ID,
    CLASS_YAW_AMBIGUITY_BY_ID,
    CLUTTER_CLASS_PROB,
    CONFUSION_PARTNERS,
    DetectorModel,
    PerceptionConfig,
)
from v4c_env.perception.detections import Detections
from v4c_env.perception.ensemble import close_pairs, ensemble_sweeps
from v4c_env.scene import Scene
from v4c_env.taxonomy import NUM_CLASSES

# Probability that a live clutter object is output in a given sweep of its life.
CLUTTER_EMISSION_PROB = 0.85
# Clutter closer than this to the ego is implausible (the ego's own returns are removed).
CLUTTER_MIN_RANGE_M = 3.0
# Objects closer than this to one another are told apart less reliably (merged or missed).
CROWD_RADIUS_M = 1.5
# Ghosts keep their object's class with this probability, else take a confusable class.
GHOST_SAME_CLASS_PROB = 0.7
# Inverse CDF of the clutter classes, as Generator.choice(p=CLUTTER_CLASS_PROB) builds it.
CLUTTER_CLASS_CDF = CLUTTER_CLASS_PROB.cumsum()
CLUTTER_CLASS_CDF /= CLUTTER_CLASS_CDF[-1]


def validate_scene(scene: Scene) -> None:
    """Check the ground truth the detector reads; a ValueError names the field, sweep and track.

    Scenes validate themselves when built, but their arrays stay writable, so the detector checks
    again what it uses: finite valid boxes with positive sizes, known class ids, finite ego poses.
    """
    if not isinstance(scene, Scene):
        raise ValueError(f"detect_scene expects a Scene, got {type(scene).__name__}")
    valid = scene.valid
    if scene.class_ids.size:
        bad = (scene.class_ids < 0) | (scene.class_ids >= NUM_CLASSES)
        if bad.any():
            n = int(np.flatnonzero(bad)[0])
            sweeps = np.flatnonzero(valid[:, n])
            where = f"sweep {int(sweeps[0])}" if sweeps.size else "no sweep"
            raise ValueError(
                f"scene {scene.scene_id}: Scene.class_ids[{n}] = {int(scene.class_ids[n])} is not a class id "
                f"0..{NUM_CLASSES - 1} (track {scene.track_ids[n]}, first at {where})"
            )
    # One pass over the boxes finds the first offender of each test.
    first = kernels.first_invalid(scene.boxes, scene.velocities, scene.visibility, valid)
    for field, (t, n) in zip(("boxes", "velocities"), first[:2].tolist()):
        if t >= 0:
            raise ValueError(
                f"scene {scene.scene_id}: Scene.{field} at sweep {t}, track {n} ({scene.track_ids[n]}) "
                f"contains NaN or infinity"
            )
    t, n = first[2].tolist()
    if t >= 0:
        raise ValueError(
            f"scene {scene.scene_id}: Scene.boxes at sweep {t}, track {n} ({scene.track_ids[n]}) has a "
            f"non-positive size {scene.boxes[t, n, 3:6].tolist()}"
        )
    for field in ("ego_translation", "ego_rotation"):
        array = getattr(scene, field).reshape(scene.num_sweeps, -1)
        bad = ~np.isfinite(array).all(axis=1)
        if bad.any():
            raise ValueError(
                f"scene {scene.scene_id}: Scene.{field} at sweep {int(np.flatnonzero(bad)[0])} contains NaN or infinity"
            )
    t, n = first[3].tolist()
    if t >= 0:
        raise ValueError(f"scene {scene.scene_id}: Scene.visibility at sweep {t}, track {n} is negative")


def oracle_detections(scene: Scene) -> list[Detections]:
    """Ground truth as detections: per sweep, the annotated boxes with at least one point, score 1."""
    out = []
    for t in range(scene.num_sweeps):
        idx = np.flatnonzero(scene.valid[t] & (scene.visibility[t] > 0))
        out.append(
            Detections(
                int(scene.timestamps_ns[t]),
                scene.boxes[t, idx].copy(),
                scene.class_ids[idx].astype(np.int16),
                np.ones(len(idx)),
                idx.astype(np.int32),
            )
        )
    return out


def detect_scene(scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> list[Detections]:
    """The ensembled detections of every sweep of `scene`.

    Args:
        scene: ground truth (city frame).
        config: the perception parameters (`PerceptionConfig.preset(...)`).
        rng: the only source of randomness; the same state gives the same detections.

    Returns:
        num_sweeps Detections, in the city frame, each ordered by decreasing score; `gt_index` is the
        Scene track a box came from (its reference's, after ensembling), -1 for clutter.

    Raises:
        ValueError: the scene holds NaN/infinite or non-positive-size valid boxes or unknown class
            ids (the message names the field, sweep and track), or `config` is not a PerceptionConfig.
    """
    if not isinstance(config, PerceptionConfig):
        raise ValueError(f"config must be a PerceptionConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    validate_scene(scene)
    if config.oracle:
        return oracle_detections(scene)

    geometry = SceneGeometry(scene, config.accumulated_sweeps)
    shared = shared_errors(scene, config, rng)
    raw = [simulate_model(scene, config, model, rng, shared, geometry) for model in config.models]

    # Within a sweep, the concatenation keeps the models in turn, each in its output order: the
    # input order that the ensembling's ties depend on.
    merged = ensemble_sweeps(
        np.concatenate([r.boxes for r in raw]),
        np.concatenate([r.class_ids for r in raw]),
        np.concatenate([r.scores for r in raw]),
        config.ensemble_radius_m,
        np.concatenate([r.gt_index for r in raw]),
        np.concatenate([r.sweep for r in raw]),
        scene.num_sweeps,
    )
    # The ensembling built these arrays with the shapes, dtypes and values Detections checks.
    return [Detections.unchecked(int(scene.timestamps_ns[t]), *merged[t]) for t in range(scene.num_sweeps)]


class RawDetections(NamedTuple):
    """One simulated detector's boxes of all sweeps of a scene, before ensembling.

    The rows of one sweep are in the model's output order (true detections by track, then ghosts
    by track, then clutter oldest first), but the rows are not sorted by sweep.

    Attributes:
        sweep: (K,) int, the sweep of each box.
        boxes: (K, 7) float64, city frame.
        class_ids: (K,) int16.
        scores: (K,) float64.
        gt_index: (K,) int32, the Scene track a box comes from, -1 for clutter.
    """

    sweep: np.ndarray
    boxes: np.ndarray
    class_ids: np.ndarray
    scores: np.ndarray
    gt_index: np.ndarray


class Spans(NamedTuple):
    """The S cells (sweep, track) from each track's first to its last annotated sweep, track by
    track, in time order within a track: where the per-object error processes are drawn.

    Attributes:
        start: (N + 1,) int64, track n's cells are start[n]:start[n + 1] (none if never annotated).
        first: (N,) int64, each track's first annotated sweep (0 if never annotated).
        track: (S,) int64, each cell's track.
        flat: (S,) int64, each cell's sweep-major index into (T, N).
        cell: (T * N,) int64, the cell of each sweep-major (sweep, track), -1 outside the spans.
    """

    start: np.ndarray
    first: np.ndarray
    track: np.ndarray
    flat: np.ndarray
    cell: np.ndarray


def object_spans(valid: np.ndarray) -> Spans:
    """The `Spans` of a (T, N) bool annotation mask."""
    T, N = valid.shape
    annotated = valid.any(axis=0)
    first = np.where(annotated, valid.argmax(axis=0), 0)
    length = np.where(annotated, T - valid[::-1].argmax(axis=0) - first, 0)
    start = np.concatenate([[0], np.cumsum(length)])
    track = np.repeat(np.arange(N), length)
    sweep = first[track] + np.arange(len(track)) - start[track]
    flat = sweep * N + track
    cell = np.full(T * N, -1, dtype=np.int64)
    cell[flat] = np.arange(len(flat))
    return Spans(start, first, track, flat, cell)


def stationary_on(p_on: np.ndarray | float, p_off: float) -> np.ndarray:
    """P(on) in the stationary law of two-state chains switching on with `p_on` (clipped to [0, 1])
    and off with `p_off`, elementwise (0 where both are 0)."""
    p_on = np.clip(np.asarray(p_on, dtype=np.float64), 0.0, 1.0)
    denom = p_on + p_off
    return np.divide(p_on, denom, out=np.zeros_like(p_on), where=denom > 0)


@dataclass(frozen=True)
class SharedErrors:
    """Error processes common to the simulated models (they see one point cloud, share training data).

    Attributes:
        spans: the cells where the per-object processes run (`object_spans` of the scene).
        miss_latent: (S,) unit AR(1) latent over the spans, the shared part of the miss decision.
        confused: (S,) bool, the shared class-confusion chain over the spans.
        alternative: (num_tracks,) int64, the class each object is confused with (itself if none).
    """

    spans: Spans
    miss_latent: np.ndarray
    confused: np.ndarray
    alternative: np.ndarray


def confusion_rate(config: PerceptionConfig, cls: np.ndarray) -> np.ndarray:
    """(N,) per-sweep probability of starting a confusion, 0 for classes with no similar class."""
    has_partner = np.array([len(CONFUSION_PARTNERS[k]) > 0 for k in cls], dtype=bool)
    return config.confusion_rate * config.noise_level * CLASS_CONFUSION_WEIGHT_BY_ID[cls] * has_partner


def shared_errors(scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> SharedErrors:
    """Draw the error processes the models share for `scene`.

    The processes run over each object's span of sweeps only (no draw where there is no object),
    each started in its stationary law at the object's first sweep, so their statistics are
    those of processes running over the whole log.
    """
    spans = object_spans(scene.valid)
    cls = scene.class_ids.astype(np.int64)
    latent = kernels.ar1_spans(
        rng.standard_normal((len(spans.flat), 1)), spans.start, np.array([config.miss_correlation])
    )[:, 0]
    rate = config.confusion_share * confusion_rate(config, cls)
    confused = kernels.markov_spans(
        rng.random(len(spans.flat)),
        rate[spans.track],
        config.confusion_exit,
        spans.start,
        stationary_on(rate, config.confusion_exit),
    )
    pick = rng.random(scene.num_tracks)
    alternative = np.array(
        [
            CONFUSION_PARTNERS[k][int(u * len(CONFUSION_PARTNERS[k]))] if len(CONFUSION_PARTNERS[k]) else k
            for k, u in zip(cls, pick)
        ],
        dtype=np.int64,
    )
    return SharedErrors(spans, latent, confused, alternative)


class SceneGeometry:
    """Per sweep and track: ego-frame centres (T, N, 3), 2-D range (T, N), LiDAR points (T, N),
    neighbours (T, N): other annotated objects within `CROWD_RADIUS_M` (crowds, bike racks).

    `points` is what the detector sees of an object: the mean of its annotated points
    (`Scene.visibility`) over the last `accumulated_sweeps` sweeps (fewer at the start of the log),
    as a multi-sweep detector accumulates them (see `accumulated_points`).
    """

    def __init__(self, scene: Scene, accumulated_sweeps: int = 1) -> None:
        self.ego_xyz, self.range = kernels.ego_frame(
            scene.boxes, scene.ego_translation, scene.ego_rotation, scene.valid
        )
        self.points = accumulated_points(scene.visibility, scene.valid, accumulated_sweeps)
        self.neighbours = np.zeros(scene.valid.shape)
        t, n = np.nonzero(scene.valid)
        # Each pair of one sweep within the radius (inclusive) is a neighbour of both ends.
        i, j, _ = close_pairs(scene.boxes[t, n, :2], t, CROWD_RADIUS_M)
        self.neighbours[t, n] = np.bincount(np.concatenate([i, j]), minlength=len(t))


def accumulated_points(visibility: np.ndarray, valid: np.ndarray, num_sweeps: int) -> np.ndarray:
    """(T, N) float64: per sweep and track, the mean LiDAR points per sweep over the last
    `num_sweeps` sweeps (the current one included; fewer at the start of the log), 0 where invalid.

    A multi-sweep detector sees the union of those sweeps (ego-motion compensated), so an object
    that is hidden in the current sweep but was hit in the last few is still in its input, and a
    sweep-to-sweep dip in returns does not empty it. The mean rather than the sum keeps the scale of
    a steadily seen object's count. Sweeps where the track is not annotated count as no point.
    """
    if isinstance(num_sweeps, bool) or not isinstance(num_sweeps, (int, np.integer)) or num_sweeps < 1:
        raise ValueError(f"accumulated sweeps must be a positive integer, got {num_sweeps!r}")
    points = np.where(valid, visibility, 0).astype(np.float64)
    total = np.cumsum(points, axis=0)
    total[num_sweeps:] -= total[:-num_sweeps].copy()
    window = np.minimum(np.arange(1, points.shape[0] + 1), num_sweeps)
    return np.where(valid, total / window[:, None], 0.0)


def flip_start(config: PerceptionConfig, spans: Spans, flip_rate: np.ndarray) -> np.ndarray:
    """(N,) probability that an object's yaw is flipped at its first annotated sweep, given the
    (T, N) flip start rates: the law of a chain run over the whole log from its stationary law.

    Before its first annotation an object has no point, so its chain ran at the no-point rate
    (and is in that rate's stationary law, whatever the log's length), then took one step at the
    first sweep's rate; an object annotated from the first sweep starts in that sweep's law.
    """
    rate = np.clip(flip_rate[spans.first, np.arange(len(spans.first))], 0.0, 1.0)
    exit_p = config.yaw_flip_exit
    unseen = stationary_on(config.yaw_flip_rate * config.noise_level * 4.0, exit_p)
    entered = unseen * (1.0 - exit_p) + (1.0 - unseen) * rate
    return np.where(spans.first > 0, entered, stationary_on(rate, exit_p))


def detection_probability(
    config: PerceptionConfig,
    model: DetectorModel,
    class_ids: np.ndarray,
    points: np.ndarray,
    range_m: np.ndarray,
    neighbours: np.ndarray | float = 0.0,
) -> np.ndarray:
    """Probability that `model` finds an object in its grid, broadcast over (…) arrays.

    logit = base + class + visibility_gain * log1p(points)
    - range_gain * (range / 50 m) ** detection_range_power - crowding_gain * log1p(neighbours)
    + model bonus; the odds of a miss are multiplied by `miss_rate * noise_level`; objects with no
    point in the accumulated sweeps then get `hidden_detection_prob` times that.

    `points` is what the detector's input holds of the object: the mean points per sweep over the
    `accumulated_sweeps` sweeps it stacks (`accumulated_points`), not the current sweep's count.

    Why this shape, and the published figures it rests on:

    - Multi-sweep input. BEVFusion stacks the 9 previous LiDAR sweeps with the current one on
      nuScenes (mit-han-lab/bevfusion, configs/nuscenes/default.yaml: LoadPointsFromMultiSweeps,
      sweeps_num 9: 0.5 s of its 20 Hz LiDAR); on AV2's 10 Hz LiDAR the same 0.5 s is 5 sweeps
      (`accumulated_sweeps`). An object missed by the current sweep but hit in the last 0.4 s is in
      the input, so a one-sweep dip to zero points (frequent for objects with a few returns) does not
      make it vanish, as a per-sweep model had it.
    - A small floor for objects with no point at all. No benchmark scores them and detectors are not
      trained on them: the AV2 evaluator keeps ground truth with num_interior_pts > 0
      (av2.evaluation.detection.utils.compute_evaluated_gts_mask), nuScenes removes boxes without a
      lidar or radar point and counts detections of them as false positives (nutonomy/nuscenes-devkit
      issue #595), Waymo ignores them ("we obviously do not expect LiDAR-based methods to detect these
      cases", waymo-research/waymo-open-dataset issue #572); BEVFusion trains with
      `use_valid_flag: true` (boxes with points only) and OpenPCDet's Argoverse 2 converter drops
      num_interior_pts == 0 (open-mmlab/OpenPCDet, pcdet/datasets/argo2/argo2_dataset.py). What is
      left is context (a row of parked cars, a track just occluded): `hidden_detection_prob` = 0.05
      of the curve at zero points. A detection of such an object is
      a false positive for the evaluators, as a real detector's would be.
    - Range at a given point count costs little, because the point count already carries most of
      what range does. On Waymo, a multi-frame LiDAR detector (FSD, the base detector of CTRL:
      tusen-ai/SST docs/CTRL_instructions.md) has a vehicle AP (IoU 0.7) on boxes with more than 5
      points (LEVEL_1) of 93.6 / 81.9 / 66.9 at 0-30 / 30-50 / 50+ m, and on every box with a point
      (LEVEL_2) 92.6 / 76.2 / 54.2; FSD++ (docs/FSD++_instructions.md) has pedestrians at LEVEL_1
      87.4 / 84.2 / 80.3 and LEVEL_2 83.9 / 78.1 / 67.9. Across those bins LEVEL_1 loses about 2
      logits for vehicles and 0.5 for pedestrians, a loss that still holds the fall of the point
      count within LEVEL_1 and the stricter localisation IoU 0.7 asks at range; the LEVEL_1 - LEVEL_2
      gap, which grows with range (1.0 / 5.7 / 12.7 AP for vehicles), is what the sparse boxes cost.
      So the range term is linear, 1.5 logits per 50 m at a given point count, where the first
      calibration's cubic (r / 50 m) ** 3 took 6.75 logits at 75 m and left almost nothing
      detectable beyond 70 m even with tens of points per sweep.
    - Points: a logistic in log(1 + points), so each doubling of the returns adds the same evidence
      and the curve saturates: for a regular vehicle at 15 m the single model finds about 55 % of
      objects with 1 point per sweep, 82 % with 5 and 95 % with 20 (77 % with 20 at 75 m), and the
      5-point boundary Waymo draws between its two difficulty levels sits on the steep part. No
      published recall-by-points table of a BEVFusion-class detector on AV2 was found; the slope is
      the calibrated one, and `perception-report --sparsify` shows what it implies for sparser logs.
    """
    logit = (
        config.detection_logit_base
        + CLASS_DETECTION_LOGIT_BY_ID[class_ids]
        + config.visibility_gain * np.log1p(points)
        - config.range_gain * (range_m / 50.0) ** config.detection_range_power
        - config.crowding_gain * np.log1p(neighbours)
        + model.logit_bonus
    )
    p = expit(logit)
    k = config.effective_miss_odds
    denom = p + k * (1.0 - p)
    p = np.divide(p, denom, out=np.zeros_like(p), where=denom > 0)
    # After the odds scaling, so that no noise setting makes an object without points certain.
    return np.where(points > 0, p, p * config.hidden_detection_prob)


def simulate_model(
    scene: Scene,
    config: PerceptionConfig,
    model: DetectorModel,
    rng: np.random.Generator,
    shared: SharedErrors,
    geometry: SceneGeometry | None = None,
) -> RawDetections:
    """One detector's raw output (before ensembling), all sweeps.

    Args:
        shared: the error processes the models share (`shared_errors`).
    """
    geometry = geometry or SceneGeometry(scene, config.accumulated_sweeps)
    T, N = scene.num_sweeps, scene.num_tracks
    cls = scene.class_ids.astype(np.int64)
    r, points = geometry.range, geometry.points
    loc = config.effective_localization * model.localization_scale
    fp = config.effective_false_positives * model.false_positive_scale
    nl = config.noise_level

    spans = shared.spans
    S = len(spans.flat)
    # The processes over the spans, in one call per kind: per cell the model's own miss latent, then
    # its centre (3), size (3) and yaw errors (time-correlated), then the uniforms of two chains.
    rho_miss, rho_loc = config.miss_correlation, config.localization_correlation
    errors = kernels.ar1_spans(rng.standard_normal((S, 8)), spans.start, np.array([rho_miss] + [rho_loc] * 7))
    chain_u = rng.random((2, S))
    sparse_grid = 1.0 / np.sqrt(1.0 + points)
    # Sparse objects show no clear front or back: flips start more often with fewer points.
    flip_grid = config.yaw_flip_rate * nl * 4.0 * sparse_grid
    flipped = kernels.markov_spans(
        chain_u[0],
        flip_grid.reshape(-1)[spans.flat],
        config.yaw_flip_exit,
        spans.start,
        flip_start(config, spans, flip_grid),
    )
    # Models trained on the same data confuse the same objects: a shared chain plus their own.
    own_rate = (1.0 - config.confusion_share) * confusion_rate(config, cls)
    confused_span = shared.confused | kernels.markov_spans(
        chain_u[1],
        own_rate[spans.track],
        config.confusion_exit,
        spans.start,
        stationary_on(own_rate, config.confusion_exit),
    )

    # --- misses -----------------------------------------------------------------------------
    in_grid = (
        scene.valid
        & (np.abs(geometry.ego_xyz[..., 0]) < model.range_m)
        & (np.abs(geometry.ego_xyz[..., 1]) < model.range_m)
    )
    # Flat sweep-major indices into (T, N) (np.nonzero's order): the objects in the grid, and of
    # them the ones found, the boxes output; and their cells in the spans.
    candidates = np.flatnonzero(in_grid)
    p_detect = detection_probability(
        config,
        model,
        cls[candidates % N],
        points.reshape(-1)[candidates],
        r.reshape(-1)[candidates],
        geometry.neighbours.reshape(-1)[candidates],
    )
    share = config.model_miss_share
    rows = spans.cell[candidates]
    latent = np.sqrt(share) * shared.miss_latent[rows] + np.sqrt(1.0 - share) * errors[rows, 0]
    found = ndtr(latent) < p_detect
    flat, rows = candidates[found], rows[found]
    box_errors = errors[rows]
    nd = flat % N
    box_cls = cls[nd]
    true_boxes = scene.boxes.reshape(T * N, 7)[flat]
    yaw_true = true_boxes[:, 6].copy()
    # Range enters every error term as (r / 50 m) ** range_power.
    far = (r.reshape(-1)[flat] / 50.0) ** config.range_power

    # --- localisation -----------------------------------------------------------------------
    centre, size_exponent, yaw = kernels.true_boxes(
        true_boxes,
        box_errors,
        far,
        sparse_grid.reshape(-1)[flat],
        np.cos(yaw_true),
        np.sin(yaw_true),
        loc,
        np.array([config.centre_sigma_m, config.centre_sigma_per_50m, config.centre_sigma_sparse_m]),
        config.size_sigma_log,
        np.array([config.yaw_sigma_rad, config.yaw_sigma_per_50m, config.yaw_sigma_sparse_rad]),
        CLASS_YAW_AMBIGUITY_BY_ID[box_cls],
        flipped[rows],
    )
    size = true_boxes[:, 3:6] * np.exp(size_exponent)
    yaw = wrap_angle(yaw)

    # --- classification ---------------------------------------------------------------------
    confused = confused_span[rows]
    label = np.where(confused, shared.alternative[nd], box_cls)

    # --- scores -----------------------------------------------------------------------------
    coefficients = (
        config.score_logit_base,
        config.score_visibility_gain,
        config.score_range_gain,
        config.score_error_gain,
        model.score_bias,
        config.score_noise,
    )
    log_points = np.log1p(points.reshape(-1)[flat])
    class_logit = CLASS_DETECTION_LOGIT_BY_ID[box_cls]
    # Per box output: its score noise and whether it has a ghost.
    score_noise = rng.standard_normal(len(flat))
    ghost_u = rng.random(len(flat))
    score = expit(kernels.score_logits(box_errors, log_points, far, class_logit, confused, score_noise, coefficients))

    # --- ghosts -----------------------------------------------------------------------------
    p_ghost = np.clip(config.ghost_rate * fp * (1.0 + far), 0.0, 1.0)
    # The boxes with a ghost, and per ghost its normals (offset (2), log size (3)) and uniforms
    # (score factor, same class, flip).
    g = np.flatnonzero(ghost_u < p_ghost)
    ghost_normal = rng.standard_normal((len(g), 5))
    ghost_draws = rng.random((3, len(g)))
    low, high = config.ghost_score_factor
    ghost_centre = centre[g]
    ghost_centre[:, :2] += config.ghost_offset_m * ghost_normal[:, :2]
    ghost_boxes = np.concatenate(
        [
            ghost_centre,
            size[g] * np.exp(0.1 * ghost_normal[:, 2:]),
            wrap_angle(yaw[g] + np.pi * (ghost_draws[2] < 0.2))[:, None],
        ],
        axis=1,
    )
    ghost_labels = np.where(ghost_draws[1] < GHOST_SAME_CLASS_PROB, label[g], shared.alternative[nd[g]])

    clutter = _clutter(scene, config, model, rng, fp)

    return RawDetections(
        np.concatenate([flat // N, flat[g] // N, clutter.sweep]),
        np.concatenate([np.concatenate([centre, size, yaw[:, None]], axis=1), ghost_boxes, clutter.boxes]),
        np.concatenate([label, ghost_labels, clutter.class_ids]).astype(np.int16),
        np.concatenate([score, score[g] * (low + (high - low) * ghost_draws[0]), clutter.scores]),
        np.concatenate([nd, nd[g], clutter.gt_index]).astype(np.int32),
    )


def _clutter(
    scene: Scene, config: PerceptionConfig, model: DetectorModel, rng: np.random.Generator, fp: float
) -> RawDetections:
    """Clutter false positives of one model: static objects born at a Poisson rate proportional to
    the grid's area, uniform over it (so most lie at range), living a geometric number of sweeps,
    each shown in a sweep of its life with `CLUTTER_EMISSION_PROB`, with a jittered centre."""
    rate = config.clutter_per_sweep * fp * (model.range_m / 54.0) ** 2
    # The live count sets the sizes of the draws, so they are made sweep by sweep, in a compiled
    # loop; the arithmetic on them is done once for the scene afterwards.
    births, (row_sweep, row_id, shown_u, jitter, score_noise) = kernels.clutter_draws(
        rng, scene.num_sweeps, rate, 1.0 / config.clutter_lifetime_sweeps
    )
    objects, classes, logits = _clutter_objects(scene, config, model, births)
    shown = shown_u < CLUTTER_EMISSION_PROB
    ids = row_id[shown]
    boxes = objects[ids]
    boxes[:, :2] += jitter[shown]
    scores = expit(logits[ids] + 0.3 * score_noise[shown] + model.score_bias)
    return RawDetections(
        row_sweep[shown], boxes, classes[ids].astype(np.int16), scores, np.full(len(ids), -1, dtype=np.int32)
    )


def _clutter_objects(
    scene: Scene, config: PerceptionConfig, model: DetectorModel, births: tuple[np.ndarray, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (B, 7, city frame), class ids (B,) and score logits (B,) of the clutter born in
    `births` (`detector_kernels.clutter_draws`'s, in birth order)."""
    sweep, radius, side, along, class_u, log_size, yaw, logit_noise = births
    if not len(sweep):
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int64), np.zeros(0)
    xy_ego = _clutter_positions(radius, side, along, model.range_m, config.clutter_range_power)
    near = np.linalg.norm(xy_ego, axis=1) < CLUTTER_MIN_RANGE_M
    xy_ego[near] = np.sign(xy_ego[near] + 1e-9) * CLUTTER_MIN_RANGE_M
    # As Generator.choice(p=CLUTTER_CLASS_PROB) maps its uniforms.
    cls = np.searchsorted(CLUTTER_CLASS_CDF, class_u, side="right")
    size = CLASS_MEAN_SIZE_BY_ID[cls] * np.exp(log_size)
    ego = np.concatenate([xy_ego, (size[:, 2:3] / 2.0) - 0.3], axis=1)
    # Into the city frame with one (k, 3) @ (3, 3) product per birth sweep of k births: BLAS's
    # rounding depends on the shapes of the product, and these keep the calibrated numbers. The
    # sweeps with k births are stacked into one matmul, which numpy evaluates as one such product
    # per sweep.
    starts = np.flatnonzero(np.r_[True, sweep[1:] != sweep[:-1]])
    counts = np.diff(np.r_[starts, len(sweep)])
    xyz = np.empty_like(ego)
    for k in np.unique(counts).tolist():
        first = starts[counts == k]
        rows = first[:, None] + np.arange(k)
        t = sweep[first]
        xyz[rows] = ego[rows] @ scene.ego_rotation[t].transpose(0, 2, 1) + scene.ego_translation[t][:, None, :]
    boxes = np.concatenate([xyz, size, yaw[:, None]], axis=1)
    return boxes, cls, config.clutter_score_logit + 0.7 * logit_noise


def _clutter_positions(
    radius: np.ndarray, side: np.ndarray, along: np.ndarray, half_side: float, power: float
) -> np.ndarray:
    """(count, 2) ego-frame positions in the square grid, with density proportional to
    (max(|x|, |y|) / half_side) ** power (0: uniform over the area), from uniforms `radius` in
    [0, 1), `along` in [-1, 1) and the integer `side` in 0..3."""
    # The Chebyshev radius u (in half-sides) of a point uniform over the square has density 2u on
    # [0, 1]; weighting by u ** power makes it proportional to u ** (power + 1), whose inverse CDF is
    # V ** (1 / (power + 2)). Given u, the point is uniform on the square ring of that radius.
    u = radius ** (1.0 / (power + 2.0))
    along = along * u
    ring = np.where(side % 2 == 0, u, -u)
    x = np.where(side < 2, ring, along)
    y = np.where(side < 2, along, ring)
    return np.stack([x, y], axis=1) * half_side
