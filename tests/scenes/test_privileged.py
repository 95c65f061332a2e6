"""Privileged agent features: hand-computed values, the corridor, empty slots and the errors."""

import math

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.privileged import (
    CORRIDOR_HALF_WIDTH_M,
    CORRIDOR_LENGTH_M,
    agent_feature_names,
    agent_features,
)
from explorevla_rl.scenes.scene import Scene, stack_scenes


def _scene(agents_xy, agents_v=None, *, ego_xyh=(0.0, 0.0, 0.0), ego_speed_mps=0.0):
    """One scene with agents at global ``agents_xy`` (present at t0), the ego at ``ego_xyh``."""
    s = Scene.blank(num_agents=len(agents_xy))
    s.agent_present[:] = True
    for i, (x, y) in enumerate(agents_xy):
        s.agent_pose[i, :, 0], s.agent_pose[i, :, 1] = x, y
        if agents_v is not None:
            s.agent_velocity_mps[i, :, 0], s.agent_velocity_mps[i, :, 1] = agents_v[i]
    s.ego_pose[-1] = torch.tensor(ego_xyh, dtype=torch.float64)
    s.ego_velocity_mps[-1, 0] = ego_speed_mps
    return s


def test_nearest_corridor_agents_in_the_rotated_ego_frame():
    # the ego at (100, 50) heading north (+y): "ahead" is +y globally, "left" is -x
    ego = (100.0, 50.0, math.pi / 2)
    agents = [(100.5, 80.0),   # 30 m ahead, 0.5 m right of the axis: in the corridor
              (101.0, 60.0),   # 10 m ahead, 1 m right: the nearest
              (95.0, 60.0),    # 10 m ahead but 5 m left: outside the corridor
              (100.0, 40.0)]   # behind the ego: outside
    velocity = [(0.0, 2.0), (0.0, 9.0), (0.0, 0.0), (0.0, 0.0)]  # north at 2 and 9 m/s
    out = agent_features(stack_scenes([_scene(agents, velocity, ego_xyh=ego, ego_speed_mps=10.0)]))
    assert out.dtype == torch.float32 and out.shape == (1, schema.PRIVILEGED_AGENTS_DIM)
    # slots: 10 m closing at 10 - 9 = 1 m/s, then 30 m closing at 8 m/s; 3 agents within 30 m (the one
    # 30 m ahead and 0.5 m aside is 30.004 m away)
    torch.testing.assert_close(out[0], torch.tensor([10.0, 1.0, 30.0, 8.0, 3.0]), atol=1e-4, rtol=0)


def test_empty_slots_read_the_corridor_length_and_no_closing_speed():
    lone = _scene([(0.0, CORRIDOR_HALF_WIDTH_M + 0.5)], ego_speed_mps=5.0)  # beside the ego, not ahead
    none = Scene.blank(num_agents=0)
    out = agent_features(stack_scenes([lone, none]))
    expected_empty = [CORRIDOR_LENGTH_M, 0.0, CORRIDOR_LENGTH_M, 0.0]
    assert out[0].tolist() == [*expected_empty, 1.0]  # one agent within 30 m, none ahead
    assert out[1].tolist() == [*expected_empty, 0.0]


def test_absent_and_padding_agents_are_ignored():
    s = _scene([(10.0, 0.0), (20.0, 0.0)])
    s.agent_present[0, 0] = False  # not there at t0 (it appears later)
    s.agent_valid[1] = False  # padding of a batch
    assert agent_features(stack_scenes([s]))[0, 0] == CORRIDOR_LENGTH_M


def test_the_names_follow_the_columns_and_match_the_schema():
    assert agent_feature_names(schema.PRIVILEGED_NEAREST) == schema.PRIVILEGED_AGENT_FEATURES
    wide = agent_features(stack_scenes([_scene([(5.0, 0.0)])]), nearest=3)  # more slots than agents
    assert wide.shape[1] == len(agent_feature_names(3))
    assert wide[0].tolist() == [5.0, 0.0, CORRIDOR_LENGTH_M, 0.0, CORRIDOR_LENGTH_M, 0.0, 1.0]


def test_bad_input_is_refused_with_what_to_do():
    with pytest.raises(ValueError, match="nearest=0 must be >= 1"):
        agent_features(stack_scenes([_scene([(5.0, 0.0)])]), nearest=0)
    with pytest.raises(ValueError, match=r"batch of scenes.*stack_scenes"):
        agent_features(_scene([(5.0, 0.0)]))
