"""One closed-loop scenario: the world of a synthetic scene, long enough for a whole episode.

A `Scenario` holds numpy arrays (float64) of one scenario: the road and its lanes, the agents' plans
and their logged (non-reactive) replay, the lights' phases and the world's expert.
`sim.builder.build_scenario` makes one from a seed; `sim.world.ClosedLoopWorld` batches them into
torch tensors.

Example:
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> sc = build_scenario(seed=3, road_type="straight", duration_s=4.0)
    >>> isinstance(sc, Scenario), sc.num_frames == horizon_frames(4.0)
    (True, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scenes.synthetic.planner import IDMParams
from explorevla_rl.scenes.synthetic.roads import RoadMap

__all__ = ["DT_S", "PLAN_HORIZON_S", "Scenario", "horizon_frames"]

DT_S = schema.CONTEXT_INTERVAL_S  # the world's clock: 10 Hz
PLAN_HORIZON_S = 5.0  # the log runs this far past the episode (a planner's lookahead at its last step)


def horizon_frames(duration_s: float) -> int:
    """Frames of 0.1 s the log covers: the episode plus `PLAN_HORIZON_S`, both ends included."""
    return round((duration_s + PLAN_HORIZON_S) / DT_S) + 1


@dataclass
class Scenario:
    """A scenario's world, global frame (float64) unless said otherwise; frames at 10 Hz from t0.

    ``road`` (road frame) and ``placement`` (road frame -> global ``(x, y, theta)``) are what the
    world's planner reads. Movers are the vehicles and cyclists that reactive agents simulate along their
    ``mover_path_*`` (dense polylines); the others replay the log. ``agent_*`` is the log, ``mover_plan_*``
    the movers' plans (the log before they reacted to the expert).

    Shapes:
        ego_* [4, ...]: the logged ego history (t0 - 1.5 s ... t0); agent_pose [A, T, 3] (box centres),
        agent_velocity_mps [A, T, 2], agent_present [A, T], agent_size_m [A, 3], agent_class [A];
        polygons: list of rings [V, 2] with polygon_layer / polygon_on_route [Q]; light_polygon_index,
        light_group [L], light_red [L, T]; route_xy [C, 2], route_heading_rad / route_s_m [C];
        mover_index [M] (rows of the agent arrays), mover_path_xy [M] list of [Lp, 2], mover_path_heading_rad,
        mover_path_s_m lists of [Lp], mover_s_m / mover_speed_mps / mover_lateral_m [M, T] (the plans along
        the paths), mover_plan_pose [M, T, 3], mover_plan_velocity_mps [M, T, 2], mover_plan_present [M, T],
        mover_stop_s_m [M] (NaN: no light), mover_light_group [M] (-1: none); expert_s_m / expert_v_mps [T]

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> sc = build_scenario(seed=0, road_type="intersection", duration_s=2.0)
        >>> sc.light_red.shape[1] == sc.num_frames, sc.road_type
        (True, 'intersection')
    """

    token: str
    seed: int
    road_type: str
    split: str
    log_name: str
    duration_s: float
    t0_us: int
    placement: np.ndarray
    road: RoadMap
    scene: Scene
    expert_params: IDMParams
    ego_pose: np.ndarray
    ego_velocity_mps: np.ndarray
    ego_acceleration_mps2: np.ndarray
    ego_steering_rad: np.ndarray
    ego_time_us: np.ndarray
    polygons: list[np.ndarray]
    polygon_layer: np.ndarray
    polygon_on_route: np.ndarray
    light_polygon_index: np.ndarray
    light_group: np.ndarray
    light_red: np.ndarray
    ego_stop: tuple[float, int] | None
    route_xy: np.ndarray
    route_heading_rad: np.ndarray
    route_s_m: np.ndarray
    ego_s0_m: float
    speed_limit_mps: float
    agent_class: np.ndarray
    agent_size_m: np.ndarray
    agent_pose: np.ndarray
    agent_velocity_mps: np.ndarray
    agent_present: np.ndarray
    agent_roles: list[str]
    mover_index: np.ndarray
    mover_path_xy: list[np.ndarray]
    mover_path_heading_rad: list[np.ndarray]
    mover_path_s_m: list[np.ndarray]
    mover_s_m: np.ndarray
    mover_speed_mps: np.ndarray
    mover_lateral_m: np.ndarray
    mover_plan_pose: np.ndarray
    mover_plan_velocity_mps: np.ndarray
    mover_plan_present: np.ndarray
    mover_stop_s_m: np.ndarray
    mover_light_group: np.ndarray
    expert_s_m: np.ndarray
    expert_v_mps: np.ndarray
    expert_pose: np.ndarray
    route_length_m: float
    index: int = -1
    info: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.agent_pose.shape[1])

    @property
    def num_agents(self) -> int:
        return int(self.agent_pose.shape[0])

    @property
    def command(self) -> int:
        return int(self.scene.command)
