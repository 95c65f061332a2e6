"""Procedural road networks in a local road frame: straight multi-lane roads, curves, merges, 4-way
intersections.

Every builder returns a `RoadMap`: the map polygons by layer (lanes tile their roadblock exactly: adjacent
lanes share their boundary vertices, the roadblock ring is made of the outer lanes' edges), the lane
centre paths that agents drive on, the ego's route (the centerline, dense) and where the ego starts on
it, the speed limit along it, and the traffic lights (lane-connector polygons) with their stop lines.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.scenes.synthetic.roads import build_road
    >>> road = build_road("straight", np.random.default_rng(0))
    >>> road.route.length_m > road.ego_s_m + 100
    True
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.synthetic.geometry import Path, concat_paths, integrate_curvature, smoothstep
from explorevla_rl.schema import Command, MapLayer

ROAD_TYPES = ("straight", "curve", "intersection", "merge")
_SAGITTA_M = 0.01  # polygon chords deviate from the true curve by at most this much
_TAPER_STEP_M = 5.0  # vertex spacing where a lane's width varies (the merge taper)
_DENSE_STEP_M = 0.5  # spacing of lane centre paths and the route centerline
LOOKAHEAD_M = 170.0  # road length ahead of the ego in a logged scene (closed loop asks for more)
_BEHIND_M = 60.0  # road length behind the ego
_ARM_M = 140.0  # length of the intersection arms the ego does not start on, with the default lookahead


@dataclass
class MapPolygon:
    """One map polygon (open ring, road frame).

    Example:
        >>> MapPolygon("lane_0", MapLayer.LANE, np.zeros((4, 2))).on_route
        False
    """

    token: str
    layer: MapLayer
    ring: np.ndarray  # [V, 2]
    on_route: bool = False


@dataclass
class AgentLane:
    """A path agents can drive or walk along, with its kind (``"lane"``, ``"oncoming"``, ``"sidewalk"``,
    ``"crossing"``), the side of the ego it is on and an optional stop line (arc length) and light.

    Example:
        >>> lane = AgentLane(Path.from_xy(np.array([[0.0, 0.0], [10.0, 0.0]])), "lane")
        >>> lane.kind, lane.stop_s_m
        ('lane', None)
    """

    path: Path
    kind: str
    lane_index: int = 0
    stop_s_m: float | None = None
    light: int | None = None  # index into RoadMap.lights


@dataclass
class RoadMap:
    """Map, route and lights of one scene in the road frame.

    Shapes:
        route: dense `Path` (0.5 m); speed_limit_mps [n] on route.s

    Example:
        >>> road = build_road("intersection", np.random.default_rng(0))
        >>> road.road_type, len(road.lights) == sum(p.layer == MapLayer.LANE_CONNECTOR for p in road.polygons)
        ('intersection', True)
    """

    road_type: str
    polygons: list[MapPolygon]
    route: Path
    ego_s_m: float
    speed_limit_mps: np.ndarray
    lane_width_m: float
    agent_lanes: list[AgentLane] = field(default_factory=list)
    #: (polygon index, phase group) of each traffic light
    lights: list[tuple[int, int]] = field(default_factory=list)
    #: stop line of the ego on the route: (arc length of the stop line, phase group) or None
    ego_stop: tuple[float, int] | None = None
    command: Command = Command.STRAIGHT
    #: index into agent_lanes of the ego's own lane (intersections: its movement)
    ego_lane_index: int = 0
    #: road-type details: merge {"on_ramp", "s_m0", "s_m1", "ramp_lane"}, intersection {"turn", "hx", "hy",
    #: "conn_end_s" (arc length where the ego's lane connector ends)}
    info: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
def _grid(ref: Path, s_a: float, s_b: float) -> np.ndarray:
    """Vertex arc lengths of a roadblock piece: ends only where straight; where curved, spaced so that no
    chord is more than 1 cm off the curve."""
    mask = (ref.s >= s_a) & (ref.s <= s_b)
    kappa = np.abs(ref.curvature()[mask]) if mask.any() else np.zeros(1)
    if kappa.size == 0 or kappa.max() < 1e-6:
        return np.array([s_a, s_b])
    step = float(np.clip(np.sqrt(8.0 * _SAGITTA_M / kappa.max()), 1.0, 10.0))
    n = max(2, int(np.ceil((s_b - s_a) / step)) + 1)
    return np.linspace(s_a, s_b, n)


def _boundary(ref: Path, s: np.ndarray, offset_m: np.ndarray | float) -> np.ndarray:
    xy, h = ref.interp(s)
    off = np.broadcast_to(np.asarray(offset_m, dtype=np.float64), s.shape)
    return xy + off[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)


def _ring(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Open ring from a left and a right boundary (both in driving direction); duplicate points dropped."""
    pts = np.concatenate([left, right[::-1]])
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(*(np.diff(pts, axis=0).T)) > 1e-6
    pts = pts[keep]
    if np.hypot(*(pts[0] - pts[-1])) <= 1e-6:
        pts = pts[:-1]
    return pts


class _Builder:
    """Collects polygons with unique tokens."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.polygons: list[MapPolygon] = []
        self._tag = int(rng.integers(1 << 30))

    def add(self, kind: str, layer: MapLayer, ring: np.ndarray, on_route: bool = False) -> int:
        token = f"{kind}_{self._tag:08x}_{len(self.polygons):03d}"
        self.polygons.append(MapPolygon(token=token, layer=layer, ring=ring, on_route=on_route))
        return len(self.polygons) - 1

    def corridor(self, ref: Path, breaks: np.ndarray, offsets: list, *, on_route: bool,
                 reverse: bool = False) -> list[list[int]]:
        """Roadblocks between consecutive ``breaks`` with lanes between consecutive lateral ``offsets``.

        ``offsets`` go from the left edge to the right edge (left +), each a float or a callable of s.
        With ``reverse`` the lanes drive against ``ref`` (their rings are still valid polygons).
        Returns the lane polygon indices of each roadblock.
        """
        lanes_per_block = []
        for s_a, s_b in itertools.pairwise(breaks):
            s = _grid(ref, s_a, s_b)
            if any(callable(o) for o in offsets):
                s = np.linspace(s_a, s_b, max(2, int(np.ceil((s_b - s_a) / _TAPER_STEP_M)) + 1))
            bounds = [_boundary(ref, s, o(s) if callable(o) else o) for o in offsets]
            if reverse:
                bounds = [b[::-1] for b in bounds[::-1]]
            self.add("roadblock", MapLayer.ROADBLOCK, _ring(bounds[0], bounds[-1]))
            ids = [self.add("lane", MapLayer.LANE, _ring(bounds[k], bounds[k + 1]), on_route)
                   for k in range(len(bounds) - 1)]
            lanes_per_block.append(ids)
        return lanes_per_block


def curve_speed_limit(kappa: np.ndarray, limit_mps: float) -> np.ndarray:
    """Curve speed: lateral acceleration <= 2.0 m/s^2 and yaw rate <= 0.45 rad/s."""
    k = np.maximum(np.abs(kappa), 1e-6)
    return np.minimum(limit_mps, np.minimum(np.sqrt(2.0 / k), 0.45 / k))


def _command_from_route(route: Path, ego_s_m: float) -> Command:
    """LEFT/RIGHT when the route turns by more than 30 degrees within 80 m ahead, else STRAIGHT."""
    _, h = route.interp(np.array([ego_s_m, ego_s_m + 80.0]))
    dh = float(h[1] - h[0])
    if dh > np.pi / 6:
        return Command.LEFT
    if dh < -np.pi / 6:
        return Command.RIGHT
    return Command.STRAIGHT


# --------------------------------------------------------------------------------------------------
def _corridor_road(road_type: str, rng: np.random.Generator, ref: Path, ego_s_ref: float, n_lanes: int,
                   n_oncoming: int, width: float, limit: float, *, parking: bool) -> RoadMap:
    b = _Builder(rng)
    step = rng.uniform(35.0, 60.0)
    breaks = np.unique(np.concatenate([np.arange(0.0, ref.length_m, step), [ref.length_m]]))
    offsets = [-k * width for k in range(n_lanes + 1)]
    b.corridor(ref, breaks, offsets, on_route=True)
    if n_oncoming:
        b.corridor(ref, breaks, [k * width for k in range(n_oncoming, -1, -1)], on_route=False, reverse=True)
    right_edge = -n_lanes * width
    if parking:
        s = np.array([0.0, ref.length_m])
        b.add("carpark", MapLayer.CARPARK_AREA,
              _ring(_boundary(ref, s, right_edge), _boundary(ref, s, right_edge - 2.6)))
        right_edge -= 2.6
    ego_lane = int(rng.integers(n_lanes))
    lanes = []
    for k in range(n_lanes):
        centre = ref.resample(_DENSE_STEP_M)
        lanes.append(AgentLane(Path.from_xy(centre.offset(-(k + 0.5) * width), heading=centre.heading),
                               "lane", lane_index=k))
    for k in range(n_oncoming):
        centre = ref.resample(_DENSE_STEP_M)
        xy = centre.offset((k + 0.5) * width)[::-1]
        lanes.append(AgentLane(Path.from_xy(xy, heading=centre.heading[::-1] + np.pi), "oncoming", k))
    dense = ref.resample(_DENSE_STEP_M)
    for side, off in (("right", right_edge - 2.0), ("left", n_oncoming * width + 2.0)):
        lanes.append(AgentLane(Path.from_xy(dense.offset(off), heading=dense.heading), "sidewalk",
                               lane_index=0 if side == "right" else 1))
    if parking:
        lanes.append(AgentLane(Path.from_xy(dense.offset(-n_lanes * width - 1.3), heading=dense.heading),
                               "parking"))
    route = lanes[ego_lane].path
    speed = curve_speed_limit(route.curvature(), limit)
    road = RoadMap(road_type=road_type, polygons=b.polygons, route=route, ego_s_m=ego_s_ref,
                   speed_limit_mps=speed, lane_width_m=width, agent_lanes=lanes, ego_lane_index=ego_lane)
    road.command = _command_from_route(route, ego_s_ref)
    return road


def build_straight(rng: np.random.Generator, *, lookahead_m: float = LOOKAHEAD_M) -> RoadMap:
    """2-6 lane straight road, ego lanes on the right, optional oncoming lanes and a parking strip."""
    ref = integrate_curvature(np.zeros(3), lengths_m=[_BEHIND_M + lookahead_m], curvatures=[(0.0, 0.0)])
    n_lanes = int(rng.integers(1, 4))
    n_oncoming = int(rng.integers(0, 3))
    width = float(rng.uniform(3.3, 3.8))
    limit = float(rng.choice([8.3, 11.1, 13.9, 16.7]))
    return _corridor_road("straight", rng, ref, _BEHIND_M + rng.uniform(-10.0, 10.0), n_lanes, n_oncoming,
                          width, limit, parking=bool(rng.random() < 0.4))


def build_curve(rng: np.random.Generator, *, lookahead_m: float = LOOKAHEAD_M) -> RoadMap:
    """A curve (clothoid - arc - clothoid) of radius 30-300 m turning left or right by 30-100 degrees."""
    radius = float(rng.choice([30.0, 50.0, 80.0, 150.0, 300.0]))
    sign = 1.0 if rng.random() < 0.5 else -1.0
    theta = np.deg2rad(rng.uniform(30.0, 100.0)) if radius < 200 else np.deg2rad(rng.uniform(20.0, 45.0))
    kappa = sign / radius
    clothoid = min(rng.uniform(15.0, 40.0), 0.8 * theta * radius)
    arc = max(theta * radius - clothoid, 1.0)
    pre = _BEHIND_M + rng.uniform(5.0, 40.0)
    ref = integrate_curvature(np.zeros(3), lengths_m=[pre, clothoid, arc, clothoid, lookahead_m],
                              curvatures=[(0, 0), (0, kappa), (kappa, kappa), (kappa, 0), (0, 0)])
    n_lanes = int(rng.integers(1, 3))
    n_oncoming = int(rng.integers(0, 3))
    width = float(rng.uniform(3.4, 3.8))
    limit = float(rng.choice([11.1, 13.9, 16.7]))
    return _corridor_road("curve", rng, ref, _BEHIND_M, n_lanes, n_oncoming, width, limit, parking=False)


def build_merge(rng: np.random.Generator, *, lookahead_m: float = LOOKAHEAD_M) -> RoadMap:
    """A main road joined by an acceleration lane on the right that tapers out; the ego is on either."""
    b = _Builder(rng)
    total = _BEHIND_M + lookahead_m + 40.0
    ref = integrate_curvature(np.zeros(3), lengths_m=[total], curvatures=[(0.0, 0.0)])
    n_main = int(rng.integers(1, 3))
    n_oncoming = 1 if n_main == 1 else int(rng.integers(0, 2))  # room beside a single merged-into lane
    width = float(rng.uniform(3.4, 3.8))
    limit = float(rng.choice([13.9, 16.7, 19.4]))
    s_m0 = _BEHIND_M + rng.uniform(10.0, 40.0)
    taper = rng.uniform(90.0, 140.0)
    s_m1 = s_m0 + taper
    main_edge = -n_main * width

    def ramp_edge(s: np.ndarray) -> np.ndarray:  # the edge starts to narrow after 30 % of the taper
        return main_edge - width * (1.0 - smoothstep((s - s_m0 - 0.3 * taper) / (0.7 * taper)))

    main_offsets = [-k * width for k in range(n_main + 1)]
    b.corridor(ref, np.array([0.0, s_m0]), [*main_offsets, main_edge - width], on_route=True)
    b.corridor(ref, np.array([s_m0, s_m1]), [*main_offsets, ramp_edge], on_route=True)
    b.corridor(ref, np.array([s_m1, s_m1 + 60.0, total]), main_offsets, on_route=True)
    if n_oncoming:
        b.corridor(ref, np.array([0.0, s_m0, s_m1, total]), [k * width for k in range(n_oncoming, -1, -1)],
                   on_route=False, reverse=True)
    dense = ref.resample(_DENSE_STEP_M)
    lanes = [AgentLane(Path.from_xy(dense.offset(-(k + 0.5) * width), heading=dense.heading), "lane", k)
             for k in range(n_main)]
    # the ramp lane's path: its own centre, then a smooth shift onto the main road's right lane
    shift = smoothstep((dense.s - s_m0) / (0.7 * taper))
    ramp_xy = dense.offset(-(n_main + 0.5) * width + width * shift)
    lanes.append(AgentLane(Path.from_xy(ramp_xy), "ramp", n_main))
    for k in range(n_oncoming):
        lanes.append(AgentLane(Path.from_xy(dense.offset((k + 0.5) * width)[::-1],
                                            heading=dense.heading[::-1] + np.pi), "oncoming", k))
    lanes.append(AgentLane(Path.from_xy(dense.offset(main_edge - width - 2.0), heading=dense.heading),
                           "sidewalk", 0))
    on_ramp = bool(rng.random() < 0.5)
    ego_lane = n_main if on_ramp else n_main - 1
    route = lanes[ego_lane].path
    ego_s = _BEHIND_M + rng.uniform(-5.0, 5.0)
    speed = np.full(len(route.s), limit)
    road = RoadMap(road_type="merge", polygons=b.polygons, route=route, ego_s_m=ego_s, speed_limit_mps=speed,
                   lane_width_m=width, agent_lanes=lanes, ego_lane_index=ego_lane,
                   info={"on_ramp": on_ramp, "s_m0": s_m0, "s_m1": s_m1, "ramp_lane": n_main})
    road.command = Command.STRAIGHT
    return road


# --------------------------------------------------------------------------------------------------
def _turn_unit_chord() -> float:
    """Forward (= lateral) displacement of a 90-degree symmetric clothoid pair of unit length."""
    p = integrate_curvature(np.zeros(3), lengths_m=[0.5, 0.5], curvatures=[(0.0, np.pi), (np.pi, 0.0)],
                            step_m=1e-3)
    return float(p.xy[-1, 0])


_TURN_CHORD = _turn_unit_chord()


def _connector_path(entry: np.ndarray, exit_: np.ndarray) -> Path:
    """A lane-connector centre path from ``entry (x, y, h)`` to ``exit_``: straight, or straight + a
    clothoid-pair 90-degree turn + straight (continuous curvature)."""
    c, s = np.cos(entry[2]), np.sin(entry[2])
    d = exit_[:2] - entry[:2]
    fwd, lat = c * d[0] + s * d[1], -s * d[0] + c * d[1]
    if abs(lat) < 1e-6:
        return integrate_curvature(entry, lengths_m=[fwd], curvatures=[(0.0, 0.0)])
    sign = 1.0 if lat > 0 else -1.0
    size = min(fwd, abs(lat))
    length = size / _TURN_CHORD
    kmax = sign * np.pi / length
    pieces = [(fwd - size, (0.0, 0.0)), (length / 2, (0.0, kmax)), (length / 2, (kmax, 0.0)),
              (abs(lat) - size, (0.0, 0.0))]
    pieces = [(L, k) for L, k in pieces if L > 1e-6]
    path = integrate_curvature(entry, lengths_m=[p[0] for p in pieces], curvatures=[p[1] for p in pieces],
                               step_m=0.1)
    # remove the (sub-millimetre) integration error so the connector meets its lanes exactly
    u = (path.s / path.length_m)[:, None]
    heading_err = wrap_angle(exit_[2] - path.heading[-1])
    return Path(xy=path.xy + u * (exit_[:2] - path.xy[-1]), s=path.s,
                heading=path.heading + u[:, 0] * heading_err)


def build_intersection(rng: np.random.Generator, *, lookahead_m: float = LOOKAHEAD_M) -> RoadMap:
    """A 4-way signalised intersection; the ego approaches from the west and turns left, goes straight or
    turns right. Lights: the east-west connectors share one phase group (0), north-south the other (1)."""
    b = _Builder(rng)
    width = float(rng.uniform(3.3, 3.7))
    n_ew, n_ns = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    hx = n_ns * width + rng.uniform(5.0, 8.0)
    hy = n_ew * width + rng.uniform(5.0, 8.0)
    limit = float(rng.choice([11.1, 13.9]))
    far = _ARM_M + max(lookahead_m - LOOKAHEAD_M, 0.0)  # the other arms grow with the lookahead
    arm_len = {"W": _BEHIND_M + rng.uniform(15.0, 55.0), "E": far, "N": far, "S": far}
    # arm -> (outward unit vector angle, distance of the square edge, lanes per direction)
    arms = {"W": (np.pi, hx, n_ew), "E": (0.0, hx, n_ew),
            "N": (np.pi / 2, hy, n_ns), "S": (-np.pi / 2, hy, n_ns)}
    b.add("intersection", MapLayer.INTERSECTION, np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]))
    incoming: dict[str, list[Path]] = {}
    outgoing: dict[str, list[Path]] = {}
    lane_ids: dict[tuple[str, str], list[int]] = {}
    turn = str(rng.choice(["left", "straight", "right"]))
    exit_arm = {"left": "N", "straight": "E", "right": "S"}[turn]
    for name, (ang, h, n) in arms.items():
        u = np.array([np.cos(ang), np.sin(ang)])
        length = arm_len[name]
        out_ref = integrate_curvature(np.array([*(h * u), ang]), lengths_m=[length], curvatures=[(0.0, 0.0)])
        in_ref = integrate_curvature(np.array([*((h + length) * u), ang + np.pi]), lengths_m=[length],
                                     curvatures=[(0.0, 0.0)])
        offsets = [-k * width for k in range(n + 1)]
        lane_ids[(name, "out")] = b.corridor(out_ref, np.array([0.0, length]), offsets,
                                             on_route=name == exit_arm)[0]
        lane_ids[(name, "in")] = b.corridor(in_ref, np.array([0.0, length]), offsets, on_route=name == "W")[0]
        outgoing[name] = [Path.from_xy(out_ref.resample(_DENSE_STEP_M).offset(-(k + 0.5) * width),
                                       heading=out_ref.resample(_DENSE_STEP_M).heading) for k in range(n)]
        incoming[name] = [Path.from_xy(in_ref.resample(_DENSE_STEP_M).offset(-(k + 0.5) * width),
                                       heading=in_ref.resample(_DENSE_STEP_M).heading) for k in range(n)]
    order = ["E", "N", "W", "S"]  # counter-clockwise by outward angle
    lanes: list[AgentLane] = []
    lights: list[tuple[int, int]] = []
    ego_lane = {"left": 0, "straight": int(rng.integers(n_ew)), "right": n_ew - 1}[turn]
    route, ego_stop, ego_movement, conn_end = None, None, 0, 0.0
    for src in order:
        i = order.index(src)
        # travelling towards -u: straight = opposite arm, left = the arm counter-clockwise of the travel
        targets = {"straight": order[(i + 2) % 4], "left": order[(i + 3) % 4], "right": order[(i + 1) % 4]}
        n_src = arms[src][2]
        for move, dst in targets.items():
            n_dst = arms[dst][2]
            pairs = {"straight": [(k, min(k, n_dst - 1)) for k in range(n_src)],
                     "left": [(0, 0)], "right": [(n_src - 1, n_dst - 1)]}[move]
            for k_in, k_out in pairs:
                a_path, c_path = incoming[src][k_in], outgoing[dst][k_out]
                entry = np.array([*a_path.xy[-1], a_path.heading[-1]])
                exit_ = np.array([*c_path.xy[0], c_path.heading[0]])
                conn = _connector_path(entry, exit_).resample(_DENSE_STEP_M)
                ring_step = conn.resample(1.0)
                on_route = src == "W" and dst == exit_arm
                idx = b.add("lane_connector", MapLayer.LANE_CONNECTOR,
                            _ring(ring_step.offset(width / 2), ring_step.offset(-width / 2)), on_route)
                group = 0 if src in ("W", "E") else 1
                lights.append((idx, group))
                full = concat_paths([a_path, conn, c_path])
                stop_s = a_path.length_m
                lanes.append(AgentLane(full, f"{src}_{move}", lane_index=k_in, stop_s_m=stop_s,
                                       light=len(lights) - 1))
                if src == "W" and dst == exit_arm and k_in == ego_lane:
                    route, ego_stop, ego_movement = full, (stop_s, group), len(lanes) - 1
                    conn_end = stop_s + conn.length_m
    # sidewalks along the ego's approach arm and the exit arm
    for name in ("W", exit_arm):
        ang, h, n = arms[name]
        u = np.array([np.cos(ang), np.sin(ang)])
        r = np.array([u[1], -u[0]])
        for side in (1.0, -1.0):
            start = h * u + side * r * (n * width + 2.0)
            sw = integrate_curvature(np.array([*start, ang]), lengths_m=[arm_len[name] - 5.0],
                                     curvatures=[(0.0, 0.0)]).resample(_DENSE_STEP_M)
            lanes.append(AgentLane(sw, "sidewalk"))
    ego_s = arm_len["W"] - rng.uniform(12.0, 55.0)
    kappa = route.curvature()
    speed = curve_speed_limit(kappa, limit)
    road = RoadMap(road_type="intersection", polygons=b.polygons, route=route, ego_s_m=float(ego_s),
                   speed_limit_mps=speed, lane_width_m=width, agent_lanes=lanes, lights=lights,
                   ego_stop=ego_stop, ego_lane_index=ego_movement)
    road.command = {"left": Command.LEFT, "straight": Command.STRAIGHT, "right": Command.RIGHT}[turn]
    road.info = {"turn": turn, "hx": hx, "hy": hy, "conn_end_s": conn_end}
    return road


_BUILDERS = {"straight": build_straight, "curve": build_curve, "intersection": build_intersection,
             "merge": build_merge}


def build_road(road_type: str, rng: np.random.Generator, *, lookahead_m: float = LOOKAHEAD_M) -> RoadMap:
    """Build a road of ``road_type`` (one of `ROAD_TYPES`) reaching ``lookahead_m`` ahead of the ego.

    The lookahead changes only lengths, never a random draw: a longer road from the same ``rng`` state is
    the same road, extended (what the closed-loop world drives on)."""
    if road_type not in _BUILDERS:
        raise ValueError(f"unknown road_type {road_type!r}; choose one of {ROAD_TYPES}")
    if not lookahead_m >= LOOKAHEAD_M:
        raise ValueError(f"lookahead_m={lookahead_m} is shorter than a logged scene's road ({LOOKAHEAD_M} m)")
    return _BUILDERS[road_type](rng, lookahead_m=float(lookahead_m))
