"""Reader for the PDM parity cases (one JSON object per line, scored by the official NAVSIM code).

The format is described in the repository's ``tests/assets/README.md``: each case holds one scene (ego,
map, agents, traffic lights, the PDM-Closed stand-in reference trajectory, the logged human trajectory)
and 8 proposals with every official v1 / v2 output.

* `load_cases` streams the cases of a ``.jsonl`` or ``.jsonl.gz`` file;
* `case_to_scene` turns one case into a `Scene` (``source="parity_case"``);
* `case_proposals` groups a case's proposals by trajectory sampling (most are 8 x 0.5 s, ``ref_dense``
  ones 40 x 0.1 s), so that each group can be scored as one ``[B, G, P, 3]`` tensor;
* `expected_outputs` collects the official numbers of a case as flat float64 tensors.

The repository's set is ``tests/assets/pdm_cases_public.jsonl.gz`` (`explorevla-rl score-cases` scores it).

Example:
    >>> import tempfile
    >>> from pathlib import Path
    >>> from explorevla_rl.scenes.parity_cases import load_cases
    >>> path = Path(tempfile.mkdtemp()) / "cases.jsonl"
    >>> _ = path.write_text('{"case_id": "a", "ego": {}}')
    >>> next(load_cases(path))
    Traceback (most recent call last):
    ...
    ValueError: ...cases.jsonl, line 1: case is missing the keys ['ego_past', 'map', 'agents', ...
"""

from __future__ import annotations

import gzip
import json
import os
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.parity_fields import INT64_MAX, CaseFormatError, Fields, KeyPath
from explorevla_rl.scenes.scene import Scene

__all__ = [
    "CaseFormatError",
    "ProposalGroup",
    "case_proposals",
    "case_to_scene",
    "expected_outputs",
    "load_cases",
]

_F64 = torch.float64
_REQUIRED_KEYS = ("case_id", "ego", "ego_past", "map", "agents", "reference", "proposals")


def load_cases(path: str | os.PathLike) -> Iterator[dict]:
    """Yield the cases of a ``.jsonl`` / ``.jsonl.gz`` file, one dict per non-empty line.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line is not UTF-8, or not a JSON object with the case keys, or the gzip stream is
            damaged; the message names file and line.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"parity case file {path!r} does not exist")
    compressed = path.endswith(".gz")
    line_no = 0
    with (gzip.open if compressed else open)(path, "rb") as fh:
        try:
            for line_no, raw in enumerate(fh, start=1):
                yield from _parse_line(path, line_no, raw)
        except (OSError, EOFError, zlib.error) as err:
            what = "damaged gzip stream" if compressed else "read error"
            tool = " (`gzip -t FILE` tests a copy)" if compressed else ""
            raise ValueError(
                f"{path}, line {line_no + 1}: {what} ({type(err).__name__}: {err}); the file is cut or "
                f"corrupt: download or regenerate it{tool}"
            ) from err


def _parse_line(path: str, line_no: int, raw: bytes) -> Iterator[dict]:
    """The case on line ``line_no`` of ``path`` (nothing for a blank line)."""
    try:
        line = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}, line {line_no}: not UTF-8 (byte 0x{raw[err.start]:02x} at byte {err.start + 1} of the "
            "line); parity case files are UTF-8 JSON lines: the file is damaged, regenerate it"
        ) from err
    if not line.strip():
        return
    try:
        case = json.loads(line)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}, line {line_no}: not valid JSON ({err.msg} at column {err.colno}); "
            "each line must hold one JSON object (a parity case)"
        ) from err
    except RecursionError as err:
        raise ValueError(
            f"{path}, line {line_no}: JSON nested too deeply to read (a parity case nests a few levels): "
            "the line is damaged or not a parity case"
        ) from err
    if not isinstance(case, dict):
        raise ValueError(f"{path}, line {line_no}: expected a JSON object, got {type(case).__name__}")
    missing = [k for k in _REQUIRED_KEYS if k not in case]
    if missing:
        raise ValueError(
            f"{path}, line {line_no}: case is missing the keys {missing}; "
            f"a parity case has {list(_REQUIRED_KEYS)}"
        )
    try:
        _read_proposals(case)  # their sizes are checked before anything is allocated from them
    except CaseFormatError as err:
        raise CaseFormatError(err.case_id, err.key, err.problem, f"{path}, line {line_no}") from err
    yield case


_EGO_VALUES = ("x", "y", "heading", "vx", "vy", "ax", "ay")


def _ego_row(fields: Fields, parent: dict | list, path: KeyPath) -> tuple[list[float], ...]:
    """``([x, y, heading], [vx, vy], [ax, ay], steering)`` of one ego state object (finite numbers)."""
    state = fields.mapping(parent, path)
    x, y, heading, vx, vy, ax, ay = (fields.number(state, (*path, k)) for k in _EGO_VALUES)
    steering = fields.number(state, (*path, "tire_steering_angle")) if "tire_steering_angle" in state else 0.0
    return [x, y, heading], [vx, vy], [ax, ay], steering


def _mapped_lights(fields: Fields, case: dict, tokens: list[str], route: set[str]) -> list[tuple[int, dict]]:
    """``(index, light)`` of the traffic lights whose lane connector is a map polygon; an off-map light off
    the route is dropped (NAVSIM only turns lights on route lanes into obstacles), an off-map light on the
    route is an error."""
    lights = []
    known = set(tokens)
    listed = fields.items(case, ("traffic_lights",)) if "traffic_lights" in case else []
    for i in range(len(listed)):
        light = fields.mapping(listed, ("traffic_lights", i))
        lane = str(fields.get(light, ("traffic_lights", i, "lane_connector_id")))
        if lane in known:
            lights.append((i, light))
        elif lane in route:
            raise ValueError(
                f"case {fields.case_id!r}: the traffic light on route lane connector {lane!r} has no map "
                "polygon; every on-route light needs the polygon of its lane connector among map.polygons"
            )
    return lights


def case_to_scene(case: dict) -> Scene:
    """One parity case as a `Scene` (``source="parity_case"``, no camera data).

    Agents keep their 51 frames (10 Hz, 0..5 s) and their class; polygons keep their layer, and a polygon is
    on-route when its token is in ``route_lane_ids``; a traffic light points at the polygon with its lane
    connector's token (lights off the map and off the route are dropped). ``ego_past`` gives the 4 history
    states (index 2 is the previous frame's start), the
    reference trajectory keeps its own interval and the human trajectory becomes the expert.

    Raises:
        CaseFormatError: a key is missing or its value has the wrong type or shape, or a number that must
            be finite (ego states, poses, map points) is NaN / inf; the message names the case and key path.
        ValueError: an on-route traffic light names a lane connector that is not among the map polygons.
        TypeError: ``case`` is not a dict.
    """
    if not isinstance(case, dict):
        raise TypeError(f"case_to_scene takes one case (a dict from load_cases), got {type(case).__name__}")
    fields = Fields(str(case.get("case_id", "?")))
    T = schema.NUM_CONTEXT_FRAMES

    # read and check everything first: the map, the lights on it, the reference trajectory
    case_map = fields.mapping(case, ("map",))
    listed = fields.items(case_map, ("map", "polygons"))
    polygons = [fields.mapping(listed, ("map", "polygons", q)) for q in range(len(listed))]
    tokens = [str(fields.get(p, ("map", "polygons", q, "token"))) for q, p in enumerate(polygons)]
    route = {str(t) for t in fields.items(case_map, ("map", "route_lane_ids"))}
    rings = [fields.rows(p, ("map", "polygons", q, "exterior"), "x, y") for q, p in enumerate(polygons)]
    for q, ring in enumerate(rings):
        if len(ring) < 3:
            raise fields.error(
                ("map", "polygons", q, "exterior"), f"must hold 3 or more [x, y] rows, got {len(ring)}"
            )
    layers = [
        fields.name(p, ("map", "polygons", q, "layer"), schema.MapLayer) for q, p in enumerate(polygons)
    ]
    centerline = fields.rows(case_map, ("map", "centerline"), "x, y, heading")
    lights = _mapped_lights(fields, case, tokens, route)
    reference = fields.mapping(case, ("reference",))
    sampling = fields.mapping(reference, ("reference", "sampling"))
    num_reference = fields.integer(sampling, ("reference", "sampling", "num_poses"))
    reference_poses = fields.rows(reference, ("reference", "poses"), "x, y, heading", count=num_reference)
    interval_s = fields.number(sampling, ("reference", "sampling", "interval_length"), unit=" (s)")
    if num_reference < 1 or interval_s <= 0:
        raise fields.error(
            ("reference", "sampling"), f"must have positive num_poses and interval_length, got {sampling}"
        )

    scene = Scene.blank(
        num_agents=len(fields.items(case, ("agents",))),
        num_polygons=len(polygons),
        num_vertices=max((len(r) for r in rings), default=3),
        num_centerline=len(centerline),
        num_lights=len(lights),
        num_reference=num_reference,
        token=fields.case_id,
    )
    scene.log_name = fields.case_id
    scene.source = "parity_case"
    scene.data_split = "reference"
    scene.scene_type = str(case.get("scene_type", ""))

    # ego: 4 history states t0-1.5 .. t0; the current one is `ego`, the previous frame's start is index 2
    t0_us = fields.integer(fields.mapping(case, ("ego",)), ("ego", "time_us"), unit=" (microseconds)")
    past = fields.items(case, ("ego_past",))
    if len(past) != schema.NUM_EGO_HISTORY:
        raise fields.error(
            ("ego_past",),
            f"has {len(past)} states, expected {schema.NUM_EGO_HISTORY} (t = -1.5, -1, -0.5, 0 s)",
        )
    rows = [_ego_row(fields, past, ("ego_past", i)) for i in range(len(past))]
    times_us = [
        t0_us + round(fields.number(s, ("ego_past", i, "t"), unit=" (s from ego.time_us)") * 1e6)
        for i, s in enumerate(past)
    ]
    rows[-1] = _ego_row(fields, case, ("ego",))
    if "prev_ego" in case:
        rows[2] = _ego_row(fields, case, ("prev_ego",))
        times_us[2] = fields.integer(case["prev_ego"], ("prev_ego", "time_us"), unit=" (microseconds)")
    if any(abs(t) > INT64_MAX for t in times_us):
        raise fields.error(("ego_past",), f"gives times past the int64 microseconds range: {times_us}")
    scene.timestamp_us = torch.tensor(t0_us, dtype=torch.int64)
    scene.ego_time_us = torch.tensor(times_us, dtype=torch.int64)
    scene.ego_pose = _f64([r[0] for r in rows])
    scene.ego_velocity_mps = _f64([r[1] for r in rows])
    scene.ego_acceleration_mps2 = _f64([r[2] for r in rows])
    scene.ego_steering_rad = _f64([r[3] for r in rows])

    # expert = logged human trajectory
    if case.get("human") is not None and fields.mapping(case, ("human",)).get("poses"):
        scene.expert_poses = fields.rows(
            case["human"], ("human", "poses"), "x, y, heading", count=schema.NUM_POSES
        )
        scene.has_expert = torch.tensor(True)

    # agents (tracked and static objects)
    agents = [fields.mapping(case["agents"], ("agents", i)) for i in range(len(case["agents"]))]
    if agents:
        where = [("agents", i) for i in range(len(agents))]
        scene.agent_class = torch.tensor(
            [fields.name(a, (*w, "class"), schema.AgentClass) for a, w in zip(agents, where)],
            dtype=torch.int64,
        )
        scene.agent_size_m = _f64(
            [
                [fields.number(a, (*w, k), unit=" (m)") for k in ("length", "width", "height")]
                for a, w in zip(agents, where)
            ]
        )
        scene.agent_present = torch.stack(
            [fields.flags(a, (*w, "present"), T) for a, w in zip(agents, where)]
        )
        scene.agent_pose = torch.stack(
            [fields.rows(a, (*w, "poses"), "x, y, heading", count=T) for a, w in zip(agents, where)]
        )
        scene.agent_velocity_mps = torch.stack(
            [fields.rows(a, (*w, "velocities"), "vx, vy", count=T) for a, w in zip(agents, where)]
        )
        scene.agent_tokens = [str(fields.get(a, (*w, "token"))) for a, w in zip(agents, where)]

    # map polygons (open rings padded with their last vertex)
    if polygons:
        for q, ring in enumerate(rings):
            scene.polygon_xy[q, : len(ring)] = ring
            scene.polygon_xy[q, len(ring) :] = ring[-1]
        scene.polygon_num_vertices = torch.tensor([len(r) for r in rings], dtype=torch.int64)
        scene.polygon_layer = torch.tensor(layers, dtype=torch.int64)
        lane_layers = {int(layer) for layer in schema.LANE_LAYERS}
        scene.polygon_on_route = torch.tensor(
            [t in route and layer in lane_layers for t, layer in zip(tokens, layers)], dtype=torch.bool
        )
        scene.polygon_tokens = tokens
    scene.centerline = centerline

    # traffic lights -> the polygon of their lane connector
    if lights:
        index = {t: q for q, t in enumerate(tokens)}
        scene.light_polygon_index = torch.tensor(
            [index[str(li["lane_connector_id"])] for _, li in lights], dtype=torch.int64
        )
        scene.light_red = torch.stack([fields.flags(li, ("traffic_lights", i, "red"), T) for i, li in lights])

    # reference (PDM-Closed stand-in) trajectory
    scene.reference_poses = reference_poses
    scene.reference_interval_s = torch.tensor(interval_s, dtype=_F64)
    scene.validate()
    return scene


def _f64(value) -> torch.Tensor:
    return torch.tensor(value, dtype=_F64)


@dataclass
class ProposalGroup:
    """Proposals of several cases that share one sampling, ready for the scorer.

    Shapes:
        poses [B, G, P, 3] (rear-axle frame, NaN-free), prev_poses [B, G, P', 3] or None (the previous
        frames' proposals, at ``prev_interval_s * (1..P')`` relative to the ego 0.5 s earlier),
        valid bool [B, G] (False where a case has fewer proposals of this sampling: padding rows),
        proposal_index int64 [B, G] (index into the case's ``proposals``, -1 for padding).

    Example:
        >>> def proposal(num_poses, interval_s):  # straight ahead at 1 m/s
        ...     return {"sampling": {"num_poses": num_poses, "interval_length": interval_s},
        ...             "poses": [[interval_s * k, 0.0, 0.0] for k in range(1, num_poses + 1)]}
        >>> cases = [{"case_id": "a", "proposals": [proposal(8, 0.5), proposal(8, 0.5)]},
        ...          {"case_id": "b", "proposals": [proposal(8, 0.5), proposal(40, 0.1)]}]
        >>> regular, dense = case_proposals(cases)
        >>> regular.num_poses, regular.interval_s, regular.poses.shape, regular.proposal_index.tolist()
        (8, 0.5, torch.Size([2, 2, 8, 3]), [[0, 1], [0, -1]])
        >>> dense.num_poses, dense.case_index, dense.poses.shape, dense.valid.tolist()
        (40, [1], torch.Size([1, 1, 40, 3]), [[True]])
    """

    num_poses: int
    interval_s: float
    case_index: list[int]
    poses: torch.Tensor
    prev_poses: torch.Tensor | None
    valid: torch.Tensor
    proposal_index: torch.Tensor
    prev_interval_s: float = 0.5


class _Proposal(NamedTuple):
    sampling: tuple[int, float]
    poses: torch.Tensor  # [P, 3]
    prev_sampling: tuple[int, float] | None
    prev_poses: torch.Tensor | None  # [P', 3]


def _sampling(fields: Fields, parent: dict, path: KeyPath) -> tuple[int, float]:
    sampling = fields.mapping(parent, path)
    num = fields.integer(sampling, (*path, "num_poses"))
    interval = fields.number(sampling, (*path, "interval_length"), unit=" (s)")
    if num < 1 or interval <= 0:
        raise fields.error(
            path, f"must have num_poses >= 1 and interval_length > 0, got {num} and {interval}"
        )
    return num, interval


def _read_proposals(case: dict) -> list[_Proposal]:
    """Every proposal's sampling and poses (and its previous frame's), checked against each other: a
    ``num_poses`` that is not the number of poses listed is refused before anything is sized by it."""
    fields = Fields(str(case.get("case_id", "?")) if isinstance(case, dict) else "?")
    listed = fields.items(case, ("proposals",))
    out = []
    for j in range(len(listed)):
        where = ("proposals", j)
        prop = fields.mapping(listed, where)
        sampling = _sampling(fields, prop, (*where, "sampling"))
        poses = fields.rows(prop, (*where, "poses"), "x, y, heading", count=sampling[0])
        prev_sampling = prev_poses = None
        if prop.get("prev_frame") is not None:
            frame = fields.mapping(prop, (*where, "prev_frame"))
            if "sampling" in frame:
                prev_sampling = _sampling(fields, frame, (*where, "prev_frame", "sampling"))
            count = None if prev_sampling is None else prev_sampling[0]
            prev_poses = fields.rows(frame, (*where, "prev_frame", "poses"), "x, y, heading", count=count)
            if len(prev_poses) == 0:
                raise fields.error((*where, "prev_frame", "poses"), "must hold one pose or more")
            prev_sampling = prev_sampling or (len(prev_poses), 0.5)
        out.append(_Proposal(sampling, poses, prev_sampling, prev_poses))
    return out


def case_proposals(cases: Sequence[dict]) -> list[ProposalGroup]:
    """Group the proposals of ``cases`` by ``(num_poses, interval_length)`` into ``[B, G, P, 3]`` blocks.

    Only cases with at least one proposal of a sampling take part in its group; padding rows repeat the
    group's first proposal of that case and are marked ``valid=False``. The previous frames of a group
    come as one tensor with their own interval when they all share one sampling, else not at all.

    Raises:
        CaseFormatError: a proposal's sampling or poses are missing or malformed, or ``num_poses`` is not
            the number of poses listed (checked before any tensor is allocated).
    """
    read = [_read_proposals(case) for case in cases]  # checked before any block is allocated
    keys: dict[tuple[int, float], dict[int, list[int]]] = {}
    for c, props in enumerate(read):
        for j, prop in enumerate(props):
            keys.setdefault(prop.sampling, {}).setdefault(c, []).append(j)
    groups = []
    for (num_poses, interval_s), members in sorted(keys.items()):
        case_index = sorted(members)
        width = max(len(v) for v in members.values())
        poses = torch.zeros(len(case_index), width, num_poses, 3, dtype=_F64)
        prev_list: list[torch.Tensor | None] = []
        prev_sampling: set[tuple[int, float]] = set()
        valid = torch.zeros(len(case_index), width, dtype=torch.bool)
        index = torch.full((len(case_index), width), -1, dtype=torch.int64)
        for b, c in enumerate(case_index):
            props = members[c]
            for g in range(width):
                j = props[g] if g < len(props) else props[0]
                prop = read[c][j]
                poses[b, g] = prop.poses
                prev_list.append(prop.prev_poses)
                prev_sampling.add(prop.prev_sampling)
                if g < len(props):
                    valid[b, g] = True
                    index[b, g] = j
        prev_poses, prev_interval_s = None, 0.5
        if all(p is not None for p in prev_list) and len(prev_sampling) == 1:
            prev_poses = torch.stack(prev_list).reshape(len(case_index), width, -1, 3)
            prev_interval_s = next(iter(prev_sampling))[1]
        groups.append(
            ProposalGroup(
                num_poses=num_poses,
                interval_s=interval_s,
                case_index=case_index,
                poses=poses,
                prev_poses=prev_poses,
                valid=valid,
                proposal_index=index,
                prev_interval_s=prev_interval_s,
            )
        )
    return groups


#: simulated states per trajectory (0..4 s at 10 Hz) and their columns (`scoring.simulation.StateIndex`)
NUM_STATES = 41
StateColumns = ("x", "y", "heading", "vx", "vy", "ax", "ay", "steering", "steering_rate", "yaw_rate",
                "yaw_acceleration")


def expected_outputs(case: dict) -> dict[str, torch.Tensor]:
    """The official numbers of one case, each as a tensor over its proposals (leading dim = #proposals).

    Keys: ``v1/<metric>``, ``v2/raw/<metric>``, ``v2/human_filtered/<metric>``, ``v1/progress_raw``,
    ``v1/ref_progress_raw``, ``v1/collision_time_idx``, ``v1/ttc_time_idx`` (NaN = none), the same internals
    under ``v2/``, ``v1/ego_areas`` [n, 41, 3] (multiple lanes, non-drivable, oncoming), ``v1/comfort_flags``
    [n, 6], ``sim_states`` [n, 41, 11], ``prev_sim_states`` [n, 41, 11]; the human's and reference's states as
    ``human/sim_states`` [41, 11], ``reference/sim_states`` [41, 11], ``human/v2/<metric>`` scalars.

    Raises:
        CaseFormatError: an output is missing or of the wrong type or shape (the message names the key).
    """
    f = Fields(str(case.get("case_id", "?")) if isinstance(case, dict) else "?")
    listed = f.items(case, ("proposals",))
    props = [f.mapping(listed, ("proposals", j)) for j in range(len(listed))]
    where = [("proposals", j) for j in range(len(props))]
    out: dict[str, torch.Tensor] = {}

    def numbers(*keys: str) -> torch.Tensor:  # one output of every proposal, [n]
        values = []
        for p, w in zip(props, where):
            node, path = p, w
            for key in keys[:-1]:
                path = (*path, key)
                node = f.mapping(node, path)
            values.append(f.output(node, (*path, keys[-1])))
        return torch.tensor(values, dtype=_F64)

    def states(key_path: tuple[str, ...], columns: str) -> torch.Tensor:  # [n, 41, C]
        width = len(columns.split(","))
        rows = []
        for p, w in zip(props, where):
            node = p
            for key in key_path[:-1]:
                node = f.mapping(node, (*w, key))
            rows.append(f.rows(node, (*w, *key_path), columns, count=NUM_STATES))
        return torch.stack(rows) if rows else torch.zeros(0, NUM_STATES, width, dtype=_F64)

    for k in schema.PDM_V1_KEYS:
        out[f"v1/{k}"] = numbers("v1", k)
    for mode in ("raw", "human_filtered"):
        for k in schema.PDM_V2_KEYS[:-1]:  # a case stores EPDMS once, as epdms
            out[f"v2/{mode}/{k}"] = numbers("v2", mode, k)
    for version in ("v1", "v2"):
        for k in ("progress_raw", "ref_progress_raw", "collision_time_idx", "ttc_time_idx"):
            out[f"{version}/{k}"] = numbers(version, "internals", k)  # null: none (NaN)
    areas, comfort = [], []
    for p, w in zip(props, where):
        internals = f.mapping(f.mapping(p, (*w, "v1")), (*w, "v1", "internals"))
        base = (*w, "v1", "internals")
        area = f.mapping(internals, (*base, "ego_areas"))
        areas.append(torch.stack([
            f.flags(area, (*base, "ego_areas", k), NUM_STATES, "41 states at 10 Hz", booleans=True)
            for k in ("multiple_lanes", "non_drivable_area", "oncoming_traffic")
        ], -1))
        comfort.append(f.flags(internals, (*base, "comfort_flags"), 6, "the 6 comfort checks", booleans=True))
    out["v1/ego_areas"] = torch.stack(areas) if areas else torch.zeros(0, NUM_STATES, 3, dtype=torch.bool)
    out["v1/comfort_flags"] = torch.stack(comfort) if comfort else torch.zeros(0, 6, dtype=torch.bool)
    state_columns = ", ".join(StateColumns)
    out["sim_states"] = states(("sim_states",), state_columns)
    out["interp_states"] = states(("interp_states",), "x, y, heading")
    out["prev_sim_states"] = states(("v2", "prev_sim_states"), state_columns)
    reference = f.mapping(case, ("reference",))
    out["reference/sim_states"] = f.rows(
        reference, ("reference", "sim_states"), state_columns, count=NUM_STATES
    )
    if case.get("human") is not None:
        human = f.mapping(case, ("human",))
        out["human/sim_states"] = f.rows(human, ("human", "sim_states"), state_columns, count=NUM_STATES)
        scores = f.mapping(human, ("human", "v2_scores")) if "v2_scores" in human else {}
        for k in scores:
            out[f"human/v2/{k}"] = torch.tensor(f.output(scores, ("human", "v2_scores", k)), dtype=_F64)
    return out
