"""The plain-numpy detector (the pre-numba code of v4c_env/perception/detector.py and ensemble.py):
the oracle that the compiled kernels of detector_kernels.py must equal bit for bit.

`detect_scene`, `shared_errors` and `simulate_model` make the detector's Generator calls (the
clutter's as one call per sweep and variable from Python), in the same order, and run the error
processes on (T, N) grids: the AR(1) recursion as one loop over time, the chains loop-free;
`ensemble_sweeps` and `close_pairs` are the vectorised ensembling and the k-d tree pair search.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import expit, ndtr

from v4c_env.assignment import greedy_clusters
from v4c_env.geometry import wrap_angle
from v4c_env.perception.config import (
    CLASS_DETECTION_LOGIT_BY_ID,
    CLASS_MEAN_SIZE_BY_ID,
    CLASS_YAW_AMBIGUITY_BY_ID,
    CONFUSION_PARTNERS,
    DetectorModel,
    PerceptionConfig,
)
from v4c_env.perception.detector import (
    CLUTTER_CLASS_CDF,
    CLUTTER_EMISSION_PROB,
    CLUTTER_MIN_RANGE_M,
    CROWD_RADIUS_M,
    GHOST_SAME_CLASS_PROB,
    RawDetections,
    SharedErrors,
    Spans,
    accumulated_points,
    confusion_rate,
    detection_probability,
    flip_start,
    object_spans,
    stationary_on,
)
from v4c_env.scene import Scene


def detect_scene(scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> list[tuple]:
    """`detector.detect_scene`'s detections (as (boxes, class_ids, scores, gt_index) per sweep) for a
    non-oracle config, all in numpy."""
    geometry = Geometry(scene, config.accumulated_sweeps)
    shared = shared_errors(scene, config, rng)
    raw = [simulate_model(scene, config, model, rng, shared, geometry) for model in config.models]
    return ensemble_sweeps(
        np.concatenate([r.boxes for r in raw]),
        np.concatenate([r.class_ids for r in raw]),
        np.concatenate([r.scores for r in raw]),
        config.ensemble_radius_m,
        np.concatenate([r.gt_index for r in raw]),
        np.concatenate([r.sweep for r in raw]),
        scene.num_sweeps,
    )


def shared_errors(scene: Scene, config: PerceptionConfig, rng: np.random.Generator) -> SharedErrors:
    """Draw the error processes the models share for `scene`."""
    shape = (scene.num_sweeps, scene.num_tracks)
    spans = object_spans(scene.valid)
    cls = scene.class_ids.astype(np.int64)
    eps = rng.standard_normal((len(spans.flat), 1))
    latent = ar1(on_grid(eps, spans, shape), spans, np.array([config.miss_correlation]))[:, 0]
    rate = config.confusion_share * confusion_rate(config, cls)
    u = on_grid(rng.random(len(spans.flat)), spans, shape)
    first = stationary_on(rate, config.confusion_exit)
    confused = markov(u, np.broadcast_to(rate, shape), config.confusion_exit, spans, first)
    pick = rng.random(scene.num_tracks)
    alternative = np.array(
        [
            CONFUSION_PARTNERS[k][int(u * len(CONFUSION_PARTNERS[k]))] if len(CONFUSION_PARTNERS[k]) else k
            for k, u in zip(cls, pick)
        ],
        dtype=np.int64,
    )
    return SharedErrors(spans, latent, confused, alternative)


class Geometry:
    """`detector.SceneGeometry` in numpy (einsum, norm, the k-d tree pairs). Per sweep and track:
    ego-frame centres (T, N, 3), 2-D range (T, N), LiDAR points (T, N),
    neighbours (T, N): other annotated objects within `CROWD_RADIUS_M` (crowds, bike racks).

    `points` is what the detector sees of an object: the mean of its annotated points
    (`Scene.visibility`) over the last `accumulated_sweeps` sweeps (fewer at the start of the log),
    as a multi-sweep detector accumulates them (see `accumulated_points`).
    """

    def __init__(self, scene: Scene, accumulated_sweeps: int = 1) -> None:
        rel = scene.boxes[..., :3] - scene.ego_translation[:, None, :]
        # city_R_ego^T maps city offsets into the ego frame.
        self.ego_xyz = np.einsum("tji,tnj->tni", scene.ego_rotation, rel)
        # Padding rows hold zeros, i.e. the city origin, kilometres away: keep their range at 0.
        self.range = np.where(scene.valid, np.linalg.norm(rel[..., :2], axis=-1), 0.0)
        self.points = accumulated_points(scene.visibility, scene.valid, accumulated_sweeps)
        self.neighbours = np.zeros(scene.valid.shape)
        t, n = np.nonzero(scene.valid)
        # Each pair of one sweep within the radius (inclusive) is a neighbour of both ends.
        i, j, _ = close_pairs(scene.boxes[t, n, :2], t, CROWD_RADIUS_M)
        self.neighbours[t, n] = np.bincount(np.concatenate([i, j]), minlength=len(t))


def on_grid(values: np.ndarray, spans: Spans, shape: tuple) -> np.ndarray:
    """(T, N, ...) the per-cell `values` (S, ...) of `spans` placed at their (sweep, track), 0 elsewhere."""
    grid = np.zeros((math.prod(shape), *values.shape[1:]), dtype=values.dtype)
    grid[spans.flat] = values
    return grid.reshape(*shape, *values.shape[1:])


def _chain_starts(spans: Spans, shape: tuple) -> np.ndarray:
    """(T, N) bool: True where no span continues from the previous sweep (a process starts afresh)."""
    inside = on_grid(np.ones(len(spans.flat), dtype=bool), spans, shape)
    starts = np.ones(shape, dtype=bool)
    starts[1:] = ~(inside[1:] & inside[:-1])
    return starts


def ar1(eps: np.ndarray, spans: Spans, rho: np.ndarray) -> np.ndarray:
    """(S, M) stationary unit-variance AR(1) processes in time over each object's span, from their
    innovations on the grid `eps` (T, N, M), one Python loop over time, rho (M,) per column."""
    starts = _chain_starts(spans, eps.shape[:2])
    # The innovations, to which the recursion adds the memory in place.
    out = np.sqrt(1.0 - rho * rho) * eps
    out[starts] = eps[starts]
    for t in range(1, eps.shape[0]):
        go = ~starts[t]
        out[t, go] += rho * out[t - 1, go]
    return out.reshape(-1, eps.shape[2])[spans.flat]


def markov(u: np.ndarray, p_on: np.ndarray, p_off: float, spans: Spans, p_first: np.ndarray) -> np.ndarray:
    """(S,) bool two-state chains in time over each object's span, from uniforms on the grid `u`
    (T, N): on at the span's first sweep with probability p_first (N,), then switching on with
    p_on (T, N) per sweep (clipped to [0, 1]) and off with p_off."""
    p_on = np.clip(p_on, 0.0, 1.0)
    starts = _chain_starts(spans, u.shape)
    # A step is state[t] = (u[t] >= p_off) if state[t - 1] else (u[t] < p_on[t]). Where the two
    # tests agree, the new state is their answer whatever the old one was (a reset); where only the
    # second holds, the state flips; otherwise it stays. So each state is its last reset's value,
    # flipped once per flip since, which needs no loop over time: with parity[t] the parity of the
    # flips up to t, state[t] = value[l] ^ parity[l] ^ parity[t] for the last reset l <= t. A
    # chain's start is a reset to its first draw.
    stay_on = u >= p_off
    switch_on = u < p_on
    reset = (stay_on == switch_on) | starts
    value = np.where(starts, u < p_first, stay_on)
    parity = np.logical_xor.accumulate(switch_on & ~stay_on, axis=0)
    steps = np.arange(u.shape[0], dtype=np.int32)[:, None]
    last_reset = np.maximum.accumulate(np.where(reset, steps, 0), axis=0)
    state = np.take_along_axis(value ^ parity, last_reset, axis=0) ^ parity
    return state.reshape(-1)[spans.flat]


def simulate_model(
    scene: Scene,
    config: PerceptionConfig,
    model: DetectorModel,
    rng: np.random.Generator,
    shared: SharedErrors,
    geometry: Geometry | None = None,
) -> RawDetections:
    """One detector's raw output (before ensembling), all sweeps.

    Args:
        shared: the error processes the models share (`shared_errors`).
    """
    geometry = geometry or Geometry(scene, config.accumulated_sweeps)
    T, N = scene.num_sweeps, scene.num_tracks
    cls = scene.class_ids.astype(np.int64)
    r, points = geometry.range, geometry.points
    loc = config.effective_localization * model.localization_scale
    fp = config.effective_false_positives * model.false_positive_scale
    nl = config.noise_level

    # Every error process is drawn over the objects' spans only; the per-cell ones (score, ghost)
    # only for the boxes output and the ghosts.
    spans = shared.spans
    S = len(spans.flat)
    rho_miss, rho_loc = config.miss_correlation, config.localization_correlation
    eps = on_grid(rng.standard_normal((S, 8)), spans, (T, N))
    errors = on_grid(ar1(eps, spans, np.array([rho_miss] + [rho_loc] * 7)), spans, (T, N))
    own, e_centre, e_size, e_yaw = errors[..., 0], errors[..., 1:4], errors[..., 4:7], errors[..., 7]
    chain_u = rng.random((2, S))
    sparse_grid = 1.0 / np.sqrt(1.0 + points)
    # Sparse objects show no clear front or back: flips start more often with fewer points.
    flip_rate = config.yaw_flip_rate * nl * 4.0 * sparse_grid
    flip_first = flip_start(config, spans, flip_rate)
    flipped = markov(on_grid(chain_u[0], spans, (T, N)), flip_rate, config.yaw_flip_exit, spans, flip_first)
    flipped = on_grid(flipped, spans, (T, N))
    # Models trained on the same data confuse the same objects: a shared chain plus their own.
    own_rate = (1.0 - config.confusion_share) * confusion_rate(config, cls)
    own_first = stationary_on(own_rate, config.confusion_exit)
    own_u = on_grid(chain_u[1], spans, (T, N))
    own_confused = markov(own_u, np.broadcast_to(own_rate, (T, N)), config.confusion_exit, spans, own_first)
    confused_grid = on_grid(shared.confused | own_confused, spans, (T, N))
    miss_latent = on_grid(shared.miss_latent, spans, (T, N))

    # --- misses -----------------------------------------------------------------------------
    in_grid = (
        scene.valid
        & (np.abs(geometry.ego_xyz[..., 0]) < model.range_m)
        & (np.abs(geometry.ego_xyz[..., 1]) < model.range_m)
    )
    p_detect = detection_probability(config, model, cls[None, :], points, r, geometry.neighbours)
    share = config.model_miss_share
    latent = np.sqrt(share) * miss_latent + np.sqrt(1.0 - share) * own
    detected = in_grid & (ndtr(latent) < p_detect)

    # Evaluated where the model outputs a box: at (td, nd), sweep-major (np.nonzero's order).
    td, nd = np.nonzero(detected)
    box_cls = cls[nd]
    box_points = points[td, nd]
    # Range enters every error term as (r / 50 m) ** range_power.
    far = (r[td, nd] / 50.0) ** config.range_power
    sparse = sparse_grid[td, nd]

    # --- localisation -----------------------------------------------------------------------
    sigma_c = loc * (config.centre_sigma_m + config.centre_sigma_per_50m * far + config.centre_sigma_sparse_m * sparse)
    box_e_centre = e_centre[td, nd]
    yaw_true = scene.boxes[td, nd, 6]
    # Boxes are less certain along their length than across it.
    along = 1.25 * sigma_c * box_e_centre[:, 0]
    across = 0.7 * sigma_c * box_e_centre[:, 1]
    c, s = np.cos(yaw_true), np.sin(yaw_true)
    centre = scene.boxes[td, nd, :3]
    centre[:, 0] += c * along - s * across
    centre[:, 1] += s * along + c * across
    centre[:, 2] += 0.5 * sigma_c * box_e_centre[:, 2]
    size_sigma = loc * config.size_sigma_log * (1.0 + far + sparse)
    size = scene.boxes[td, nd, 3:6] * np.exp(size_sigma[:, None] * e_size[td, nd])
    sigma_yaw = (
        loc
        * (config.yaw_sigma_rad + config.yaw_sigma_per_50m * far + config.yaw_sigma_sparse_rad * sparse)
        * CLASS_YAW_AMBIGUITY_BY_ID[box_cls]
    )
    yaw = wrap_angle(yaw_true + sigma_yaw * e_yaw[td, nd] + np.pi * flipped[td, nd])

    # --- classification ---------------------------------------------------------------------
    confused = confused_grid[td, nd]
    alternative = shared.alternative
    label = np.where(confused, alternative[nd], box_cls)

    # --- scores -----------------------------------------------------------------------------
    score_noise = rng.standard_normal(len(td))
    ghost_u = rng.random(len(td))
    error = np.sqrt(np.mean(box_e_centre**2, axis=-1))
    score_logit = (
        config.score_logit_base
        + config.score_visibility_gain * np.log1p(box_points)
        - config.score_range_gain * far
        - config.score_error_gain * error
        + 0.5 * CLASS_DETECTION_LOGIT_BY_ID[box_cls]
        - 0.5 * confused
        + model.score_bias
        + config.score_noise * score_noise
    )
    score = expit(score_logit)

    # --- ghosts -----------------------------------------------------------------------------
    p_ghost = np.clip(config.ghost_rate * fp * (1.0 + far), 0.0, 1.0)
    # The boxes with a ghost, as indices into the boxes and as (sweep, track).
    g = np.flatnonzero(ghost_u < p_ghost)
    tg, ng = td[g], nd[g]
    ghost_normal = rng.standard_normal((len(g), 5))
    ghost_scale_u, ghost_same_u, ghost_flip_u = rng.random((3, len(g)))
    ghost_centre = centre[g]
    ghost_centre[:, :2] += config.ghost_offset_m * ghost_normal[:, :2]
    ghost_boxes = np.concatenate(
        [
            ghost_centre,
            size[g] * np.exp(0.1 * ghost_normal[:, 2:]),
            wrap_angle(yaw[g] + np.pi * (ghost_flip_u < 0.2))[:, None],
        ],
        axis=1,
    )
    ghost_labels = np.where(ghost_same_u < GHOST_SAME_CLASS_PROB, label[g], alternative[ng])
    ghost_scale = uniform(ghost_scale_u, *config.ghost_score_factor)

    clutter = _clutter(scene, config, model, rng, fp)

    return RawDetections(
        np.concatenate([td, tg, clutter.sweep]),
        np.concatenate([np.concatenate([centre, size, yaw[:, None]], axis=1), ghost_boxes, clutter.boxes]),
        np.concatenate([label, ghost_labels, clutter.class_ids]).astype(np.int16),
        np.concatenate([score, score[g] * ghost_scale, clutter.scores]),
        np.concatenate([nd, ng, clutter.gt_index]).astype(np.int32),
    )


def _clutter(
    scene: Scene, config: PerceptionConfig, model: DetectorModel, rng: np.random.Generator, fp: float
) -> RawDetections:
    """Clutter false positives of one model: static objects born at a Poisson rate proportional to
    the grid's area, uniform over it (so most lie at range), living a geometric number of sweeps,
    each shown in a sweep of its life with `CLUTTER_EMISSION_PROB`, with a jittered centre."""
    T = scene.num_sweeps
    rate = config.clutter_per_sweep * fp * (model.range_m / 54.0) ** 2
    death = 1.0 / config.clutter_lifetime_sweeps
    # The loop makes the draws, sweep by sweep in a fixed order (the live count sets their sizes);
    # the arithmetic on them is done once for the scene afterwards.
    births: list[tuple[int, tuple]] = []
    alive = np.zeros(0, dtype=np.int64)  # the live objects, by birth order
    num_born = 0
    live, shown_u, jitter, score_noise = [], [], [], []
    for t in range(T):
        if len(alive):
            alive = alive[rng.random(len(alive)) >= death]
        count = rng.poisson(rate)
        if count:
            births.append((t, draw_clutter_births(rng, count)))
            alive = np.concatenate([alive, np.arange(num_born, num_born + count)])
            num_born += count
        live.append(alive)
        shown_u.append(rng.random(len(alive)))
        jitter.append(rng.normal(0.0, 0.1, (len(alive), 2)))
        score_noise.append(rng.standard_normal(len(alive)))

    objects, classes, logits = _clutter_objects(scene, config, model, births)
    shown_rows = np.concatenate(shown_u) < CLUTTER_EMISSION_PROB
    ids = np.concatenate(live)[shown_rows]
    boxes = objects[ids]
    boxes[:, :2] += np.concatenate(jitter)[shown_rows]
    scores = expit(logits[ids] + 0.3 * np.concatenate(score_noise)[shown_rows] + model.score_bias)
    sweep = np.repeat(np.arange(T), [len(a) for a in live])[shown_rows]
    return RawDetections(sweep, boxes, classes[ids].astype(np.int16), scores, np.full(len(ids), -1, dtype=np.int32))


def draw_clutter_births(rng: np.random.Generator, count: int) -> tuple[np.ndarray, ...]:
    """The random numbers of `count` new clutter objects, in their draw order (see `_clutter_objects`).

    Uniforms on [low, high) are drawn as `random()` and mapped later, which is how
    Generator.uniform makes them (low + (high - low) * random()): the along-side position and the
    class, adjacent in the stream, then come from one call. The side is drawn as a float32 uniform
    (see `side_of_ring`), which costs a fraction of Generator.integers's overhead.
    """
    radius = rng.random(count)  # Chebyshev radius
    side_u = rng.random(count, dtype=np.float32)  # side of the square ring
    along, class_u = rng.random((2, count))  # position along the side; class (as Generator.choice(p=...) draws it)
    log_size = rng.normal(0.0, 0.15, (count, 3))
    yaw_u = rng.random(count)
    logit_noise = rng.standard_normal(count)
    return radius, side_u, along, class_u, log_size, yaw_u, logit_noise


def _clutter_objects(
    scene: Scene, config: PerceptionConfig, model: DetectorModel, births: list[tuple[int, tuple]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes (B, 7, city frame), class ids (B,) and score logits (B,) of the clutter born in
    `births`: (sweep, `draw_clutter_births` draws) in birth order."""
    if not births:
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int64), np.zeros(0)
    radius, side_u, along_u, class_u, log_size, yaw_u, logit_noise = (
        np.concatenate(column) for column in zip(*(draws for _, draws in births))
    )
    side = side_of_ring(side_u)
    along = uniform(along_u, -1.0, 1.0)
    yaw = uniform(yaw_u, -np.pi, np.pi)
    xy_ego = _clutter_positions(radius, side, along, model.range_m, config.clutter_range_power)
    near = np.linalg.norm(xy_ego, axis=1) < CLUTTER_MIN_RANGE_M
    xy_ego[near] = np.sign(xy_ego[near] + 1e-9) * CLUTTER_MIN_RANGE_M
    cls = np.searchsorted(CLUTTER_CLASS_CDF, class_u, side="right")
    size = CLASS_MEAN_SIZE_BY_ID[cls] * np.exp(log_size)
    ego = np.concatenate([xy_ego, (size[:, 2:3] / 2.0) - 0.3], axis=1)
    # Into the city frame with one product per sweep: BLAS's rounding depends on the shapes of the
    # product, and these keep the calibrated numbers.
    xyz = np.empty_like(ego)
    start = 0
    for t, draws in births:
        rows = slice(start, start + len(draws[0]))
        xyz[rows] = ego[rows] @ scene.ego_rotation[t].T + scene.ego_translation[t]
        start = rows.stop
    boxes = np.concatenate([xyz, size, yaw[:, None]], axis=1)
    return boxes, cls, config.clutter_score_logit + 0.7 * logit_noise


def uniform(u: np.ndarray, low: float, high: float) -> np.ndarray:
    """Uniforms on [low, high) from `random()` draws `u`, with Generator.uniform's arithmetic."""
    return low + (high - low) * u


def side_of_ring(u: np.ndarray) -> np.ndarray:
    """int64 in 0..3 from float32 `random()` draws: what Generator.integers(0, 4) gives for the
    same 32-bit draws (both keep their top bits: Lemire's method for a power of 2 the top 2,
    a float32 uniform the top 24, exactly, so 4 * u truncates to the top 2)."""
    return (u * 4).astype(np.int64)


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


def ensemble_sweeps(
    boxes: np.ndarray,
    class_ids: np.ndarray,
    scores: np.ndarray,
    radius_m: float,
    gt_index: np.ndarray | None,
    sweep: np.ndarray,
    num_sweeps: int,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """`ensemble` of every sweep of a scene in one pass: the same result as one call per sweep.

    Args:
        boxes, class_ids, scores, radius_m, gt_index: as for `ensemble`, the boxes of all sweeps.
        sweep: (N,) int in [0, num_sweeps), the sweep of each box; only boxes of one sweep merge.
            Equal scores within a sweep keep the input order, as in `ensemble`.
        num_sweeps: how many sweeps to return (sweeps without a box give empty arrays).

    Returns:
        num_sweeps tuples as `ensemble` returns them.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    class_ids = np.asarray(class_ids)
    scores = np.asarray(scores, dtype=np.float64)
    sweep = np.asarray(sweep)
    n = len(scores)
    # Inputs are valid here (the production function checks them); the oracle is the algorithm only.
    if gt_index is None:
        gt_index = np.full(n, -1, dtype=np.int32)
    gt_index = np.asarray(gt_index)

    # Sweeps as 16-bit keys where they fit: numpy's stable sort of those is a radix sort, faster.
    sweep = sweep.astype(np.int16 if num_sweeps <= np.iinfo(np.int16).max else np.int64)
    # Rank by sweep, class, then decreasing score (stable: equal scores keep the input order).
    # Within a sweep this is the rank order of a single-sweep call, so every sum below adds the
    # same numbers in the same order as one call per sweep would.
    order = np.lexsort((np.arange(n), -scores, class_ids, sweep))
    ranked_xy = boxes[order, :2]
    earlier, later = ranked_close_pairs(ranked_xy, sweep[order], class_ids[order], radius_m)

    # The seed's greedy pass: in rank order, a box that no earlier reference merged is a reference and
    # merges the later boxes within the radius; a merged box belongs to the earliest reference.
    owner = greedy_clusters(n, earlier, later)

    w = np.maximum(scores[order], 1e-9)
    total = np.bincount(owner, weights=w, minlength=n)
    merged = np.stack([np.bincount(owner, weights=w * boxes[order, k], minlength=n) for k in range(6)], axis=1)
    sin = np.bincount(owner, weights=w * np.sin(boxes[order, 6]), minlength=n)
    cos = np.bincount(owner, weights=w * np.cos(boxes[order, 6]), minlength=n)
    refs = np.flatnonzero(owner == np.arange(n))
    out = np.empty((len(refs), 7))
    out[:, :6] = merged[refs] / total[refs, None]
    out[:, 6] = np.arctan2(sin[refs] / total[refs], cos[refs] / total[refs])
    # Exactly opposite headings of equal weight have no mean: keep the reference's.
    degenerate = (np.abs(sin[refs]) < 1e-12 * total[refs]) & (np.abs(cos[refs]) < 1e-12 * total[refs])
    out[degenerate, 6] = boxes[order[refs[degenerate]], 6]

    # Per sweep by decreasing score, ties in rank order; then cut into sweeps.
    ref_rows = order[refs]
    final = np.lexsort((np.arange(len(refs)), -scores[ref_rows], sweep[ref_rows]))
    ref_rows = ref_rows[final]
    columns = (
        out[final],
        class_ids[ref_rows].astype(np.int16),
        scores[ref_rows],
        gt_index[ref_rows].astype(np.int32),
    )
    ends = np.cumsum(np.bincount(sweep[ref_rows], minlength=num_sweeps)).tolist()
    return [tuple(c[a:b] for c in columns) for a, b in zip([0] + ends[:-1], ends)]


def ranked_close_pairs(
    ranked_xy: np.ndarray, ranked_sweep: np.ndarray, ranked_cls: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(earlier, later) ranks of the pairs of boxes of one sweep and class whose 2-D centres are
    closer than `radius_m` (strictly). The boxes are ranked, so that (sweep, class) runs are contiguous."""
    if len(ranked_xy) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    new_group = np.r_[True, (ranked_sweep[1:] != ranked_sweep[:-1]) | (ranked_cls[1:] != ranked_cls[:-1])]
    earlier, later, distance = close_pairs(ranked_xy, np.cumsum(new_group) - 1, radius_m)
    strict = distance < radius_m
    return earlier[strict], later[strict]


def close_pairs(xy: np.ndarray, group: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs of points of the same group within `radius_m` (inclusive) of each other.

    Args:
        xy: (N, 2) float64 points.
        group: (N,) int >= 0.
        radius_m: > 0.

    Returns:
        i, j (K,) int64 with i < j, and their distances (K,), from the unshifted points.
    """
    if len(xy) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
    # One 2-D tree for all groups: each group is shifted along x past the span of the previous
    # ones, so that points of different groups lie farther apart than the radius. The shift rounds
    # the coordinates (far below a micrometre), so the tree is asked for a slightly larger radius
    # and the distances are taken from the true points.
    x = xy[:, 0]
    span = np.ptp(x) + 2.0 * radius_m + 1.0
    shifted = np.column_stack([(x - x.min()) + group * span, xy[:, 1]])
    slack = 1e-9 * (np.abs(shifted).max() + radius_m)
    # A sliding-midpoint tree without shrunk nodes builds faster and, on these small clusters,
    # answers as fast; the pairs found do not depend on the tree's shape.
    tree = cKDTree(shifted, balanced_tree=False, compact_nodes=False)
    pairs = tree.query_pairs(r=radius_m + slack, p=2.0, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    distance = np.linalg.norm(xy[i] - xy[j], axis=1)
    keep = (distance <= radius_m) & (group[i] == group[j])
    return i[keep], j[keep], distance[keep]
