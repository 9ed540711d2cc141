"""A procedural city: a grid road network with multi-lane roads, signalised intersections with turn
lanes, crosswalks, curbside parking, sidewalks around building blocks, and its AV2-style vector map.

Right-hand traffic. The city is the static half of the synthetic world; `synthetic.py` populates and
animates it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

from v4c_env.scene import LANE_TYPES, MARK_TYPES, Polylines, SceneMap

LANE_WIDTH_M = 3.5
PARKING_WIDTH_M = 2.4
SIDEWALK_WIDTH_M = 3.5
CROSSWALK_WIDTH_M = 3.0
BUILDING_SETBACK_M = 3.0  # from the sidewalk's outer edge
SAMPLE_M = 1.0  # spacing of the lane points used by the simulation


@dataclass
class Lane:
    """One directed lane: a road lane between two intersections, or a connector inside one.

    points: (P, 2) float64 at about SAMPLE_M spacing, in driving order.
    """

    points: np.ndarray
    is_intersection: bool
    road: int = -1  # road index for road lanes, -1 for connectors
    index: int = 0  # 0 = innermost (next to the centre line)
    node_end: int = -1  # the intersection the lane enters (road lanes)
    axis: int = 0  # 0 = travels along x, 1 = along y (road lanes; the signal phase it obeys)
    successors: list[int] = field(default_factory=list)
    left: int = -1
    right: int = -1
    left_mark: str = "NONE"
    right_mark: str = "NONE"


@dataclass
class Road:
    node_a: int
    node_b: int
    axis: int
    lanes_per_direction: int
    parking: tuple[bool, bool]  # curbside parking on the right of a->b, right of b->a
    half_width: float  # centre line to the outer edge of the parking lane / traffic lanes


@dataclass
class City:
    nodes: np.ndarray  # (num_nodes, 2)
    node_radius: np.ndarray  # (num_nodes,) half size of the intersection box
    roads: list[Road]
    lanes: list[Lane]
    crosswalks: list[np.ndarray]  # (5, 2) closed polygons
    crosswalk_node: list[int]
    crosswalk_axis: list[int]  # axis of the road the crosswalk crosses
    sidewalk_loops: list[np.ndarray]  # (P, 2) closed loops around blocks
    buildings: np.ndarray  # (num_buildings, 4) xmin, ymin, xmax, ymax
    parking_spots: np.ndarray  # (num_spots, 3) x, y, heading
    drivable: list[np.ndarray]

    def scene_map(self) -> SceneMap:
        """The AV2-style vector map: lanes cut into segments of about 20 m, as AV2 maps are."""
        counts = np.array([len(lane.points) for lane in self.lanes], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        # The lengths stay numpy's (pairwise summation): they decide how many pieces a lane has.
        n_pieces = np.array([max(1, int(round(_length(lane.points) / 20.0))) for lane in self.lanes], dtype=np.int64)
        centres, lefts, rights = _lane_pieces(
            np.concatenate([lane.points for lane in self.lanes]), starts, counts, n_pieces, 10, LANE_WIDTH_M / 2
        )
        first_segment = np.concatenate([[0], np.cumsum(n_pieces)[:-1]])
        pieces_of = [list(range(a, a + k)) for a, k in zip(first_segment.tolist(), n_pieces.tolist())]
        succ_lists = [[p + 1] if p != pieces[-1] else [] for pieces in pieces_of for p in pieces]
        for li, lane in enumerate(self.lanes):
            succ_lists[pieces_of[li][-1]].extend(int(first_segment[s]) for s in lane.successors)
        n = len(succ_lists)
        width = max((len(s) for s in succ_lists), default=1)
        successors = np.full((n, max(width, 1)), -1, dtype=np.int32)
        for i, s in enumerate(succ_lists):
            successors[i, : len(s)] = s
        left = np.full(n, -1, dtype=np.int32)
        right = np.full(n, -1, dtype=np.int32)
        for li, lane in enumerate(self.lanes):
            for side, arr in ((lane.left, left), (lane.right, right)):
                if side >= 0 and len(pieces_of[side]) == len(pieces_of[li]):
                    arr[pieces_of[li]] = pieces_of[side]

        def of_lanes(values) -> np.ndarray:
            return np.repeat(np.array(values), n_pieces)

        return SceneMap(
            lanes=_polylines(centres, of_lanes([LANE_TYPES.index("VEHICLE")] * len(self.lanes))),
            lane_left_boundaries=_polylines(lefts, of_lanes([MARK_TYPES.index(la.left_mark) for la in self.lanes])),
            lane_right_boundaries=_polylines(rights, of_lanes([MARK_TYPES.index(la.right_mark) for la in self.lanes])),
            lane_is_intersection=of_lanes([la.is_intersection for la in self.lanes]).astype(bool),
            lane_successors=successors,
            lane_left_neighbor=left,
            lane_right_neighbor=right,
            crosswalks=Polylines.from_list(self.crosswalks),
            drivable_areas=Polylines.from_list(self.drivable),
            sidewalks=Polylines.from_list(self.sidewalk_loops),
        )


def _polylines(xy: np.ndarray, kinds: np.ndarray) -> Polylines:
    """Polylines of (K, P, 2) points, every one P points long."""
    points = np.zeros(xy.shape[:2] + (3,))
    points[..., :2] = xy
    return Polylines(points, np.ones(xy.shape[:2], dtype=bool), kinds.astype(np.int16))


def _length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


# The polyline kernels below are plain loops compiled by numba that round as the numpy calls they
# replace do (np.linalg.norm of 2-vectors, np.cumsum, np.linspace, np.arange, np.interp, np.gradient);
# tests/worlds/test_city.py holds them to those calls.


# Whole-array assignments are written as loops: numba's broadcasting checks would compile its error
# message formatting, seconds of a first run.


@numba.njit(cache=True)
def _interp_sorted(x, xp, fp, out, col):
    """out[:, col] = np.interp(x, xp, fp[:, col]) for increasing x (a merge instead of numpy's
    binary searches)."""
    j, last = 0, xp.size - 1
    for i in range(x.size):
        while j < last and xp[j + 1] <= x[i]:
            j += 1
        if x[i] < xp[0]:
            out[i, col] = fp[0, col]
        elif x[i] > xp[last]:
            out[i, col] = fp[last, col]
        elif j == last or xp[j] == x[i]:
            out[i, col] = fp[j, col]
        else:
            slope = (fp[j + 1, col] - fp[j, col]) / (xp[j + 1] - xp[j])
            out[i, col] = slope * (x[i] - xp[j]) + fp[j, col]


@numba.njit(cache=True)
def _arc_length(points):
    """(P,) distance along the polyline (P, 2) from its first point."""
    s = np.empty(points.shape[0])
    s[0] = 0.0
    for i in range(1, points.shape[0]):
        dx, dy = points[i, 0] - points[i - 1, 0], points[i, 1] - points[i - 1, 1]
        s[i] = s[i - 1] + math.sqrt(dx * dx + dy * dy)
    return s


@numba.njit(cache=True)
def _resample_at(points, s, target):
    """(K, 2) points at distances `target` along the polyline `points` (P, 2) of arc length s (P,)."""
    out = np.empty((target.size, 2))
    _interp_sorted(target, s, points, out, 0)
    _interp_sorted(target, s, points, out, 1)
    return out


@numba.njit(cache=True)
def _resample(points, num):
    """`num` points evenly spaced along the polyline (P, 2), its two ends included."""
    s = _arc_length(points)
    step = s[-1] / (num - 1)
    target = np.empty(num)
    for i in range(num):
        target[i] = i * step if step != 0 else i / (num - 1) * s[-1]
    target[-1] = s[-1]
    return _resample_at(points, s, target)


@numba.njit(cache=True)
def _resample_by_spacing(points, spacing):
    kept = np.empty(points.shape)  # without the points that repeat the one before
    m = 0
    for i in range(points.shape[0]):
        dx, dy = points[i, 0] - points[i - 1, 0], points[i, 1] - points[i - 1, 1]
        if i == 0 or math.sqrt(dx * dx + dy * dy) > 1e-9:
            kept[m, 0], kept[m, 1] = points[i, 0], points[i, 1]
            m += 1
    if m < 2:
        out = np.empty((2, 2))
        for c in range(2):
            out[0, c], out[1, c] = kept[0, c], kept[0, c]
        return out
    points = kept[:m]
    s = _arc_length(points)
    n = math.ceil(s[-1] / spacing)
    extra = s[-1] - (n - 1) * spacing > 1e-6
    target = np.empty(n + extra)
    for i in range(n):
        target[i] = i * spacing
    if extra:
        target[n] = s[-1]
    return _resample_at(points, s, target)


def resample_by_spacing(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the polyline (P, 2) every `spacing` metres (the last point kept; at least two
    points)."""
    return _resample_by_spacing(np.ascontiguousarray(points, dtype=np.float64), float(spacing))


@numba.njit(cache=True)
def _lane_pieces(flat, start, count, n_pieces, num, half_width):
    """Each lane (flat[start[i] : start[i] + count[i]], (P, 2)) cut into n_pieces[i] pieces of about
    equal point counts, each resampled to `num` points: centres, left and right boundaries `half_width`
    to either side, each (sum(n_pieces), num, 2)."""
    total = 0
    for lane in range(n_pieces.size):
        total += n_pieces[lane]
    centres = np.empty((total, num, 2))
    lefts = np.empty((total, num, 2))
    rights = np.empty((total, num, 2))
    k = 0
    for lane in range(start.size):
        points = flat[start[lane] : start[lane] + count[lane]]
        step = (count[lane] - 1) / n_pieces[lane]
        for p in range(n_pieces[lane]):
            a = _round_half_even(p * step)
            b = count[lane] - 1 if p + 1 == n_pieces[lane] else _round_half_even((p + 1) * step)
            piece = _resample(points[a : b + 1], num)
            for i in range(num):
                centres[k, i, 0], centres[k, i, 1] = piece[i, 0], piece[i, 1]
                lo, hi = max(i - 1, 0), min(i + 1, num - 1)
                # np.gradient: central differences inside, one-sided at the ends.
                tx = (piece[hi, 0] - piece[lo, 0]) / (2.0 if hi - lo == 2 else 1.0)
                ty = (piece[hi, 1] - piece[lo, 1]) / (2.0 if hi - lo == 2 else 1.0)
                norm = max(math.sqrt(tx * tx + ty * ty), 1e-9)
                nx, ny = -(ty / norm) * half_width, (tx / norm) * half_width
                lefts[k, i, 0], lefts[k, i, 1] = piece[i, 0] + nx, piece[i, 1] + ny
                rights[k, i, 0], rights[k, i, 1] = piece[i, 0] - nx, piece[i, 1] - ny
            k += 1
    return centres, lefts, rights


@numba.njit(cache=True)
def _round_half_even(x):
    """np.round of x >= 0, as an int."""
    r = math.floor(x)
    d = x - r
    if d > 0.5 or (d == 0.5 and r % 2 == 1):
        r += 1
    return int(r)


def _bezier(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(p1 - p0) + np.linalg.norm(p2 - p1)
    t = np.linspace(0, 1, max(3, int(length / SAMPLE_M) + 1))[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t**2 * p2


def _line(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    n = max(2, int(np.linalg.norm(b - a) / SAMPLE_M) + 1)
    return np.linspace(a, b, n)


def build_city(
    rng: np.random.Generator,
    grid: tuple[int, int],
    block_m: tuple[float, float],
    two_lane_share: float,
    parking_share: float,
    open_block_share: float = 0.0,
) -> City:
    """A grid city of `grid` intersections with block edges drawn uniformly in `block_m`; a share
    `open_block_share` of the blocks are open (parking lots, plazas) and hide nothing."""
    nx, ny = grid
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(*block_m, size=nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(*block_m, size=ny - 1))])
    nodes = np.array([[x, y] for x in xs for y in ys])
    roads = _roads(rng, nx, ny, two_lane_share, parking_share)
    node_radius = np.full(len(nodes), 4.0)
    for road in roads:
        for node in (road.node_a, road.node_b):
            node_radius[node] = max(node_radius[node], road.half_width + 1.5)
    lanes, into_node, out_of_node = _road_lanes(nodes, roads, node_radius)
    _connect(lanes, roads, into_node, out_of_node)
    crosswalks, cw_node, cw_axis, drivable = _crosswalks_and_drivable(nodes, roads, node_radius)
    loops, buildings = _blocks(rng, xs, ys, nodes, roads, open_block_share)
    return City(
        nodes=nodes,
        node_radius=node_radius,
        roads=roads,
        lanes=lanes,
        crosswalks=crosswalks,
        crosswalk_node=cw_node,
        crosswalk_axis=cw_axis,
        sidewalk_loops=loops,
        buildings=np.array(buildings).reshape(-1, 4),
        parking_spots=_parking_spots(nodes, roads, node_radius),
        drivable=drivable,
    )


def _roads(rng, nx: int, ny: int, two_lane_share: float, parking_share: float) -> list[Road]:
    """The street segments between neighbouring intersections (node i * ny + j); whole streets
    share their lane count, as arterials and side streets do."""
    street_lanes_x = [2 if rng.random() < two_lane_share else 1 for _ in range(ny)]
    street_lanes_y = [2 if rng.random() < two_lane_share else 1 for _ in range(nx)]
    roads: list[Road] = []
    for j in range(ny):
        for i in range(nx - 1):
            roads.append(_road(rng, i * ny + j, (i + 1) * ny + j, 0, street_lanes_x[j], parking_share))
    for i in range(nx):
        for j in range(ny - 1):
            roads.append(_road(rng, i * ny + j, i * ny + j + 1, 1, street_lanes_y[i], parking_share))
    return roads


def _road_lanes(nodes: np.ndarray, roads: list[Road], node_radius: np.ndarray):
    """The lanes along every road, both directions, and per node the lanes (index, direction)
    that enter and leave it."""
    lanes: list[Lane] = []
    into_node: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in range(len(nodes))}
    out_of_node: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in range(len(nodes))}
    for r, road in enumerate(roads):
        for start, end in ((road.node_a, road.node_b), (road.node_b, road.node_a)):
            a, b = nodes[start], nodes[end]
            d = (b - a) / np.linalg.norm(b - a)
            left = np.array([-d[1], d[0]])
            ids = []
            for k in range(road.lanes_per_direction):
                offset = -left * (k + 0.5) * LANE_WIDTH_M
                p0 = a + d * node_radius[start] + offset
                p1 = b - d * node_radius[end] + offset
                outer = k == road.lanes_per_direction - 1
                left_mark = "DOUBLE_SOLID_YELLOW" if k == 0 else "DASHED_WHITE"
                right_mark = "SOLID_WHITE" if outer else "DASHED_WHITE"
                lanes.append(
                    Lane(_line(p0, p1), False, r, k, end, road.axis, left_mark=left_mark, right_mark=right_mark)
                )
                ids.append(len(lanes) - 1)
                into_node[end].append((len(lanes) - 1, d))
                out_of_node[start].append((len(lanes) - 1, d))
            for k in range(len(ids) - 1):
                lanes[ids[k]].right = ids[k + 1]
                lanes[ids[k + 1]].left = ids[k]
    return lanes, into_node, out_of_node


def _connect(lanes: list[Lane], roads: list[Road], into_node: dict, out_of_node: dict) -> None:
    """Append the connectors through every intersection: straight lane k -> lane k, right turns from
    the outer lane, left from the inner; a lane that would dead-end (at a city corner) may turn
    from any lane into the matching one."""
    for node in into_node:
        for lane_in, d_in in into_node[node]:
            src = lanes[lane_in]
            ruled, fallback = [], []
            for lane_out, d_out in out_of_node[node]:
                dst = lanes[lane_out]
                if dst.road == src.road:
                    continue  # no U-turns
                n_in, n_out = roads[src.road].lanes_per_direction, roads[dst.road].lanes_per_direction
                cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
                straight = abs(cross) < 0.5
                if dst.index == min(src.index, n_out - 1):
                    fallback.append((lane_out, d_out, straight))
                if _turn_allowed(src.index, dst.index, n_in, n_out, cross, straight):
                    ruled.append((lane_out, d_out, straight))
            for lane_out, d_out, straight in ruled or fallback:
                p0, p2 = src.points[-1], lanes[lane_out].points[0]
                if straight:
                    points = _line(p0, p2)
                else:
                    # Corner of the turn: where the incoming and outgoing lane lines meet.
                    t = np.linalg.solve(np.stack([d_in, -d_out], axis=1), p2 - p0)[0]
                    points = _bezier(p0, p0 + d_in * t, p2)
                lanes.append(Lane(points, True, successors=[lane_out]))
                src.successors.append(len(lanes) - 1)


def _turn_allowed(index_in: int, index_out: int, n_in: int, n_out: int, cross: float, straight: bool) -> bool:
    """May lane `index_in` (of n_in) continue into lane `index_out` (of n_out)? Straight on into the
    same lane (or the last one), right (cross < 0) from and into the outer lanes, left from and
    into the inner ones."""
    if straight:
        return index_out == min(index_in, n_out - 1)
    if cross < 0:
        return index_in == n_in - 1 and index_out == n_out - 1
    return index_in == 0 and index_out == 0


def _crosswalks_and_drivable(nodes: np.ndarray, roads: list[Road], node_radius: np.ndarray):
    """Crosswalk polygons at both ends of every road (with their node and axis) and the drivable
    areas: one rectangle per road and one square per intersection."""
    crosswalks, cw_node, cw_axis, drivable = [], [], [], []
    for road in roads:
        a, b = nodes[road.node_a], nodes[road.node_b]
        d = (b - a) / np.linalg.norm(b - a)
        left = np.array([-d[1], d[0]])
        hw = road.half_width
        for node, sign in ((road.node_a, 1.0), (road.node_b, -1.0)):
            c = nodes[node] + sign * d * (node_radius[node] - CROSSWALK_WIDTH_M - 0.5)
            e = c + sign * d * CROSSWALK_WIDTH_M
            crosswalks.append(np.array([c + left * hw, e + left * hw, e - left * hw, c - left * hw, c + left * hw]))
            cw_node.append(node)
            cw_axis.append(road.axis)
        p0, p1 = a + d * node_radius[road.node_a], b - d * node_radius[road.node_b]
        drivable.append(np.array([p0 + left * hw, p1 + left * hw, p1 - left * hw, p0 - left * hw, p0 + left * hw]))
    for node, centre in enumerate(nodes):
        r = node_radius[node]
        drivable.append(centre + r * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]]))
    return crosswalks, cw_node, cw_axis, drivable


def _blocks(rng, xs, ys, nodes, roads: list[Road], open_block_share: float):
    """Blocks between streets: a sidewalk loop each and, unless open, a building inside."""
    half_x = {y: max(rd.half_width for rd in roads if rd.axis == 0 and nodes[rd.node_a][1] == y) for y in ys}
    half_y = {x: max(rd.half_width for rd in roads if rd.axis == 1 and nodes[rd.node_a][0] == x) for x in xs}
    loops, buildings = [], []
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            x0 = xs[i] + half_y[xs[i]] + SIDEWALK_WIDTH_M / 2
            x1 = xs[i + 1] - half_y[xs[i + 1]] - SIDEWALK_WIDTH_M / 2
            y0 = ys[j] + half_x[ys[j]] + SIDEWALK_WIDTH_M / 2
            y1 = ys[j + 1] - half_x[ys[j + 1]] - SIDEWALK_WIDTH_M / 2
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])
            loops.append(resample_by_spacing(corners, SAMPLE_M))
            if rng.random() >= open_block_share:
                inset = SIDEWALK_WIDTH_M / 2 + BUILDING_SETBACK_M
                buildings.append([x0 + inset, y0 + inset, x1 - inset, y1 - inset])
    return loops, buildings


def _parking_spots(nodes: np.ndarray, roads: list[Road], node_radius: np.ndarray) -> np.ndarray:
    """(S, 3) x, y, heading of the kerbside parking spots, 6 m apart, clear of intersections."""
    spots = []
    for road in roads:
        a, b = nodes[road.node_a], nodes[road.node_b]
        for (start, end), has in zip(((a, b), (b, a)), road.parking):
            if not has:
                continue
            d = (end - start) / np.linalg.norm(end - start)
            left = np.array([-d[1], d[0]])
            lateral = road.half_width - PARKING_WIDTH_M / 2
            length = np.linalg.norm(end - start)
            margin = 6.0 + max(node_radius[road.node_a], node_radius[road.node_b])
            for s in np.arange(margin, length - margin, 6.0):
                p = start + d * s - left * lateral
                spots.append([p[0], p[1], np.arctan2(d[1], d[0])])
    return np.array(spots).reshape(-1, 3)


def _road(rng, a: int, b: int, axis: int, lanes: int, parking_share: float) -> Road:
    parking = (bool(rng.random() < parking_share), bool(rng.random() < parking_share))
    half_width = lanes * LANE_WIDTH_M + (PARKING_WIDTH_M if any(parking) else 0.0)
    return Road(a, b, axis, lanes, parking, half_width)
