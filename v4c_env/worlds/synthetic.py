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

from v4c_env.config import check_fields, checked, from_mapping, integer, number, pair
from v4c_env.geometry import SWEEP_DT_S, rotation_z, wrap_angle
from v4c_env.scene import Scene
from v4c_env.taxonomy import CATEGORY_TO_ID
from v4c_env.worlds.city import LANE_WIDTH_M, City, build_city, resample_by_spacing
from v4c_env.worlds.lidar import lidar_points
from v4c_env.worlds.traffic import (
    HOLD_PED_SIGNAL,
    HOLD_TIMED,
    PATH_STEP_M,
    curve_speed_limits,
    flat_table,
    idm_advance,
    obstacle_gaps,
    place_agents,
)

SPLITS = ("train", "val", "test")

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

PARKED_MIX = {
    "REGULAR_VEHICLE": 0.87,
    "LARGE_VEHICLE": 0.03,
    "BOX_TRUCK": 0.03,
    "TRUCK": 0.01,
    "VEHICULAR_TRAILER": 0.01,
    "MOTORCYCLE": 0.04,
    "SCHOOL_BUS": 0.01,
}
MOVING_MIX = {
    "REGULAR_VEHICLE": 0.84,
    "BUS": 0.04,
    "ARTICULATED_BUS": 0.01,
    "SCHOOL_BUS": 0.01,
    "BOX_TRUCK": 0.03,
    "TRUCK": 0.02,
    "LARGE_VEHICLE": 0.02,
    "TRUCK_CAB": 0.015,
    "MOTORCYCLIST": 0.015,
}
DESIRED_SPEED = {
    "BUS": 9.0,
    "ARTICULATED_BUS": 8.5,
    "SCHOOL_BUS": 9.0,
    "BOX_TRUCK": 10.0,
    "TRUCK": 10.0,
    "TRUCK_CAB": 10.0,
    "LARGE_VEHICLE": 11.0,
    "MOTORCYCLIST": 13.0,
    "REGULAR_VEHICLE": 12.0,
    "BICYCLIST": 4.5,
    "WHEELED_RIDER": 3.5,
}


_SHARE = number(low=0.0, high=1.0)
_DENSITY = number(low=0.0)


@dataclass(frozen=True)
class SyntheticWorldConfig:
    """Parameters of the synthetic world. Build with `SyntheticWorldConfig.from_dict` to get a clear
    error for an unknown key; every value is validated.

    Densities are per kilometre of lane (traffic) or of sidewalk (pedestrians, street furniture).
    """

    num_sweeps: int = checked(156, integer(low=1))
    grid: tuple[int, int] = checked((3, 3), pair(integer(low=2)))
    block_m: tuple[float, float] = checked((70.0, 110.0), pair(number(low=40.0), ordered=True))
    two_lane_share: float = checked(0.5, _SHARE)
    parking_share: float = checked(0.75, _SHARE)
    parking_occupancy: float = checked(0.55, _SHARE)
    moving_vehicles_per_lane_km: float = checked(26.0, _DENSITY)
    pull_out_share: float = checked(0.03, _SHARE)
    pull_in_share: float = checked(0.03, _SHARE)
    lane_change_probability: float = checked(0.15, _SHARE)
    cyclists_per_lane_km: float = checked(1.2, _DENSITY)
    pedestrians_per_sidewalk_km: float = checked(45.0, _DENSITY)
    pedestrian_walking_share: float = checked(0.55, _SHARE)
    pedestrian_crossing_share: float = checked(0.25, _SHARE)
    bollard_rows_per_sidewalk_km: float = checked(4.0, _DENSITY)
    parked_bicycle_racks_per_sidewalk_km: float = checked(1.0, _DENSITY)
    signs_per_sidewalk_km: float = checked(8.0, _DENSITY)
    construction_zone_probability: float = checked(0.4, _SHARE)
    ego_speed_m_per_s: tuple[float, float] = checked((6.0, 12.0), pair(_DENSITY, ordered=True))
    signal_cycle_s: tuple[float, float] = checked((20.0, 32.0), pair(_DENSITY, ordered=True))
    annotation_range_m: float = checked(150.0, _DENSITY)
    lidar_points_constant: float = checked(7500.0, _DENSITY)
    open_block_share: float = checked(0.15, _SHARE)
    lidar_range_m: float = checked(200.0, _DENSITY)

    def __post_init__(self) -> None:
        check_fields(self)

    @classmethod
    def from_dict(cls, values: dict) -> SyntheticWorldConfig:
        return from_mapping(cls, values, "synthetic world")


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
    city = build_city(
        rng, config.grid, config.block_m, config.two_lane_share, config.parking_share, config.open_block_share
    )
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

    def add(
        self,
        cls,
        rng,
        pose=None,
        path=None,
        stops=(),
        holds=(),
        s0=0.0,
        v=0.0,
        v0=0.0,
        yields=False,
        follow=None,
        jitter=0.0,
    ) -> int:
        self.cls.append(cls)
        self.size.append(_MEAN_SIZE[cls] * np.exp(rng.normal(0, SIZE_SPREAD, 3)))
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


_MEAN_SIZE = {cls: np.array(mean) for cls, mean in CLASS_SIZES.items()} | {"EGO": np.array([4.9, 1.9, 1.7])}


def _mix(mix: dict[str, float]) -> tuple[list[str], np.ndarray]:
    """Class names and their probabilities, as `_choice` draws from them."""
    p = np.array(list(mix.values()))
    return list(mix), p / p.sum()


_PARKED, _MOVING = _mix(PARKED_MIX), _mix(MOVING_MIX)


def _choice(rng, mix: tuple[list[str], np.ndarray]) -> str:
    names, p = mix
    return names[rng.choice(len(names), p=p)]


class _Routes:
    """Drawing routes on one city's lane graph; what depends on the city alone is computed once."""

    def __init__(self, city: City):
        self.city = city
        self.road_lanes = [i for i, lane in enumerate(city.lanes) if not lane.is_intersection]
        weights = np.array([len(city.lanes[i].points) for i in self.road_lanes], float)
        self.road_lane_p = weights / weights.sum()
        self._turn_p: dict[int, np.ndarray] = {}

    def lane_point(self, rng) -> tuple[int, int]:
        """A point on a road lane, uniform along the lanes' length: (lane, point index)."""
        lane = self.road_lanes[rng.choice(len(self.road_lanes), p=self.road_lane_p)]
        return lane, int(rng.integers(0, len(self.city.lanes[lane].points)))

    def turn_p(self, lane: int) -> np.ndarray:
        """The probabilities of the connectors out of road lane `lane`: straight on 3x a turn."""
        if lane not in self._turn_p:
            current = self.city.lanes[lane]
            weights = np.array([_turn_weight(current, self.city.lanes[o]) for o in current.successors])
            self._turn_p[lane] = weights / weights.sum()
        return self._turn_p[lane]


def _vehicle_path(routes: _Routes, rng, lane: int, start: int, length: float, lane_change_p: float):
    """A route along the lane graph from point `start` of `lane`: (P, 2) points and stop lines."""
    city = routes.city
    pieces, stops, total = [], [], 0.0
    points = city.lanes[lane].points[start:]
    while True:
        current = city.lanes[lane]
        if not current.is_intersection and lane_change_p > 0 and len(points) > 50 and rng.random() < lane_change_p:
            side = current.left if rng.random() < 0.5 else current.right
            if side < 0:
                side = current.left if current.left >= 0 else current.right
            if side >= 0:
                target = city.lanes[side].points[-len(points) :]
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
            lane = options[rng.choice(len(options), p=routes.turn_p(lane))]
        points = city.lanes[lane].points
    path = resample_by_spacing(np.concatenate(pieces), PATH_STEP_M)
    return path, stops


def _turn_weight(lane_in, connector) -> float:
    d_in = lane_in.points[-1] - lane_in.points[-2]
    d_out = connector.points[-1] - connector.points[-2]
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    straight = abs(cross) < 0.5 * np.linalg.norm(d_in) * np.linalg.norm(d_out)
    return 3.0 if straight else 1.0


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
    horizon_m = lambda v: v * config.num_sweeps * SWEEP_DT_S + 40.0  # noqa: E731

    routes = _Routes(city)

    # The ego: a route from a lane near the middle of the city.
    centre = city.nodes.mean(axis=0)
    road_lanes = routes.road_lanes
    dists = [np.linalg.norm(city.lanes[i].points.mean(axis=0) - centre) for i in road_lanes]
    near = [road_lanes[i] for i in np.argsort(dists)[:8]]
    ego_lane = near[rng.integers(len(near))]
    ego_v0 = rng.uniform(*config.ego_speed_m_per_s)
    start = int(rng.integers(0, max(1, len(city.lanes[ego_lane].points) // 2)))
    path, stops = _vehicle_path(routes, rng, ego_lane, start, horizon_m(ego_v0), 0.0)
    agents.add("EGO", rng, path=path, stops=stops, v=ego_v0 * rng.uniform(0.0, 1.0), v0=ego_v0, yields=True)

    lane_km = sum(len(lane.points) for lane in city.lanes if not lane.is_intersection) / 1000.0
    for _ in range(rng.poisson(config.moving_vehicles_per_lane_km * lane_km)):
        cls = _choice(rng, _MOVING)
        lane, start = routes.lane_point(rng)
        v0 = DESIRED_SPEED[cls] * rng.uniform(0.8, 1.15)
        path, stops = _vehicle_path(routes, rng, lane, start, horizon_m(v0) + 30, config.lane_change_probability)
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
        row = agents.add(
            cls, rng, path=path, stops=stops, holds=holds, v=v0 * rng.uniform(0.3, 1.0), v0=v0, yields=True
        )
        if cls == "TRUCK_CAB":
            gap = agents.size[row][0] / 2 + CLASS_SIZES["VEHICULAR_TRAILER"][0] / 2 + 0.3
            agents.s0[row] = gap + 1.0
            agents.add("VEHICULAR_TRAILER", rng, path=path, follow=(row, -gap, 0.0))

    spots = city.parking_spots
    occupied = rng.random(len(spots)) < config.parking_occupancy
    for x, y, yaw in spots[occupied]:
        cls = _choice(rng, _PARKED)
        if rng.random() < config.pull_out_share and cls == "REGULAR_VEHICLE":
            # Leaves its spot after a wait: a lateral blend from the curb into the lane.
            lane, start = _nearest_road_lane(city, np.array([x, y]), yaw)
            if lane >= 0:
                v0 = DESIRED_SPEED[cls] * rng.uniform(0.8, 1.1)
                path, stops = _vehicle_path(routes, rng, lane, start, horizon_m(v0), 0.0)
                s = np.arange(len(path)) * PATH_STEP_M
                path = _lateral(path, 2.9 * (1 - _smoothstep((s - 2) / 16)))
                hold = (0.0, HOLD_TIMED, rng.uniform(0, config.num_sweeps * SWEEP_DT_S), 0.0)
                agents.add(cls, rng, path=path, stops=stops, holds=[hold], v0=v0, yields=True)
                continue
        yaw = yaw + rng.normal(0, 0.03) + (np.pi if rng.random() < 0.05 else 0.0)
        agents.add(cls, rng, pose=(x + rng.normal(0, 0.15), y + rng.normal(0, 0.15), yaw))

    for _ in range(rng.poisson(config.cyclists_per_lane_km * lane_km)):
        cls = "BICYCLIST" if rng.random() < 0.85 else "WHEELED_RIDER"
        lane, start = routes.lane_point(rng)
        v0 = DESIRED_SPEED[cls] * rng.uniform(0.7, 1.3)
        path, stops = _vehicle_path(routes, rng, lane, start, horizon_m(v0), 0.0)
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
    for polygon in city.crosswalks:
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


def _paths(agents: _Agents) -> tuple:
    """Every agent's path in one array, as the traffic kernels take them: (flat (P, 2), start (N,),
    count (N,), heading (P,) direction of travel, speed_limit (P,) m/s); agent i's points are
    flat[start[i] : start[i] + count[i]], PATH_STEP_M apart (two dummy points for standing agents)."""
    paths = [p if p is not None else np.zeros((2, 2)) for p in agents.path]
    count = np.array([len(p) for p in paths], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    flat = np.concatenate(paths)
    tangent = np.gradient(flat, axis=0)
    # np.gradient's central differences straddle two paths at their ends: one-sided there instead.
    first, last = start, start + count - 1
    tangent[first] = flat[first + 1] - flat[first]
    tangent[last] = flat[last] - flat[last - 1]
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    return flat, start, count, heading, curve_speed_limits(flat, start, count, PATH_STEP_M)


def _simulate(agents: _Agents, city: City, config: SyntheticWorldConfig, rng, scene_id: str) -> Scene:
    """Move every agent over the log's sweeps; returns the assembled Scene."""
    n = len(agents.cls)
    T = config.num_sweeps
    size = np.array(agents.size)
    rows = np.nonzero([p is not None and f is None for p, f in zip(agents.path, agents.follow)])[0]
    follow = [(i, *agents.follow[i]) for i in range(n) if agents.follow[i] is not None]
    columns = list(zip(*follow)) or [()] * 4  # row, leader, s offset, lateral offset
    followers = tuple(np.array(c, dtype=d) for c, d in zip(columns, (np.int64, np.int64, float, float)))
    standing = np.array([p is None for p in agents.path])
    paths = _paths(agents)
    path_end = (paths[2] - 1) * PATH_STEP_M
    signals = (rng.uniform(0, 60, len(city.nodes)), rng.uniform(*config.signal_cycle_s, len(city.nodes)))
    waits = (flat_table(agents.stops, 3), flat_table(agents.holds, 4))
    pointers, waited = np.zeros((n, 2), dtype=np.int64), np.zeros(n)

    s = np.array(agents.s0, float)
    v = np.array(agents.v, float)
    v0 = np.array(agents.v0, float)
    yields = np.array(agents.yields)[rows]
    static_pose = np.array(agents.pose).reshape(n, 3)
    jitter = np.array(agents.jitter, float)
    drift = np.zeros((n, 2))
    history = (np.zeros((T, n, 2)), np.zeros((T, n)), np.zeros((T, n, 2)))
    for t in range(T):
        noise = rng.normal(0, 1, (n, 2))
        place_agents(t, s, v, followers, paths, standing, static_pose, jitter, noise, drift, history, SWEEP_DT_S)
        # IDM for the path followers: the nearest obstacle is a leader, a wait, a red signal or the
        # end of the route.
        gap, lead_v, ratio = obstacle_gaps(
            t, SWEEP_DT_S, rows, yields, s, v, v0, size, path_end, paths, history, signals, *waits, pointers, waited
        )
        idm_advance(rows, s, v, v0, path_end, gap, lead_v, ratio**4, SWEEP_DT_S)

    xy_hist, yaw_hist, vel_hist = history
    vel_hist[0] = vel_hist[1] if T > 1 else 0.0
    return _assemble(agents, city, config, rng, scene_id, xy_hist, yaw_hist, vel_hist, size)


# --------------------------------------------------------------------------------------------
# Sensor and assembly


def _assemble(agents, city, config, rng, scene_id, xy, yaw, vel, size) -> Scene:
    T = xy.shape[0]
    ego_xy, ego_yaw = xy[:, 0], yaw[:, 0]
    obj = slice(1, None)
    xy, yaw, vel, size = xy[:, obj], yaw[:, obj], vel[:, obj], size[obj]
    classes = np.array([CATEGORY_TO_ID[c] for c in agents.cls[1:]], dtype=np.int16)

    in_range = np.linalg.norm(xy - ego_xy[:, None], axis=-1) < config.annotation_range_m
    points = lidar_points(
        ego_xy, xy, yaw, size, in_range, city.buildings, config.lidar_points_constant, config.lidar_range_m
    )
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
