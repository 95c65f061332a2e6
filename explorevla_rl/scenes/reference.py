"""Reader for the PDM reference cases (one JSON object per line, scored by the official NAVSIM code).

The format is described in ``tests/assets`` 's companion schema (``SCHEMA.md`` of the reference set): each
case holds one scene (ego, map, agents, traffic lights, the PDM-Closed stand-in reference trajectory, the
logged human trajectory) and 8 proposals with every official v1 / v2 output.

* `load_cases` streams the cases of a ``.jsonl`` or ``.jsonl.gz`` file;
* `case_to_scene` turns one case into a `Scene` (``source="reference"``);
* `case_proposals` groups a case's proposals by trajectory sampling (most are 8 x 0.5 s, ``ref_dense``
  ones 40 x 0.1 s), so that each group can be scored as one ``[B, G, P, 3]`` tensor;
* `expected_outputs` collects the official numbers of a case as flat float64 tensors.

Example:
    >>> import os
    >>> from explorevla_rl.scenes.reference import load_cases, case_to_scene
    >>> path = os.path.join("tests", "assets", "pdm_cases_public.jsonl.gz")
    >>> case = next(load_cases(path))
    >>> scene = case_to_scene(case)
    >>> scene.source, scene.ego_pose.shape, scene.reference_poses.shape, bool(scene.has_expert)
    ('reference', torch.Size([4, 3]), torch.Size([50, 3]), True)
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene

__all__ = ["ProposalGroup", "case_proposals", "case_to_scene", "expected_outputs", "load_cases"]

_F64 = torch.float64
_REQUIRED_KEYS = ("case_id", "ego", "ego_past", "map", "agents", "reference", "proposals")


def load_cases(path: str | os.PathLike) -> Iterator[dict]:
    """Yield the cases of a ``.jsonl`` / ``.jsonl.gz`` file, one dict per non-empty line.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a line is not a JSON object with the case keys; the message names file and line.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"reference case file {path!r} does not exist")
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt", encoding="utf-8") as fh:
        for line_no, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                case = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(
                    f"{path}, line {line_no}: not valid JSON ({err.msg} at column {err.colno}); "
                    "each line must hold one JSON object (a reference case)"
                ) from err
            if not isinstance(case, dict):
                raise ValueError(f"{path}, line {line_no}: expected a JSON object, got {type(case).__name__}")
            missing = [k for k in _REQUIRED_KEYS if k not in case]
            if missing:
                raise ValueError(
                    f"{path}, line {line_no}: case is missing the keys {missing}; "
                    f"a reference case has {list(_REQUIRED_KEYS)}"
                )
            yield case


def _f64(value) -> torch.Tensor:
    return torch.tensor(value, dtype=_F64)


def _ego_row(state: dict) -> tuple[list[float], list[float], list[float], float]:
    pose = [state["x"], state["y"], state["heading"]]
    return (
        pose,
        [state["vx"], state["vy"]],
        [state["ax"], state["ay"]],
        float(state.get("tire_steering_angle", 0.0)),
    )


def _mapped_lights(case: dict, where: str) -> list[dict]:
    """Traffic lights whose lane connector is a map polygon; an off-map light off the route is dropped
    (NAVSIM only turns lights on route lanes into obstacles), an off-map light on the route is an error."""
    tokens = {str(p["token"]) for p in case["map"]["polygons"]}
    route = {str(t) for t in case["map"]["route_lane_ids"]}
    lights = []
    for light in case.get("traffic_lights", []):
        lane = str(light["lane_connector_id"])
        if lane in tokens:
            lights.append(light)
        elif lane in route:
            raise ValueError(
                f"{where}: the traffic light on route lane connector {lane!r} has no map polygon; every "
                "on-route light needs the polygon of its lane connector among map.polygons"
            )
    return lights


def case_to_scene(case: dict) -> Scene:
    """One reference case as a `Scene` (``source="reference"``, no camera data).

    Agents keep their 51 frames (10 Hz, 0..5 s) and their class; polygons keep their layer, and a polygon is
    on-route when its token is in ``route_lane_ids``; a traffic light points at the polygon with its lane
    connector's token (lights off the map and off the route are dropped). ``ego_past`` gives the 4 history
    states (index 2 is the previous frame's start), the
    reference trajectory keeps its own interval and the human trajectory becomes the expert.

    Raises:
        ValueError: an on-route traffic light names a lane connector that is not among the map polygons.
    """
    where = f"case {case.get('case_id', '?')!r}"
    polygons = case["map"]["polygons"]
    agents = case["agents"]
    lights = _mapped_lights(case, where)
    num_vertices = max((len(p["exterior"]) for p in polygons), default=3)
    scene = Scene.blank(
        num_agents=len(agents),
        num_polygons=len(polygons),
        num_vertices=num_vertices,
        num_centerline=len(case["map"]["centerline"]),
        num_lights=len(lights),
        num_reference=case["reference"]["sampling"]["num_poses"],
        token=str(case["case_id"]),
    )
    scene.log_name = str(case["case_id"])
    scene.source = "reference"
    scene.data_split = "reference"
    scene.scene_type = str(case.get("scene_type", ""))

    # ego: 4 history states t0-1.5 .. t0; the current one is `ego`, the previous frame's start is index 2
    t0_us = int(case["ego"]["time_us"])
    rows = [_ego_row(s) for s in case["ego_past"]]
    if len(rows) != schema.NUM_EGO_HISTORY:
        raise ValueError(f"{where}: 'ego_past' has {len(rows)} states, expected {schema.NUM_EGO_HISTORY}")
    rows[-1] = _ego_row(case["ego"])
    if "prev_ego" in case:
        rows[2] = _ego_row(case["prev_ego"])
    scene.timestamp_us = torch.tensor(t0_us, dtype=torch.int64)
    scene.ego_time_us = torch.tensor(
        [t0_us + round(float(s["t"]) * 1e6) for s in case["ego_past"]], dtype=torch.int64
    )
    if "prev_ego" in case:
        scene.ego_time_us[2] = int(case["prev_ego"]["time_us"])
    scene.ego_pose = _f64([r[0] for r in rows])
    scene.ego_velocity_mps = _f64([r[1] for r in rows])
    scene.ego_acceleration_mps2 = _f64([r[2] for r in rows])
    scene.ego_steering_rad = _f64([r[3] for r in rows])

    # expert = logged human trajectory
    human = case.get("human")
    if human is not None and human.get("poses"):
        scene.expert_poses = _f64(human["poses"])
        scene.has_expert = torch.tensor(True)

    # agents (tracked and static objects)
    if agents:
        scene.agent_class = torch.tensor(
            [int(schema.AgentClass[a["class"]]) for a in agents], dtype=torch.int64
        )
        scene.agent_size_m = _f64([[a["length"], a["width"], a["height"]] for a in agents])
        scene.agent_present = torch.tensor([a["present"] for a in agents], dtype=torch.bool)
        scene.agent_pose = _f64([a["poses"] for a in agents])
        scene.agent_velocity_mps = _f64([a["velocities"] for a in agents])
        scene.agent_tokens = [str(a["token"]) for a in agents]

    # map polygons (open rings padded with their last vertex)
    route = {str(t) for t in case["map"]["route_lane_ids"]}
    tokens = [str(p["token"]) for p in polygons]
    if polygons:
        xy = torch.zeros(len(polygons), num_vertices, 2, dtype=_F64)
        for q, poly in enumerate(polygons):
            ring = _f64(poly["exterior"])
            xy[q, : len(ring)] = ring
            xy[q, len(ring) :] = ring[-1]
        scene.polygon_xy = xy
        scene.polygon_num_vertices = torch.tensor([len(p["exterior"]) for p in polygons], dtype=torch.int64)
        scene.polygon_layer = torch.tensor(
            [int(schema.MapLayer[p["layer"]]) for p in polygons], dtype=torch.int64
        )
        lane_layers = {int(layer) for layer in schema.LANE_LAYERS}
        scene.polygon_on_route = torch.tensor(
            [
                t in route and int(schema.MapLayer[p["layer"]]) in lane_layers
                for t, p in zip(tokens, polygons)
            ],
            dtype=torch.bool,
        )
        scene.polygon_tokens = tokens
    scene.centerline = _f64(case["map"]["centerline"]).reshape(-1, 3)

    # traffic lights -> the polygon of their lane connector
    if lights:
        index = {t: q for q, t in enumerate(tokens)}
        scene.light_polygon_index = torch.tensor(
            [index[str(li["lane_connector_id"])] for li in lights], dtype=torch.int64
        )
        scene.light_red = torch.tensor([li["red"] for li in lights], dtype=torch.bool)

    # reference (PDM-Closed stand-in) trajectory
    scene.reference_poses = _f64(case["reference"]["poses"]).reshape(-1, 3)
    scene.reference_interval_s = torch.tensor(
        float(case["reference"]["sampling"]["interval_length"]), dtype=_F64
    )
    scene.validate()
    return scene


@dataclass
class ProposalGroup:
    """Proposals of several cases that share one sampling, ready for the scorer.

    Shapes:
        poses [B, G, P, 3] (rear-axle frame, NaN-free), prev_poses [B, G, P', 3] or None,
        valid bool [B, G] (False where a case has fewer proposals of this sampling: padding rows),
        proposal_index int64 [B, G] (index into the case's ``proposals``, -1 for padding).
    """

    num_poses: int
    interval_s: float
    case_index: list[int]
    poses: torch.Tensor
    prev_poses: torch.Tensor | None
    valid: torch.Tensor
    proposal_index: torch.Tensor


def case_proposals(cases: Sequence[dict]) -> list[ProposalGroup]:
    """Group the proposals of ``cases`` by ``(num_poses, interval_length)`` into ``[B, G, P, 3]`` blocks.

    Only cases with at least one proposal of a sampling take part in its group; padding rows repeat the
    group's first proposal of that case and are marked ``valid=False``.
    """
    keys: dict[tuple[int, float], dict[int, list[int]]] = {}
    for c, case in enumerate(cases):
        for j, prop in enumerate(case["proposals"]):
            key = (int(prop["sampling"]["num_poses"]), float(prop["sampling"]["interval_length"]))
            keys.setdefault(key, {}).setdefault(c, []).append(j)
    groups = []
    for (num_poses, interval_s), members in sorted(keys.items()):
        case_index = sorted(members)
        width = max(len(v) for v in members.values())
        poses = torch.zeros(len(case_index), width, num_poses, 3, dtype=_F64)
        prev_list: list[list[list] | None] = []
        valid = torch.zeros(len(case_index), width, dtype=torch.bool)
        index = torch.full((len(case_index), width), -1, dtype=torch.int64)
        for b, c in enumerate(case_index):
            props = members[c]
            for g in range(width):
                j = props[g] if g < len(props) else props[0]
                prop = cases[c]["proposals"][j]
                poses[b, g] = _f64(prop["poses"])
                prev_list.append(prop.get("prev_frame", {}).get("poses"))
                if g < len(props):
                    valid[b, g] = True
                    index[b, g] = j
        prev_poses = None
        if all(p is not None for p in prev_list) and len({len(p) for p in prev_list}) == 1:
            prev_poses = _f64(prev_list).reshape(len(case_index), width, -1, 3)
        groups.append(
            ProposalGroup(
                num_poses=num_poses,
                interval_s=interval_s,
                case_index=case_index,
                poses=poses,
                prev_poses=prev_poses,
                valid=valid,
                proposal_index=index,
            )
        )
    return groups


_V1_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")
_V2_KEYS = (
    "nc",
    "dac",
    "ddc",
    "tlc",
    "ep",
    "ttc",
    "lk",
    "hc",
    "ec",
    "multiplicative_metrics_prod",
    "pdm_score_without_ec",
    "epdms",
)


def _idx(value) -> float:
    return math.nan if value is None else float(value)


def expected_outputs(case: dict) -> dict[str, torch.Tensor]:
    """The official numbers of one case, each as a tensor over its proposals (leading dim = #proposals).

    Keys: ``v1/<metric>``, ``v2/raw/<metric>``, ``v2/human_filtered/<metric>``, ``v1/progress_raw``,
    ``v1/ref_progress_raw``, ``v1/collision_time_idx``, ``v1/ttc_time_idx`` (NaN = none), the same internals
    under ``v2/``, ``v1/ego_areas`` [n, 41, 3] (multiple lanes, non-drivable, oncoming), ``v1/comfort_flags``
    [n, 6], ``sim_states`` [n, 41, 11], ``prev_sim_states`` [n, 41, 11]; the human's and reference's states as
    ``human/sim_states`` [41, 11], ``reference/sim_states`` [41, 11], ``human/v2/<metric>`` scalars.
    """
    props = case["proposals"]
    out: dict[str, torch.Tensor] = {}
    for k in _V1_KEYS:
        out[f"v1/{k}"] = _f64([float(p["v1"][k]) for p in props])
    for mode in ("raw", "human_filtered"):
        for k in _V2_KEYS:
            out[f"v2/{mode}/{k}"] = _f64([float(p["v2"][mode][k]) for p in props])
    for version in ("v1", "v2"):
        internals = [p[version]["internals"] for p in props]
        for k in ("progress_raw", "ref_progress_raw"):
            out[f"{version}/{k}"] = _f64([float(i[k]) for i in internals])
        for k in ("collision_time_idx", "ttc_time_idx"):
            out[f"{version}/{k}"] = _f64([_idx(i[k]) for i in internals])
    areas = [p["v1"]["internals"]["ego_areas"] for p in props]
    out["v1/ego_areas"] = torch.tensor(
        [[a["multiple_lanes"], a["non_drivable_area"], a["oncoming_traffic"]] for a in areas],
        dtype=torch.bool,
    ).transpose(1, 2)
    out["v1/comfort_flags"] = torch.tensor(
        [p["v1"]["internals"]["comfort_flags"] for p in props], dtype=torch.bool
    )
    out["sim_states"] = _f64([p["sim_states"] for p in props])
    out["interp_states"] = _f64([p["interp_states"] for p in props])
    out["prev_sim_states"] = _f64([p["v2"]["prev_sim_states"] for p in props])
    out["reference/sim_states"] = _f64(case["reference"]["sim_states"])
    human = case.get("human")
    if human is not None:
        out["human/sim_states"] = _f64(human["sim_states"])
        for k, v in human.get("v2_scores", {}).items():
            out[f"human/v2/{k}"] = _f64(float(v))
    return out
