"""Scene layouts of the CoFF paper's scenarios: a multi-lane road, a 4-way junction, a parking lot.

Each builder places the receiver first, then the senders where connected vehicles would be (ahead
in the same lane, in a neighbouring lane or aisle, oncoming, crossing), then fills the lanes with
traffic around them, and adds parked cars and static occluders.  World frame: z = 0 is the ground.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coff.sim.actors import StaticBuilder, Vehicle, make_vehicle, sample_kind, sample_length
from coff.sim.terrain import Road
from coff.sim.world import Strip

SCENARIOS = ("multilane", "intersection", "parking")
LANE_WIDTH = 3.5
BUMPER_GAP = 1.5  # metres between queued cars
KMH = 1 / 3.6


@dataclass
class Lane:
    """A straight lane: a start point, a heading, the span of arc length used, a speed and a stop."""

    x0: float
    y0: float
    heading: float
    s_min: float
    s_max: float
    speed: float  # m/s, shared by the lane's cars so they keep their gaps
    stop_s: float | None = None  # a red light: cars queue with the leader's front at stop_s

    def point(self, s: float) -> tuple[float, float]:
        return self.x0 + s * np.cos(self.heading), self.y0 + s * np.sin(self.heading)

    def arc_of(self, x: float, y: float) -> float:
        return (x - self.x0) * np.cos(self.heading) + (y - self.y0) * np.sin(self.heading)


@dataclass
class Scene:
    """A layout: vehicles (the first ``n_agents`` are the agents, receiver first), the roads, the
    static occluders and the strips where clutter may stand (:mod:`coff.sim.world` dresses it)."""

    kind: str
    static: StaticBuilder
    vehicles: list[Vehicle]
    n_agents: int
    relations: list[str] = field(default_factory=list)  # how each sender relates to the receiver
    roads: list[Road] = field(default_factory=list)
    strips: list[Strip] = field(default_factory=list)

    @property
    def agents(self) -> list[Vehicle]:
        return self.vehicles[:self.n_agents]

    @property
    def parked(self) -> list[Vehicle]:
        """Vehicles that never move (they join the static mesh)."""
        return [v for v in self.vehicles[self.n_agents:] if v.speed == 0]

    @property
    def traffic(self) -> list[Vehicle]:
        """The agents and every vehicle that moves."""
        return self.agents + [v for v in self.vehicles[self.n_agents:] if v.speed != 0]


@dataclass
class LayoutParams:
    """What every layout needs to know about the agents it must place."""

    n_senders: int = 2
    sender_distance: tuple[float, float] = (10.0, 60.0)
    agent_max_height: float = 1.6  # agents' roofs stay under their LiDAR
    traffic_density: float = 1.0  # > 1 packs lanes more tightly


class _Ids:
    """Vehicle ids: agents get the smallest ones so the receiver has the smallest cav_id.

    All ids have three digits, so OpenCOOD's string order of the cav folders is their numeric order.
    """

    def __init__(self, rng: np.random.Generator, n_agents: int):
        self.base = int(rng.integers(100, 900))
        self.next_agent = self.base
        self.next_other = self.base + n_agents + 10

    def agent(self) -> int:
        self.next_agent += 1
        return self.next_agent - 1

    def other(self) -> int:
        self.next_other += 1
        return self.next_other - 1


def _lane_vehicle(rng, vid: int, lane: Lane, s: float, kind: str, length: float | None = None,
                  max_height: float | None = None) -> Vehicle:
    x, y = lane.point(s)
    return make_vehicle(rng, vid, kind, x, y, lane.heading, lane.speed, max_height=max_height, length=length)


def fill_lane(rng: np.random.Generator, lane: Lane, fixed: list[Vehicle], ids: _Ids, gap: tuple[float, float],
              p_van: float = 0.12, p_truck: float = 0.08) -> list[Vehicle]:
    """Traffic in ``lane`` around the already placed ``fixed`` vehicles; applies the lane's stop."""
    taken = sorted(((lane.arc_of(v.x, v.y) - v.size[0] / 2, lane.arc_of(v.x, v.y) + v.size[0] / 2)
                    for v in fixed), reverse=True)
    placed: list[Vehicle] = []
    cursor = lane.s_max  # the rear end of the car in front (arc length)
    while True:
        kind = sample_kind(rng, p_van, p_truck)
        length = sample_length(rng, kind)
        front = cursor - rng.uniform(*gap)
        rear = front - length
        if rear < lane.s_min:
            break
        clash = [r for r, f in taken if r - BUMPER_GAP < front and f + BUMPER_GAP > rear]
        if clash:
            cursor = min(clash) - BUMPER_GAP
            continue
        placed.append(_lane_vehicle(rng, ids.other(), lane, front - length / 2, kind, length=length))
        cursor = rear
    everyone = sorted(fixed + placed, key=lambda v: -lane.arc_of(v.x, v.y))
    if lane.stop_s is not None:
        stop_front = lane.stop_s
        for v in everyone:  # leader first: each queues behind the one in front
            s, length = lane.arc_of(v.x, v.y), v.size[0]
            v.max_travel = max(0.0, stop_front - length / 2 - s)
            stop_front = min(stop_front, s + v.max_travel - length / 2) - BUMPER_GAP
    return placed


def _arc_at_distance(lane: Lane, x: float, y: float, d: float, margin: float) -> list[float]:
    """Arc lengths on ``lane`` at Euclidean distance ``d`` from (x, y), inside the lane's span."""
    wx, wy = lane.x0 - x, lane.y0 - y
    ux, uy = np.cos(lane.heading), np.sin(lane.heading)
    b = ux * wx + uy * wy
    disc = b * b - (wx * wx + wy * wy) + d * d
    if disc < 0:
        return []
    hi = lane.s_max if lane.stop_s is None else min(lane.s_max, lane.stop_s)
    return [s for s in (-b - np.sqrt(disc), -b + np.sqrt(disc)) if lane.s_min + margin <= s <= hi - margin]


def place_agents(rng: np.random.Generator, params: LayoutParams, ids: _Ids, receiver_lane: Lane,
                 receiver_s: float, relations: dict[str, list[Lane]],
                 first: str | None = None) -> tuple[list[Vehicle], dict[int, Lane], list[str]]:
    """Receiver at ``receiver_s`` on its lane, then senders on related lanes at the wanted distance.

    Senders cycle through the relations (``first`` leads, the rest in random order), so two
    senders are rarely placed the same way.
    """
    receiver = _lane_vehicle(rng, ids.agent(), receiver_lane, receiver_s, "car", max_height=params.agent_max_height)
    agents, lane_of, chosen = [receiver], {receiver.vid: receiver_lane}, []
    heading = np.array([np.cos(receiver.yaw), np.sin(receiver.yaw)])
    names = [n for n in relations if relations[n]]
    order = [str(n) for n in rng.permutation(names) if n != first]
    order = ([first] if first in names else []) + order
    for k in range(params.n_senders):
        for attempt in range(60):
            name = order[(k + attempt // 10) % len(order)]  # 10 draws per relation, then the next
            lane = relations[name][int(rng.integers(len(relations[name])))]
            d = rng.uniform(*params.sender_distance)
            options = _arc_at_distance(lane, receiver.x, receiver.y, d, margin=3.0)
            ahead = [s for s in options if np.dot(np.array(lane.point(s)) - (receiver.x, receiver.y), heading) > 0]
            # Senders are mostly ahead, where they see what the receiver cannot.
            options = ahead if ahead and rng.random() < 0.85 else options
            if not options:
                continue
            s = options[int(rng.integers(len(options)))]
            px, py = lane.point(s)
            if min(np.hypot(px - a.x, py - a.y) for a in agents) < 8.0:
                continue
            sender = _lane_vehicle(rng, ids.agent(), lane, s, "car", max_height=params.agent_max_height)
            agents.append(sender)
            lane_of[sender.vid] = lane
            chosen.append(name)
            break
        else:
            raise ValueError(f"could not place sender {k + 1} at {params.sender_distance} m from the receiver")
    return agents, lane_of, chosen


def _populate(rng, lanes: list[Lane], agents: list[Vehicle], lane_of: dict[int, Lane], ids: _Ids,
              gap: tuple[float, float], p_van: float = 0.12, p_truck: float = 0.08) -> list[Vehicle]:
    traffic = []
    for lane in lanes:
        fixed = [a for a in agents if lane_of[a.vid] is lane]
        traffic += fill_lane(rng, lane, fixed, ids, gap, p_van, p_truck)
    return traffic


def _scaled_gap(gap: tuple[float, float], density: float) -> tuple[float, float]:
    return gap[0] / density, gap[1] / density


def _parked_row(rng, ids: _Ids, xs: np.ndarray, y: float, yaw_choices: tuple[float, ...], occupancy: float,
                max_length: float, p_van: float = 0.1, jitter: float = 0.2) -> list[Vehicle]:
    """Parked cars at slot centres ``xs`` along the line y = ``y``."""
    cars = []
    for x in xs:
        if rng.random() > occupancy:
            continue
        kind = "van" if rng.random() < p_van else "car"
        length = min(sample_length(rng, kind), max_length)
        yaw = yaw_choices[int(rng.integers(len(yaw_choices)))] + rng.normal(0, np.radians(2.0))
        cars.append(make_vehicle(rng, ids.other(), kind, x + rng.normal(0, jitter * 0.5),
                                 y + rng.normal(0, jitter * 0.5), yaw, parked=True, length=length))
    return cars


def _building_row(rng, static: StaticBuilder, along_x: bool, start: float, stop: float, near: float,
                  depth: tuple[float, float] = (10, 20), height: tuple[float, float] = (6, 25),
                  gap: tuple[float, float] = (3, 12), sign: float = 1.0) -> None:
    """Blocks along a road edge over arc [start, stop] (mirrored when ``sign`` < 0), front at ``near``."""
    s = start
    side = np.sign(near) if near != 0 else 1.0
    while s < stop:
        end = min(s + rng.uniform(12.0, 40.0), stop)
        far = near + side * rng.uniform(*depth)
        a, b = sorted((sign * s, sign * end))
        if along_x:
            static.building(a, min(near, far), b, max(near, far), rng.uniform(*height))
        else:
            static.building(min(near, far), a, max(near, far), b, rng.uniform(*height))
        s = end + rng.uniform(*gap)


def build_multilane(rng: np.random.Generator, params: LayoutParams) -> Scene:
    """A straight road along x, 3-4 lanes each way, kerbside parking, trees and poles, buildings."""
    n = int(rng.integers(3, 5))
    half_len = 160.0
    road = n * LANE_WIDTH
    speeds = np.sort(rng.uniform(20, 60, size=(2, n)) * KMH, axis=1)[:, ::-1]  # inner lanes fastest
    forward = [Lane(-half_len, -(i + 0.5) * LANE_WIDTH, 0.0, 0.0, 2 * half_len, speeds[0, i]) for i in range(n)]
    backward = [Lane(half_len, (i + 0.5) * LANE_WIDTH, np.pi, 0.0, 2 * half_len, speeds[1, i]) for i in range(n)]
    ids = _Ids(rng, params.n_senders + 1)
    lane = forward[int(rng.integers(n))]
    relations = {"ahead": [lane], "adjacent": [f for f in forward if f is not lane], "oncoming": backward}
    agents, lane_of, chosen = place_agents(rng, params, ids, lane, half_len + rng.uniform(-5, 5), relations)
    vehicles = agents + _populate(rng, forward + backward, agents, lane_of, ids, _scaled_gap((6.0, 30.0),
                                                                                           params.traffic_density))
    static = StaticBuilder()
    kerb = road + 1.2  # parking strip centre
    slots = np.arange(-half_len, half_len, rng.uniform(6.2, 7.0))
    for side in (-1, 1):
        vehicles += _parked_row(rng, ids, slots + rng.uniform(0, 3), side * kerb, (0.0 if side < 0 else np.pi,),
                                rng.uniform(0.5, 0.8), max_length=5.2, jitter=0.15)
        walk = side * (road + 3.4)
        x = -half_len + rng.uniform(0, 10)
        while x < half_len:
            if rng.random() < 0.65:
                static.tree(rng, x, walk + rng.normal(0, 0.2))
            else:
                static.pole(x, walk, rng.uniform(5.0, 8.0))
            x += rng.uniform(9.0, 22.0)
        _building_row(rng, static, True, -half_len, half_len, side * (road + 5.5))
    median = rng.random() < 0.5
    if median:
        static.wall(-half_len, 0.0, half_len, 0.0, rng.uniform(0.8, 1.1), thickness=0.5)  # median barrier
    lanes = tuple(sign * k * LANE_WIDTH for k in range(1, n) for sign in (-1, 1))
    roads = [Road((0.0, 0.0), "x", 2 * half_len, road + 2.3, lane_marks=lanes,
                  solid_marks=(-road, road) if median else (-road, 0.0, road))]
    strips = [Strip((-half_len, side * (road + 3.9)), (half_len, side * (road + 3.9)), 2.6) for side in (-1, 1)]
    return Scene("multilane", static, vehicles, len(agents), chosen, roads, strips)


def build_intersection(rng: np.random.Generator, params: LayoutParams) -> Scene:
    """A 4-way junction of two roads; road A (along x) waits at red, road B (along y) crosses.

    Buildings fill the four corners, so cross traffic is hidden from the receiver approaching on A.
    """
    n = int(rng.integers(2, 4))
    road = n * LANE_WIDTH
    stop = road + 2.0  # stop line offset from the junction centre
    half_len = 150.0
    span = half_len - stop
    v_a, v_b = rng.uniform(25, 45) * KMH, rng.uniform(30, 55) * KMH
    lanes_a_in = [Lane(-half_len, -(i + 0.5) * LANE_WIDTH, 0.0, 0.0, span, v_a, stop_s=span) for i in range(n)]
    lanes_a_in += [Lane(half_len, (i + 0.5) * LANE_WIDTH, np.pi, 0.0, span, v_a, stop_s=span) for i in range(n)]
    lanes_a_out = [Lane(stop, -(i + 0.5) * LANE_WIDTH, 0.0, 0.0, span, v_b) for i in range(n)]
    lanes_a_out += [Lane(-stop, (i + 0.5) * LANE_WIDTH, np.pi, 0.0, span, v_b) for i in range(n)]
    lanes_b = [Lane((i + 0.5) * LANE_WIDTH, -half_len, np.pi / 2, 0.0, 2 * half_len, v_b * rng.uniform(0.9, 1.1))
               for i in range(n)]
    lanes_b += [Lane(-(i + 0.5) * LANE_WIDTH, half_len, -np.pi / 2, 0.0, 2 * half_len, v_b * rng.uniform(0.9, 1.1))
                for i in range(n)]
    ids = _Ids(rng, params.n_senders + 1)
    lane = lanes_a_in[int(rng.integers(n))]
    receiver_s = span + rng.uniform(-40.0, -14.0)
    relations = {"crossing": lanes_b, "oncoming": lanes_a_in[n:], "ahead": [lane] + lanes_a_out[:n]}
    agents, lane_of, chosen = place_agents(rng, params, ids, lane, receiver_s, relations, first="crossing")
    gap = _scaled_gap((5.0, 25.0), params.traffic_density)
    vehicles = agents + _populate(rng, lanes_a_in + lanes_a_out + lanes_b, agents, lane_of, ids, gap)
    static = StaticBuilder()
    walk = road + 4.5  # kerb parking strip (2.3 m) then a walkway
    for sx in (-1, 1):
        for sy in (-1, 1):
            # The corner block first, then more blocks down both roads.
            a, b = rng.uniform(15, 35), rng.uniform(15, 35)
            static.building(sx * walk, sy * walk, sx * (walk + a), sy * (walk + b), rng.uniform(8, 30))
            # More blocks down road A (this corner's side of it) and down road B.
            _building_row(rng, static, True, walk + a + rng.uniform(3, 10), half_len, sy * walk, sign=sx)
            _building_row(rng, static, False, walk + b + rng.uniform(3, 10), half_len, sx * walk, sign=sy)
            static.pole(sx * (road + 3.0), sy * (road + 3.0), rng.uniform(4.5, 6.0), radius=0.15)
    # Kerbside parking away from the junction, on both roads.
    slots = np.arange(walk + 10, half_len, 6.5)
    for side in (-1, 1):
        for sign in (-1, 1):
            vehicles += _parked_row(rng, ids, sign * slots, side * (road + 1.2),
                                    (0.0 if side < 0 else np.pi,), 0.35, max_length=5.2, jitter=0.15)
            parked_b = _parked_row(rng, ids, sign * slots, 0.0, (0.0,), 0.35, max_length=5.2, jitter=0.15)
            for car in parked_b:  # the same rows turned onto road B's kerbs
                car.x, car.y = side * (road + 1.2), car.x
                car.yaw = np.pi / 2 if side > 0 else -np.pi / 2
            vehicles += parked_b
    lanes = tuple(sign * k * LANE_WIDTH for k in range(1, n) for sign in (-1, 1))
    roads = [Road((0.0, 0.0), axis, 2 * half_len, road + 2.3, lane_marks=lanes, solid_marks=(-road, 0.0, road))
             for axis in ("x", "y")]
    strips = []
    for sign in (-1, 1):
        for side in (-1, 1):
            a, b, c = sign * (walk + 1.0), sign * half_len, side * (road + 3.4)
            strips += [Strip((a, c), (b, c), 1.8), Strip((c, a), (c, b), 1.8)]
    return Scene("intersection", static, vehicles, len(agents), chosen, roads, strips)


def build_parking(rng: np.random.Generator, params: LayoutParams) -> Scene:
    """A lot with aisles along x, dense double rows of perpendicular parked cars, trees between rows."""
    aisle, depth, strip, slot = 7.0, 5.2, 2.0, 2.7
    pitch = aisle + 2 * depth + strip
    n_aisles = 5
    aisle_y = (np.arange(n_aisles) - n_aisles // 2) * pitch
    row_x = np.arange(-55.0, 55.0 + 1e-6, slot)
    ids = _Ids(rng, params.n_senders + 1)
    speed = rng.uniform(10, 20, size=(n_aisles, 2)) * KMH
    east = [Lane(-75.0, y - 1.75, 0.0, 0.0, 150.0, speed[k, 0]) for k, y in enumerate(aisle_y)]
    west = [Lane(75.0, y + 1.75, np.pi, 0.0, 150.0, speed[k, 1]) for k, y in enumerate(aisle_y)]
    middle = n_aisles // 2
    lane = east[middle]
    relations = {"ahead": [lane], "oncoming": [west[middle]],
                 "neighbour": [east[middle - 1], west[middle - 1], east[middle + 1], west[middle + 1]]}
    agents, lane_of, chosen = place_agents(rng, params, ids, lane, 75.0 + rng.uniform(-45, -25), relations,
                                           first="neighbour")
    gap = _scaled_gap((15.0, 60.0), params.traffic_density)
    vehicles = agents + _populate(rng, east + west, agents, lane_of, ids, gap, p_van=0.1, p_truck=0.0)
    static = StaticBuilder()
    occupancy = rng.uniform(0.85, 0.95)
    edges = list(aisle_y - aisle / 2 - depth / 2) + [aisle_y[-1] + aisle / 2 + depth / 2]
    for k, y in enumerate(edges):
        # Row centres: one row below every aisle, one above the last; noses point in or out.
        above_aisle = k == len(edges) - 1
        cars = _parked_row(rng, ids, row_x, y, (np.pi / 2, -np.pi / 2), occupancy, max_length=depth - 0.3)
        vehicles += cars
        if not above_aisle and k > 0:
            # The row facing the aisle below, across the planting strip with its trees.
            y_other = y - depth / 2 - strip - depth / 2
            vehicles += _parked_row(rng, ids, row_x, y_other, (np.pi / 2, -np.pi / 2), occupancy,
                                    max_length=depth - 0.3)
            tree_y = y - depth / 2 - strip / 2
            x = -55.0 + rng.uniform(0, 6)
            while x < 55.0:
                static.tree(rng, x, tree_y, scale=rng.uniform(0.8, 1.1))
                x += rng.uniform(8.0, 14.0)
    outer = aisle_y[-1] + aisle / 2 + depth + 2.0
    for side in (-1, 1):
        # Walls along the long sides; the buildings at the ends stand far enough out that cars
        # leaving the aisles do not drive into them within a few seconds.
        static.wall(-100.0, side * outer, 100.0, side * outer, rng.uniform(1.5, 2.5))
        static.building(side * 100.0, -outer, side * (100.0 + rng.uniform(15, 30)), outer, rng.uniform(6, 15))
        for x in np.arange(-50.0, 51.0, 25.0):
            static.pole(x, side * (outer - 0.6), 7.0)
    roads = [Road((0.0, 0.0), "x", 200.0, outer - 0.4)]
    strips = [Strip((-55.0, y - depth / 2 - strip / 2), (55.0, y - depth / 2 - strip / 2), 1.6, "planting")
              for k, y in enumerate(edges) if 0 < k < len(edges) - 1]
    strips += [Strip((-95.0, side * (outer - 1.2)), (95.0, side * (outer - 1.2)), 1.0, "edge") for side in (-1, 1)]
    return Scene("parking", static, vehicles, len(agents), chosen, roads, strips)


BUILDERS = {"multilane": build_multilane, "intersection": build_intersection, "parking": build_parking}


def build_scene(kind: str, rng: np.random.Generator, params: LayoutParams) -> Scene:
    """Build one scenario layout by name."""
    if kind not in BUILDERS:
        raise ValueError(f"unknown scenario {kind!r}; choose one of {SCENARIOS}")
    return BUILDERS[kind](rng, params)
