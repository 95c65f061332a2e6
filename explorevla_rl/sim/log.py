"""The non-reactive log of a scenario: its agents driven by the reactive model around the world's expert.

In a real log the other drivers saw the logged driver: they yielded to it at merges and intersections and
queued behind whoever yielded. A synthetic scenario's plans know nothing of the ego after the logged 5 s,
so `react_to_expert` runs the reactive agent model (`sim.agents.step_reactive`) over the whole horizon with
the world's expert (`Scenario.expert_pose`, its speed) as the ego. What comes out is the log that
non-reactive agents replay; reactive agents start from the same plans and react to the policy instead.
Movers that never had to brake keep their plan's numbers exactly.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> sc = build_scenario(seed=7, road_type="merge", duration_s=3.0)  # react_to_expert already applied
    >>> rows = sc.mover_index
    >>> bool(np.array_equal(sc.agent_pose[rows, 0], sc.mover_plan_pose[:, 0]))  # both start alike
    True
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from explorevla_rl.scoring.simulation import StateIndex
from explorevla_rl.sim import agents as agent_model
from explorevla_rl.sim.batch import collate_scenarios
from explorevla_rl.sim.scenario import Scenario

__all__ = ["react_to_expert"]


def react_to_expert(sc: Scenario) -> Scenario:
    """``sc`` with its movers' log replaced by the reactive model's run around the expert (a new Scenario)."""
    if len(sc.mover_index) == 0:
        return sc
    batch = collate_scenarios([sc])
    scn = torch.zeros(1, dtype=torch.int64)
    T = sc.num_frames
    ego = torch.zeros(T, len(StateIndex), dtype=torch.float64)
    ego[:, :3] = torch.from_numpy(sc.expert_pose)
    ego[:, StateIndex.VELOCITY_X] = torch.from_numpy(sc.expert_v_mps)
    state = agent_model.initial_state(batch, scn)
    M = len(sc.mover_index)
    pose = np.array(sc.mover_plan_pose)
    velocity = np.array(sc.mover_plan_velocity_mps)
    present = np.array(sc.mover_plan_present)
    for k in range(T - 1):
        frame = torch.tensor([k])
        boxes = agent_model.agents_at(batch, scn, frame, state)
        state = agent_model.step_reactive(batch, scn, frame, state, boxes, ego[k : k + 1])
        m_pose, m_vel, m_present = agent_model.mover_boxes(batch, scn, frame + 1, state)
        pose[:, k + 1] = m_pose[0, :M].numpy()
        velocity[:, k + 1] = m_vel[0, :M].numpy()
        present[:, k + 1] = m_present[0, :M].numpy()
    agent_pose, agent_velocity, agent_present = (
        np.array(x) for x in (sc.agent_pose, sc.agent_velocity_mps, sc.agent_present)
    )
    agent_pose[sc.mover_index] = pose
    agent_velocity[sc.mover_index] = velocity
    agent_present[sc.mover_index] = present
    return dataclasses.replace(
        sc,
        agent_pose=agent_pose,
        agent_velocity_mps=agent_velocity,
        agent_present=agent_present,
        info=dict(sc.info),
    )
