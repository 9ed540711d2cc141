"""The synthetic world, V4C's embedded default scene source.

A procedural city (`city.py`) populated the way real Argoverse 2 logs are: most objects parked or
waiting, traffic that follows lanes with the Intelligent Driver Model (IDM), slows for curves and
leaders, stops and goes at signalised intersections, changes lanes, pulls out of and into parking
spots; pedestrians that stand, stroll around blocks, pause, and cross at crosswalks on their signal;
cyclists in the lane; static objects (bollards, signs, construction zones) where they would stand.
An ego vehicle drives a route; a simulated LiDAR at the ego gives every box its visibility
(points inside the box, from range, apparent size and occlusion by other objects and buildings), so
hidden objects are marked the same way as in real logs, and boxes are annotated between a track's first
and last sighting, as AV2 annotators do.

`generate_scene(split, index)` is deterministic; the `train`, `val` and `test` splits draw from
disjoint random streams.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from v4c_env.scene import Scene, rotation_z, wrap_angle
from v4c_env.taxonomy import CATEGORY_TO_ID
from v4c_env.worlds.city import LANE_WIDTH_M, City, build_city, resample_by_spacing

SPLITS = ("train", "val", "test")
DT_S = 0.1
PATH_STEP_M = 0.5

# (mean length, width, height) and relative spread of each class, from AV2 annotation statistics.
CLASS_SIZES: dict[str, tuple[float, float, float]] = {
    "ARTICULATED_BUS": (18.0, 2.6, 3.2),
    "BICYCLE": (1.7, 0.6, 1.1),
    "BICYCLIST": (1.8, 0.7, 1.7),
    "BOLLARD": (0.3, 0.3, 1.0),
    "BOX_TRUCK": (8.0, 2.5, 3.3),
    "BUS": (12.0, 2.6, 3.2),
    "CONSTRUCTION_BARREL": (0.6, 0.6, 1.0),
    "CONSTRUCTION_CONE": (0.4, 0.4, 0.7),
    "DOG": (0.8, 0.3, 0.6),
    "LARGE_VEHICLE": (6.5, 2.3, 2.6),
    "MESSAGE_BOARD_TRAILER": (3.0, 1.8, 2.6),
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": (0.4, 0.5, 1.0),
    "MOTORCYCLE": (2.1, 0.8, 1.2),
    "MOTORCYCLIST": (2.1, 0.8, 1.6),
    "PEDESTRIAN": (0.6, 0.6, 1.7),
    "REGULAR_VEHICLE": (4.6, 1.9, 1.6),
    "SCHOOL_BUS": (11.0, 2.5, 3.0),
    "SIGN": (0.3, 0.7, 2.5),
    "STOP_SIGN": (0.2, 0.8, 2.4),
    "STROLLER": (0.9, 0.6, 1.0),
    "TRUCK": (9.0, 2.5, 3.2),
    "TRUCK_CAB": (6.0, 2.5, 3.4),
    "VEHICULAR_TRAILER": (10.0, 2.5, 3.5),
    "WHEELCHAIR": (1.1, 0.7, 1.3),
    "WHEELED_DEVICE": (1.0, 0.5, 1.1),
    "WHEELED_RIDER": (1.0, 0.6, 1.7),
}
SIZE_SPREAD = 0.08
LIDAR_HEIGHT_M = 1.9  # roof-mounted sensors of the AV2 vehicle
LIDAR_RANGE_EXPONENT = 1.7  # fitted to the points-per-box against range of real AV2 logs

PARKED_MIX = {"REGULAR_VEHICLE": 0.87, "LARGE_VEHICLE": 0.03, "BOX_TRUCK": 0.03, "TRUCK": 0.01,
              "VEHICULAR_TRAILER": 0.01, "MOTORCYCLE": 0.04, "SCHOOL_BUS": 0.01}  # fmt: skip
MOVING_MIX = {"REGULAR_VEHICLE": 0.84, "BUS": 0.04, "ARTICULATED_BUS": 0.01, "SCHOOL_BUS": 0.01,
              "BOX_TRUCK": 0.03, "TRUCK": 0.02, "LARGE_VEHICLE": 0.02, "TRUCK_CAB": 0.015,
              "MOTORCYCLIST": 0.015}  # fmt: skip
DESIRED_SPEED = {"BUS": 9.0, "ARTICULATED_BUS": 8.5, "SCHOOL_BUS": 9.0, "BOX_TRUCK": 10.0, "TRUCK": 10.0,
                 "TRUCK_CAB": 10.0, "LARGE_VEHICLE": 11.0, "MOTORCYCLIST": 13.0, "REGULAR_VEHICLE": 12.0,
                 "BICYCLIST": 4.5, "WHEELED_RIDER": 3.5}  # fmt: skip


@dataclass(frozen=True)
class SyntheticWorldConfig:
    """Parameters of the synthetic world. Build with `SyntheticWorldConfig.from_dict` to get a clear
    error for an unknown key; every value is validated.

    Densities are per kilometre of lane (traffic) or of sidewalk (pedestrians, street furniture).
    """

    num_sweeps: int = 156
    grid: tuple[int, int] = (3, 3)
    block_m: tuple[float, float] = (70.0, 110.0)
    two_lane_share: float = 0.5
    parking_share: float = 0.75
    parking_occupancy: float = 0.55
    moving_vehicles_per_lane_km: float = 26.0
    pull_out_share: float = 0.03
    pull_in_share: float = 0.03
    lane_change_probability: float = 0.15
    cyclists_per_lane_km: float = 1.2
    pedestrians_per_sidewalk_km: float = 45.0
    pedestrian_walking_share: float = 0.55
    pedestrian_crossing_share: float = 0.25
    bollard_rows_per_sidewalk_km: float = 4.0
    parked_bicycle_racks_per_sidewalk_km: float = 1.0
    signs_per_sidewalk_km: float = 8.0
    construction_zone_probability: float = 0.4
    ego_speed_m_per_s: tuple[float, float] = (6.0, 12.0)
    signal_cycle_s: tuple[float, float] = (20.0, 32.0)
    annotation_range_m: float = 150.0
    lidar_points_constant: float = 7500.0
    open_block_share: float = 0.15
    lidar_range_m: float = 200.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value, default = getattr(self, f.name), f.default
            if isinstance(default, tuple):
                ok = isinstance(value, tuple) and len(value) == 2 and all(_is_number(v) for v in value)
                if ok and isinstance(default[0], int):
                    ok = all(isinstance(v, (int, np.integer)) for v in value)
            elif isinstance(default, int):
                ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
            else:
                ok = _is_number(value)
            if not ok:
                raise ValueError(f"{f.name} must be like {default!r}, got {value!r}")
        if self.num_sweeps < 1:
            raise ValueError(f"num_sweeps must be >= 1, got {self.num_sweeps}")
        if len(self.grid) != 2 or min(self.grid) < 2:
            raise ValueError(f"grid must be two ints >= 2, got {self.grid}")
        for name in ("block_m", "ego_speed_m_per_s", "signal_cycle_s"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ValueError(f"{name} must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
        if self.block_m[0] < 40:
            raise ValueError(f"block_m must start at >= 40 m, got {self.block_m}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.endswith(("_share", "_occupancy", "_probability")) and not 0 <= value <= 1:
                raise ValueError(f"{f.name} must be in [0, 1], got {value}")
            if isinstance(value, float) and (not np.isfinite(value) or value < 0):
                raise ValueError(f"{f.name} must be finite and >= 0, got {value}")

    @classmethod
    def from_dict(cls, values: dict) -> "SyntheticWorldConfig":
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(values) - set(valid))
        if unknown:
            raise ValueError(f"unknown synthetic world keys {unknown}; valid keys: {', '.join(valid)}")
        fixed = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
        return cls(**fixed)


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def split_seed(split: str, index: int) -> np.random.SeedSequence:
    """The random stream of scene `index` of `split`; streams of different splits never coincide."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
    if index < 0:
        raise ValueError(f"scene index must be >= 0, got {index}")
    return np.random.SeedSequence(entropy=0x5EC4C, spawn_key=(SPLITS.index(split), index))


def generate_split(split: str, num_scenes: int, config: SyntheticWorldConfig | None = None) -> list[Scene]:
    """Scenes 0..num_scenes-1 of `split`."""
    return [generate_scene(split, i, config) for i in range(num_scenes)]


def generate_scene(split: str, index: int, config: SyntheticWorldConfig | None = None) -> Scene:
    """Scene `index` of `split`, deterministic."""
    config = config or SyntheticWorldConfig()
    rng = np.random.default_rng(split_seed(split, index))
    city = build_city(rng, config.grid, config.block_m, config.two_lane_share, config.parking_share,
                      config.open_block_share)  # fmt: skip
    world = _populate(city, config, rng)
    return _simulate(world, city, config, rng, scene_id=f"synthetic-{split}-{index:05d}")


# --------------------------------------------------------------------------------------------
# Population


@dataclass
class _Agents:
    """Everything in the world; row 0 is the ego. Path followers move, the others stand."""

    cls: list = dataclasses.field(default_factory=list)
    size: list = dataclasses.field(default_factory=list)
    pose: list = dataclasses.field(default_factory=list)  # x, y, yaw of standing agents
    path: list = dataclasses.field(default_factory=list)  # (P, 2) points or None
    stops: list = dataclasses.field(default_factory=list)  # [(s, node, axis)] signal stop lines
    holds: list = dataclasses.field(default_factory=list)  # [(s, kind, a, b)] waits along the path
    s0: list = dataclasses.field(default_factory=list)
    v: list = dataclasses.field(default_factory=list)
    v0: list = dataclasses.field(default_factory=list)
    yields: list = dataclasses.field(default_factory=list)
    follow: list = dataclasses.field(default_factory=list)  # (leader row, s offset, lateral) or None
    jitter: list = dataclasses.field(default_factory=list)

    def add(self, cls, rng, pose=None, path=None, stops=(), holds=(), s0=0.0, v=0.0, v0=0.0,
            yields=False, follow=None, jitter=0.0) -> int:  # fmt: skip
        mean = np.array(CLASS_SIZES[cls]) if cls != "EGO" else np.array([4.9, 1.9, 1.7])
        self.cls.append(cls)
        self.size.append(mean * np.exp(rng.normal(0, SIZE_SPREAD, 3)))
        self.pose.append(np.zeros(3) if pose is None else np.asarray(pose, float))
        self.path.append(path)
        self.stops.append(sorted(stops))
        self.holds.append(sorted(holds))
        self.s0.append(s0)
        self.v.append(v)
        self.v0.append(v0)
        self.yields.append(yields)
        self.follow.append(follow)
        self.jitter.append(jitter)
        return len(self.cls) - 1


HOLD_TIMED, HOLD_PED_SIGNAL = 0, 1


def _choice(rng, mix: dict[str, float]) -> str:
    names = list(mix)
    p = np.array([mix[n] for n in names])
    return names[rng.choice(len(names), p=p / p.sum())]


def _vehicle_path(city: City, rng, lane: int, start: int, length: float, lane_change_p: float):
    """A route along the lane graph from point `start` of `lane`: (P, 2) points and stop lines."""
    pieces, stops, total = [], [], 0.0
    points = city.lanes[lane].points[start:]
    while True:
        current = city.lanes[lane]
        if (not current.is_intersection and lane_change_p > 0 and len(points) > 50
                and rng.random() < lane_change_p):  # fmt: skip
            side = current.left if rng.random() < 0.5 else current.right
            if side < 0:
                side = current.left if current.left >= 0 else current.right
            if side >= 0:
                target = city.lanes[side].points[-len(points):]
                a = int(rng.integers(5, max(6, len(points) - 45)))
                b = min(len(points) - 2, a + int(rng.uniform(25, 40) / 1.0))
                w = np.clip((np.arange(len(points)) - a) / max(b - a, 1), 0, 1)
                w = w * w * (3 - 2 * w)
                points = points + w[:, None] * (target - points)
                lane = side
                current = city.lanes[lane]
        pieces.append(points)
        total += len(points) * 1.0
        if not current.is_intersection:
            stops.append((total, current.node_end, current.axis))
        if total >= length or not current.successors:
            break
        options = current.successors
        if current.is_intersection:
            lane = options[0]
        else:
            weights = np.array([_turn_weight(city, current, city.lanes[o]) for o in options])
            lane = options[rng.choice(len(options), p=weights / weights.sum())]
        points = city.lanes[lane].points
    path = resample_by_spacing(np.concatenate(pieces), PATH_STEP_M)
    return path, stops


def _turn_weight(city: City, lane_in, connector) -> float:
    d_in = lane_in.points[-1] - lane_in.points[-2]
    d_out = connector.points[-1] - connector.points[-2]
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    straight = abs(cross) < 0.5 * np.linalg.norm(d_in) * np.linalg.norm(d_out)
    return 3.0 if straight else 1.0


def _lane_point(city: City, rng, road_lanes_only: bool = True):
    lanes = [i for i, lane in enumerate(city.lanes) if not (road_lanes_only and lane.is_intersection)]
    weights = np.array([len(city.lanes[i].points) for i in lanes], float)
    lane = lanes[rng.choice(len(lanes), p=weights / weights.sum())]
    return lane, int(rng.integers(0, len(city.lanes[lane].points)))


def _lateral(path: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Shift path points by `offsets` metres to the right of the direction of travel."""
    tangent = np.gradient(path, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    right = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)
    return path + offsets[:, None] * right


def _smoothstep(x):
    x = np.clip(x, 0, 1)
    return x * x * (3 - 2 * x)


def _populate(city: City, config: SyntheticWorldConfig, rng) -> _Agents:
    agents = _Agents()
    horizon_m = lambda v: v * config.num_sweeps * DT_S + 40.0  # noqa: E731

    # The ego: a route from a lane near the middle of the city.
    centre = city.nodes.mean(axis=0)
    road_lanes = [i for i, lane in enumerate(city.lanes) if not lane.is_intersection]
    dists = [np.linalg.norm(city.lanes[i].points.mean(axis=0) - centre) for i in road_lanes]
    near = [road_lanes[i] for i in np.argsort(dists)[:8]]
    ego_lane = near[rng.integers(len(near))]
    ego_v0 = rng.uniform(*config.ego_speed_m_per_s)
    start = int(rng.integers(0, max(1, len(city.lanes[ego_lane].points) // 2)))
    path, stops = _vehicle_path(city, rng, ego_lane, start, horizon_m(ego_v0), 0.0)
    agents.add("EGO", rng, path=path, stops=stops, v=ego_v0 * rng.uniform(0.0, 1.0), v0=ego_v0, yields=True)

    lane_km = sum(len(lane.points) for lane in city.lanes if not lane.is_intersection) / 1000.0
    for _ in range(rng.poisson(config.moving_vehicles_per_lane_km * lane_km)):
        cls = _choice(rng, MOVING_MIX)
        lane, start = _lane_point(city, rng)
        v0 = DESIRED_SPEED[cls] * rng.uniform(0.8, 1.15)
        path, stops = _vehicle_path(city, rng, lane, start, horizon_m(v0) + 30, config.lane_change_probability)
        holds = []
        if cls in ("BUS", "ARTICULATED_BUS", "SCHOOL_BUS") and rng.random() < 0.3:
            holds.append((rng.uniform(10, 60), HOLD_TIMED, rng.uniform(3, 10), 0.0))  # a bus stop
        if rng.random() < config.pull_in_share and len(path) > 120:
            # Pull into the curb and stop at the end of the route.
            end = rng.uniform(30, min(len(path) * PATH_STEP_M - 5, 120))
            keep = int(end / PATH_STEP_M)
            path = path[:keep]
            s = np.arange(len(path)) * PATH_STEP_M
            path = _lateral(path, 2.9 * _smoothstep((s - (end - 18)) / 18))
            stops = [st for st in stops if st[0] < end]
        row = agents.add(cls, rng, path=path, stops=stops, holds=holds, v=v0 * rng.uniform(0.3, 1.0),
                         v0=v0, yields=True)  # fmt: skip
        if cls == "TRUCK_CAB":
            gap = agents.size[row][0] / 2 + CLASS_SIZES["VEHICULAR_TRAILER"][0] / 2 + 0.3
            agents.s0[row] = gap + 1.0
            agents.add("VEHICULAR_TRAILER", rng, path=path, follow=(row, -gap, 0.0))

    spots = city.parking_spots
    occupied = rng.random(len(spots)) < config.parking_occupancy
    for x, y, yaw in spots[occupied]:
        cls = _choice(rng, PARKED_MIX)
        if rng.random() < config.pull_out_share and cls == "REGULAR_VEHICLE":
            # Leaves its spot after a wait: a lateral blend from the curb into the lane.
            lane, start = _nearest_road_lane(city, np.array([x, y]), yaw)
            if lane >= 0:
                v0 = DESIRED_SPEED[cls] * rng.uniform(0.8, 1.1)
                path, stops = _vehicle_path(city, rng, lane, start, horizon_m(v0), 0.0)
                s = np.arange(len(path)) * PATH_STEP_M
                path = _lateral(path, 2.9 * (1 - _smoothstep((s - 2) / 16)))
                hold = (0.0, HOLD_TIMED, rng.uniform(0, config.num_sweeps * DT_S), 0.0)
                agents.add(cls, rng, path=path, stops=stops, holds=[hold], v0=v0, yields=True)
                continue
        yaw = yaw + rng.normal(0, 0.03) + (np.pi if rng.random() < 0.05 else 0.0)
        agents.add(cls, rng, pose=(x + rng.normal(0, 0.15), y + rng.normal(0, 0.15), yaw))

    for _ in range(rng.poisson(config.cyclists_per_lane_km * lane_km)):
        cls = "BICYCLIST" if rng.random() < 0.85 else "WHEELED_RIDER"
        lane, start = _lane_point(city, rng)
        v0 = DESIRED_SPEED[cls] * rng.uniform(0.7, 1.3)
        path, stops = _vehicle_path(city, rng, lane, start, horizon_m(v0), 0.0)
        path = _lateral(path, np.full(len(path), 1.1))
        agents.add(cls, rng, path=path, stops=stops, v=v0 * rng.uniform(0.5, 1), v0=v0, yields=True)

    _populate_sidewalks(city, config, rng, agents, horizon_m)
    _populate_street_furniture(city, config, rng, agents)
    return agents


def _nearest_road_lane(city: City, xy: np.ndarray, yaw: float) -> tuple[int, int]:
    best, best_d, best_i = -1, 6.0, 0
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    for li, lane in enumerate(city.lanes):
        if lane.is_intersection or lane.right >= 0:
            continue  # only the outer lane borders the curb
        direction = lane.points[-1] - lane.points[0]
        if direction @ heading <= 0:
            continue
        d = np.linalg.norm(lane.points - xy, axis=1)
        i = int(np.argmin(d))
        if d[i] < best_d:
            best, best_d, best_i = li, d[i], i
    return best, best_i


def _loop_walk(loop: np.ndarray, rng, length: float) -> np.ndarray:
    """A walk along a closed sidewalk loop from a random point, either way round, `length` metres."""
    ring = loop[:-1]
    start = int(rng.integers(len(ring)))
    ring = np.roll(ring, -start, axis=0)
    if rng.random() < 0.5:
        ring = ring[::-1]
    laps = int(np.ceil(length / max(len(ring), 1))) + 1
    return np.concatenate([ring] * laps)[: max(2, int(length) + 2)]


def _populate_sidewalks(city: City, config, rng, agents: _Agents, horizon_m) -> None:
    sidewalk_km = sum(len(loop) for loop in city.sidewalk_loops) / 1000.0
    offsets = lambda: rng.uniform(-1.2, 1.2)  # noqa: E731 - spread across the sidewalk's width
    for _ in range(rng.poisson(config.pedestrians_per_sidewalk_km * sidewalk_km)):
        loop = city.sidewalk_loops[rng.integers(len(city.sidewalk_loops))]
        cls = "WHEELCHAIR" if rng.random() < 0.01 else "PEDESTRIAN"
        if rng.random() >= config.pedestrian_walking_share:
            # Standing: waiting, talking, at a door; sometimes in groups.
            p = loop[rng.integers(len(loop))] + rng.normal(0, 0.6, 2)
            for k in range(1 if rng.random() < 0.7 else int(rng.integers(2, 4))):
                q = p + rng.normal(0, 0.7, 2) * (k > 0)
                agents.add(cls, rng, pose=(q[0], q[1], rng.uniform(-np.pi, np.pi)), jitter=0.03)
            continue
        v0 = rng.uniform(1.0, 1.6) * (0.7 if cls == "WHEELCHAIR" else 1.0)
        holds = []
        if rng.random() < config.pedestrian_crossing_share:
            path, holds = _crossing_path(city, rng, horizon_m(v0))
        else:
            path = _loop_walk(loop, rng, horizon_m(v0))
            path = path + rng.normal(0, 0.1) + offsets() * 0
        if path is None:
            continue
        path = resample_by_spacing(path, PATH_STEP_M)
        path = _lateral(path, np.full(len(path), offsets()))
        for _pause in range(rng.poisson(0.6)):
            holds.append((rng.uniform(2, len(path) * PATH_STEP_M), HOLD_TIMED, rng.uniform(2, 8), 0.0))
        row = agents.add(cls, rng, path=path, holds=holds, v=v0 * rng.uniform(0, 1), v0=v0)
        r = rng.random()
        if r < 0.05:
            agents.add("DOG", rng, path=path, follow=(row, 0.9, rng.choice([-0.7, 0.7])))
        elif r < 0.08:
            agents.add("STROLLER", rng, path=path, follow=(row, 0.8, 0.0))

    for _ in range(rng.poisson(0.03 * sidewalk_km * 60)):
        loop = city.sidewalk_loops[rng.integers(len(city.sidewalk_loops))]
        path = resample_by_spacing(_loop_walk(loop, rng, horizon_m(3.0)), PATH_STEP_M)
        agents.add("WHEELED_RIDER", rng, path=path, v=2.5, v0=rng.uniform(2.0, 3.5))


def _crossing_path(city: City, rng, length: float):
    """Walk to a crosswalk, wait for the walk signal, cross, and walk on along the far sidewalk."""
    k = int(rng.integers(len(city.crosswalks)))
    polygon = city.crosswalks[k]
    mid_near = (polygon[0] + polygon[1]) / 2  # the crosswalk's two ends across the road
    mid_far = (polygon[2] + polygon[3]) / 2
    if rng.random() < 0.5:
        mid_near, mid_far = mid_far, mid_near
    across = (mid_far - mid_near) / np.linalg.norm(mid_far - mid_near)
    a = mid_near - across * 1.75
    b = mid_far + across * 1.75
    along = np.array([across[1], -across[0]]) * rng.choice([-1.0, 1.0])
    approach = rng.uniform(3, 25)
    before = np.linspace(a - along * approach, a, max(2, int(approach) + 1))
    crossing = np.linspace(a, b, max(2, int(np.linalg.norm(b - a)) + 1))
    rest = max(length - approach - np.linalg.norm(b - a), 5.0)
    turn = rng.choice([-1.0, 1.0])
    after = np.linspace(b, b + along * turn * rest, max(2, int(rest) + 1))
    path = np.concatenate([before, crossing[1:], after[1:]])
    hold = (approach - 0.3, HOLD_PED_SIGNAL, city.crosswalk_node[k], city.crosswalk_axis[k])
    return path, [hold]


def _populate_street_furniture(city: City, config, rng, agents: _Agents) -> None:
    sidewalk_km = sum(len(loop) for loop in city.sidewalk_loops) / 1000.0

    def along_loop(n_points: int, spacing: float, outward: float):
        loop = city.sidewalk_loops[rng.integers(len(city.sidewalk_loops))]
        i = int(rng.integers(len(loop) - 1))
        d = loop[(i + 1) % len(loop)] - loop[i]
        d /= max(np.linalg.norm(d), 1e-9)
        normal = np.array([-d[1], d[0]])
        ends = [loop[i] + d * spacing * j + normal * outward for j in range(n_points)]
        return ends, np.arctan2(d[1], d[0])

    for _ in range(rng.poisson(config.bollard_rows_per_sidewalk_km * sidewalk_km)):
        points, yaw = along_loop(int(rng.integers(4, 16)), rng.uniform(1.2, 2.0), rng.choice([-1.6, 1.6]))
        for p in points:
            agents.add("BOLLARD", rng, pose=(p[0], p[1], yaw))
    for _ in range(rng.poisson(config.parked_bicycle_racks_per_sidewalk_km * sidewalk_km)):
        cls = "BICYCLE" if rng.random() < 0.8 else "WHEELED_DEVICE"
        points, yaw = along_loop(int(rng.integers(2, 10)), 0.8, 1.4)
        for p in points:
            agents.add(cls, rng, pose=(p[0], p[1], yaw + np.pi / 2 + rng.normal(0, 0.1)))
    for _ in range(rng.poisson(config.signs_per_sidewalk_km * sidewalk_km)):
        (p,), yaw = along_loop(1, 0.0, rng.choice([-1.6, 1.6]))
        agents.add("SIGN", rng, pose=(p[0], p[1], yaw))
    for node, centre in enumerate(city.nodes):
        if rng.random() < 0.25:
            r = city.node_radius[node] + 1.5
            corner = centre + r * np.array([rng.choice([-1, 1]), rng.choice([-1, 1])])
            agents.add("STOP_SIGN", rng, pose=(corner[0], corner[1], rng.uniform(-np.pi, np.pi)))
    for k, polygon in enumerate(city.crosswalks):
        if rng.random() < 0.04:
            p = polygon[:4].mean(axis=0)
            agents.add("MOBILE_PEDESTRIAN_CROSSING_SIGN", rng, pose=(p[0], p[1], 0.0))
    if rng.random() < config.construction_zone_probability:
        # A closed curb lane: a taper of cones and barrels, a message board trailer at its head.
        lanes = [i for i, lane in enumerate(city.lanes) if not lane.is_intersection and lane.right < 0]
        lane = city.lanes[lanes[rng.integers(len(lanes))]]
        n = len(lane.points)
        a = int(rng.integers(0, max(1, n - 40)))
        b = min(n - 1, a + int(rng.uniform(20, 40)))
        d = lane.points[min(a + 1, n - 1)] - lane.points[a]
        d /= max(np.linalg.norm(d), 1e-9)
        right = np.array([d[1], -d[0]])
        for i in range(a, b, int(rng.integers(4, 7))):
            p = lane.points[i] - right * (LANE_WIDTH_M / 2 - 0.3) * min(1.0, (i - a) / 9)
            cls = "CONSTRUCTION_CONE" if rng.random() < 0.7 else "CONSTRUCTION_BARREL"
            agents.add(cls, rng, pose=(p[0], p[1], rng.uniform(-np.pi, np.pi)))
        head = lane.points[a] + right * 0.3 - d * 4
        agents.add("MESSAGE_BOARD_TRAILER", rng, pose=(head[0], head[1], np.arctan2(d[1], d[0])))
        if rng.random() < 0.3:
            q = lane.points[b] + right * 3.5
            agents.add("MOBILE_PEDESTRIAN_CROSSING_SIGN", rng, pose=(q[0], q[1], 0.0))


# --------------------------------------------------------------------------------------------
# Simulation


def _signal_green(offset: np.ndarray, cycle: np.ndarray, node: np.ndarray, axis: np.ndarray, t: float):
    """Vehicles along `axis` at `node` may go: axis 0 in the first half, axis 1 in the second, each
    half ending with 2 s of all-red."""
    phase = (t + offset[node]) % cycle[node]
    half = cycle[node] / 2
    return np.where(axis == 0, phase < half - 2.0, (phase >= half) & (phase < 2 * half - 2.0))


def _simulate(agents: _Agents, city: City, config: SyntheticWorldConfig, rng, scene_id: str) -> Scene:
    n = len(agents.cls)
    T = config.num_sweeps
    size = np.array(agents.size)
    moving = np.array([p is not None and f is None for p, f in zip(agents.path, agents.follow)])
    followers = [i for i in range(n) if agents.follow[i] is not None]
    rows = np.nonzero(moving)[0]

    # All paths in one array: row i's points are flat[start[i] : start[i] + count[i]].
    paths = [agents.path[i] if agents.path[i] is not None else np.zeros((2, 2)) for i in range(n)]
    count = np.array([len(p) for p in paths])
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    flat = np.concatenate(paths)
    tangent = np.gradient(flat, axis=0)
    # np.gradient's central differences straddle two paths at their ends: one-sided there instead.
    first, last = start, start + count - 1
    tangent[first] = flat[first + 1] - flat[first]
    tangent[last] = flat[last] - flat[last - 1]
    heading_flat = np.arctan2(tangent[:, 1], tangent[:, 0])
    speed_limit = _curve_speed_limits(flat, start, count)

    offset = rng.uniform(0, 60, len(city.nodes))
    cycle = rng.uniform(*config.signal_cycle_s, len(city.nodes))

    s = np.array(agents.s0, float)
    v = np.array(agents.v, float)
    v0 = np.array(agents.v0, float)
    yields = np.array(agents.yields)
    stop_ptr = np.zeros(n, dtype=int)
    hold_ptr = np.zeros(n, dtype=int)
    hold_timer = np.zeros(n)
    static_pose = np.array(agents.pose)
    jitter = np.array(agents.jitter)
    drift = np.zeros((n, 2))

    xy_hist = np.zeros((T, n, 2))
    yaw_hist = np.zeros((T, n))
    vel_hist = np.zeros((T, n, 2))
    path_end = (count - 1) * PATH_STEP_M

    def place(s_now):
        u = np.clip(s_now / PATH_STEP_M, 0, count - 1.000001)
        i0 = np.floor(u).astype(int)
        f = (u - i0)[:, None]
        g = start + i0
        return flat[g] * (1 - f) + flat[g + 1] * f, heading_flat[g + (f[:, 0] > 0.5)]

    prev_xy = None
    for t in range(T):
        time = t * DT_S
        xy, yaw = place(s)
        for i in followers:
            leader, ds, lateral = agents.follow[i]
            s[i] = s[leader] + ds
            v[i] = v[leader]
        xy, yaw = place(s)
        for i in followers:
            _, _, lateral = agents.follow[i]
            right = np.array([np.sin(yaw[i]), -np.cos(yaw[i])])
            xy[i] = xy[i] + lateral * right
        standing = np.array([p is None for p in agents.path])
        drift = 0.9 * drift + rng.normal(0, 1, (n, 2)) * jitter[:, None]
        xy[standing] = static_pose[standing, :2] + drift[standing]
        yaw[standing] = static_pose[standing, 2]
        xy_hist[t], yaw_hist[t] = xy, yaw
        if prev_xy is not None:
            vel_hist[t] = (xy - prev_xy) / DT_S
        prev_xy = xy.copy()

        # IDM for the path followers: the nearest obstacle is a leader, a wait, a red signal or the
        # end of the route.
        gap = path_end[rows] - s[rows] + 1.0
        lead_v = np.zeros(len(rows))
        if yields[rows].any():
            g_leader, v_leader = _leaders(rows[yields[rows]], xy, yaw, v, size, n)
            sub = yields[rows]
            better = g_leader < gap[sub]
            gap[sub] = np.where(better, g_leader, gap[sub])
            lead_v[sub] = np.where(better, v_leader, 0.0)
        for k, i in enumerate(rows):
            stops = agents.stops[i]
            while stop_ptr[i] < len(stops) and stops[stop_ptr[i]][0] * 1.0 < s[i] - 0.5:
                stop_ptr[i] += 1
            if stop_ptr[i] < len(stops):
                s_stop, node, axis = stops[stop_ptr[i]]
                d = s_stop - s[i] - size[i, 0] / 2
                if d > v[i] ** 2 / (2 * 4.0) and not _signal_green(offset, cycle, node, axis, time):
                    if d < gap[k]:
                        gap[k], lead_v[k] = d, 0.0
            holds = agents.holds[i]
            if hold_ptr[i] < len(holds):
                s_hold, kind, a, b = holds[hold_ptr[i]]
                d = s_hold - s[i]
                if kind == HOLD_TIMED:
                    if d < 1.5 and v[i] < 0.2:
                        hold_timer[i] += DT_S
                    release = hold_timer[i] >= a
                else:
                    release = d < 3.0 and bool(_signal_green(offset, cycle, int(a), 1 - int(b), time))
                if release or d < -2.0:
                    hold_ptr[i] += 1
                    hold_timer[i] = 0.0
                elif d + 0.5 < gap[k]:
                    gap[k], lead_v[k] = max(d + 0.5, 0.05), 0.0

        vr, v0r = v[rows], v0[rows]
        limit = speed_limit[start[rows] + np.clip((s[rows] / PATH_STEP_M).astype(int), 0, count[rows] - 1)]
        desired = np.maximum(np.minimum(v0r, limit), 0.5)
        a_max = np.where(v0r > 3.0, 1.5, 1.0)
        b_comf = np.where(v0r > 3.0, 2.0, 1.5)
        s_min = np.where(v0r > 3.0, 2.0, 0.5)
        headway = np.where(v0r > 3.0, 1.4, 0.6)
        star = s_min + np.maximum(0.0, vr * headway + vr * (vr - lead_v) / (2 * np.sqrt(a_max * b_comf)))
        acc = a_max * (1 - (vr / desired) ** 4 - (star / np.maximum(gap, 0.05)) ** 2)
        acc = np.clip(acc, -8.0, a_max)
        v[rows] = np.maximum(vr + acc * DT_S, 0.0)
        s[rows] = np.minimum(s[rows] + v[rows] * DT_S, path_end[rows])

    vel_hist[0] = vel_hist[1] if T > 1 else 0.0
    return _assemble(agents, city, config, rng, scene_id, xy_hist, yaw_hist, vel_hist, size)


def _curve_speed_limits(flat: np.ndarray, start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Speed limit at every path point: lateral acceleration under 2 m/s^2 on curves, approached with
    a deceleration of at most 1.5 m/s^2."""
    limit = np.full(len(flat), 30.0)
    for a, c in zip(start, count):
        if c < 5:
            continue
        p = flat[a : a + c]
        d1 = np.gradient(p, PATH_STEP_M, axis=0)
        d2 = np.gradient(d1, PATH_STEP_M, axis=0)
        kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
            np.linalg.norm(d1, axis=1) ** 3, 1e-6
        )
        local = np.sqrt(2.0 / np.maximum(kappa, 1e-4))
        # Anticipate: v(s)^2 <= v(s')^2 + 2 b (s' - s) for every s' ahead.
        out = local.copy()
        for i in range(c - 2, -1, -1):
            out[i] = min(out[i], np.sqrt(out[i + 1] ** 2 + 2 * 1.5 * PATH_STEP_M))
        limit[a : a + c] = out
    return limit


def _leaders(rows, xy, yaw, v, size, n):
    """Gap to, and speed of, the nearest object ahead of each row in its corridor."""
    heading = np.stack([np.cos(yaw[rows]), np.sin(yaw[rows])], axis=1)
    rel = xy[None, :, :] - xy[rows][:, None, :]
    lon = np.einsum("rnk,rk->rn", rel, heading)
    lat = rel[..., 0] * heading[:, None, 1] - rel[..., 1] * heading[:, None, 0]
    corridor = (size[rows, 1][:, None] + size[None, :, 1]) / 2 + 0.3
    ahead = (lon > 0.1) & (np.abs(lat) < corridor) & (lon < 60.0)
    ahead[np.arange(len(rows)), rows] = False
    gap = np.where(ahead, lon - (size[rows, 0][:, None] + size[None, :, 0]) / 2, np.inf)
    j = np.argmin(gap, axis=1)
    g = gap[np.arange(len(rows)), j]
    rel_yaw = yaw[j] - yaw[rows]
    lead_speed = np.maximum(v[j] * np.cos(rel_yaw), 0.0)
    return np.where(np.isfinite(g), np.maximum(g, 0.05), np.inf), np.where(np.isfinite(g), lead_speed, 0.0)


# --------------------------------------------------------------------------------------------
# Sensor and assembly


def lidar_visibility(
    ego_xy: np.ndarray,
    xy: np.ndarray,
    yaw: np.ndarray,
    size: np.ndarray,
    buildings: np.ndarray,
    points_constant: float,
    max_range_m: float,
    sensor_height_m: float = LIDAR_HEIGHT_M,
) -> np.ndarray:
    """Simulated LiDAR points inside each box of one sweep.

    Points grow with the box's apparent width and visible height and fall with the square of range.
    Five rays sweep each object; along a ray, a nearer object casts a shadow whose top is the line
    from the sensor over that object's roof, so a car behind a car still shows its upper part and a
    pedestrian its head, while a truck hides what is behind it. Buildings hide everything.

    Args:
        ego_xy: (2,); xy: (N, 2); yaw: (N,); size: (N, 3) length, width, height;
        buildings: (B, 4) xmin, ymin, xmax, ymax.

    Returns:
        (N,) float64 expected points (before sampling noise).
    """
    rel = xy - ego_xy
    r = np.maximum(np.linalg.norm(rel, axis=1), 0.5)
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    view = bearing - yaw
    apparent = np.abs(size[:, 0] * np.sin(view)) + np.abs(size[:, 1] * np.cos(view))
    half_angle = np.arctan2(apparent / 2, r)
    height = size[:, 2]

    fractions = np.linspace(-0.8, 0.8, 5)
    ray_bearing = bearing[:, None] + fractions[None, :] * half_angle[:, None]  # (N, 5)
    # |bearing difference| < half angle  <=>  cos(difference) > cos(half angle), as half angles < pi/2.
    ray_dir = np.stack([np.cos(ray_bearing), np.sin(ray_bearing)], axis=-1)  # (N, 5, 2)
    obj_dir = np.stack([np.cos(bearing), np.sin(bearing)], axis=-1)  # (N, 2)
    # The (N, 5, N) arrays in float32: a visibility fraction needs no more, and it halves the cost.
    covers = (ray_dir.astype(np.float32) @ obj_dir.T.astype(np.float32)) > np.cos(half_angle).astype(np.float32)
    nearer = r[None, :] < r[:, None] - 0.5  # (N target, N occluder)
    # Height of occluder j's shadow at target i's range.
    shadow = sensor_height_m + (height[None, :] - sensor_height_m) * (r[:, None] / r[None, :])
    shadow = np.where(nearer, np.maximum(shadow, 0.0), 0.0).astype(np.float32)
    top = (covers * shadow[:, None, :]).max(axis=2).astype(np.float64)  # (N, 5)
    seen = np.clip((height[:, None] - top) / height[:, None], 0.0, 1.0)

    if len(buildings):
        end = ego_xy + ray_dir * (r[:, None, None] - 1.0)
        hidden = _segments_hit_boxes(ego_xy, end.reshape(-1, 2), buildings).reshape(seen.shape)
        seen = np.where(hidden, 0.0, seen)
    visible = seen.mean(axis=1)
    # Fewer beams reach far objects, but the returns spread less than the inverse square of range.
    points = points_constant * apparent * np.minimum(height, 2.5) / r**LIDAR_RANGE_EXPONENT * visible
    return np.where(r < max_range_m, points, 0.0)


def _segments_hit_boxes(origin: np.ndarray, ends: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(M,) bool: does the segment origin->ends[m] cross any axis-aligned box (slab test)?"""
    d = ends - origin
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (boxes[None, :, 0:2] - origin) * inv[:, None, :]
        t2 = (boxes[None, :, 2:4] - origin) * inv[:, None, :]
    t_near = np.minimum(t1, t2).max(axis=2)
    t_far = np.maximum(t1, t2).min(axis=2)
    return ((t_near <= t_far) & (t_far >= 0) & (t_near <= 1)).any(axis=1)


def _assemble(agents, city, config, rng, scene_id, xy, yaw, vel, size) -> Scene:
    T = xy.shape[0]
    ego_xy, ego_yaw = xy[:, 0], yaw[:, 0]
    obj = slice(1, None)
    xy, yaw, vel, size = xy[:, obj], yaw[:, obj], vel[:, obj], size[obj]
    classes = np.array([CATEGORY_TO_ID[c] for c in agents.cls[1:]], dtype=np.int16)

    points = np.zeros(xy.shape[:2])
    in_range = np.linalg.norm(xy - ego_xy[:, None], axis=-1) < config.annotation_range_m
    for t in range(T):
        m = in_range[t]
        if m.any():
            points[t, m] = lidar_visibility(
                ego_xy[t], xy[t, m], yaw[t, m], size[m], city.buildings,
                config.lidar_points_constant, config.lidar_range_m,
            )  # fmt: skip
    visibility = rng.poisson(points).astype(np.int32)

    # Annotated from first to last sighting, as AV2 annotators label (hidden stretches included).
    seen = (visibility > 0) & in_range
    keep = seen.any(axis=0)
    first = np.argmax(seen, axis=0)
    last = T - 1 - np.argmax(seen[::-1], axis=0)
    sweeps = np.arange(T)[:, None]
    valid = (sweeps >= first) & (sweeps <= last) & keep & in_range
    cols = np.nonzero(valid.any(axis=0))[0]

    boxes = np.zeros((T, len(cols), 7))
    boxes[..., :2] = xy[:, cols]
    boxes[..., 2] = size[cols, 2] / 2
    boxes[..., 3:6] = size[cols]
    boxes[..., 6] = wrap_angle(yaw[:, cols])
    velocities = np.zeros((T, len(cols), 3))
    velocities[..., :2] = vel[:, cols]
    v = valid[:, cols]
    boxes[~v] = 0.0
    velocities[~v] = 0.0

    timestamps = (np.arange(T) * 100_000_000 + 315_970_000_000_000_000).astype(np.int64)
    ego_translation = np.zeros((T, 3))
    ego_translation[:, :2] = ego_xy
    return Scene(
        scene_id=scene_id,
        city="synthetic",
        timestamps_ns=timestamps,
        ego_translation=ego_translation,
        ego_rotation=rotation_z(ego_yaw),
        boxes=boxes,
        velocities=velocities,
        valid=v,
        visibility=np.where(v, visibility[:, cols], 0).astype(np.int32),
        track_ids=np.array([f"{scene_id}-{c:04d}" for c in cols], dtype=object),
        class_ids=classes[cols],
        map=city.scene_map(),
    )
