"""A model built with ``ModelConfig.privileged_agents`` reads the privileged agent features; others do not."""

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.policies import apply_lora, make_trajectory_actor
from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.data import tokenize_arrays
from explorevla_rl.world_model.model import UnifiedModel
from tests.world_model.conftest import tiny_arrays

HW = (16, 32)


def _model(privileged: bool) -> UnifiedModel:
    torch.manual_seed(0)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=HW, codebook_size=16), dim=32, num_layers=1,
                      num_heads=2, privileged_agents=privileged)
    return UnifiedModel(cfg).eval()


def _obs(agent_distance_m: float) -> TensorDict:
    s = Scene.blank(num_agents=1, image_hw=HW)
    s.agent_present[:] = True
    s.agent_pose[0, :, 0] = agent_distance_m
    return scene_observation(stack_scenes([s, s.clone()]))


def test_the_config_widens_the_model_input_and_survives_a_checkpoint_round_trip():
    cfg = ModelConfig(privileged_agents=True)
    assert cfg.input_state_dim == schema.STATE_DIM + schema.PRIVILEGED_AGENTS_DIM
    assert ModelConfig().input_state_dim == schema.STATE_DIM
    assert ModelConfig(**cfg.to_dict()) == cfg
    old = {k: v for k, v in ModelConfig().to_dict().items() if k != "privileged_agents"}  # older checkpoints
    assert ModelConfig(**old).privileged_agents is False
    with pytest.raises(ValueError, match="privileged_agents must be True or False"):
        ModelConfig(privileged_agents="yes")


def test_the_actor_of_a_privileged_model_reads_the_agents_and_the_plan_depends_on_them():
    actor = make_trajectory_actor(_model(True), deterministic=True)
    assert schema.PRIVILEGED_AGENTS_KEY in actor.in_keys
    near, far = actor(_obs(8.0))[schema.ACTION_KEY], actor(_obs(50.0))[schema.ACTION_KEY]
    assert not torch.allclose(near, far)  # same frames and ego status: only the agent features differ


def test_a_camera_only_model_ignores_the_agents():
    actor = make_trajectory_actor(_model(False), deterministic=True)
    assert schema.PRIVILEGED_AGENTS_KEY not in actor.in_keys
    torch.testing.assert_close(actor(_obs(8.0))[schema.ACTION_KEY], actor(_obs(50.0))[schema.ACTION_KEY])


def test_the_lora_wrapped_model_is_still_recognised():
    assert schema.reads_privileged_agents(apply_lora(_model(True), rank=2))
    assert not schema.reads_privileged_agents(apply_lora(_model(False), rank=2))


def test_an_observation_without_the_agents_is_refused_naming_the_key():
    actor = make_trajectory_actor(_model(True))
    obs = _obs(8.0).exclude(schema.PRIVILEGED_AGENTS_KEY)
    with pytest.raises(KeyError, match="privileged_agents"):
        actor(obs)


def test_a_direct_call_with_the_ego_status_alone_names_the_width_it_needs():
    model = _model(True)
    obs = _obs(8.0)
    expected = r"'state' has shape \(2, 8\), expected \(2, 13\).*PRIVILEGED_AGENTS_KEY"
    with pytest.raises(ValueError, match=expected):
        model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])


def test_stage_one_tokens_carry_the_agents_after_the_ego_status():
    model = _model(True)
    arrays = tiny_arrays(4)
    arrays = dataclasses.replace(arrays, privileged_agents=torch.arange(20.0).view(4, 5))
    tokens = tokenize_arrays(model.tokenizer, arrays, privileged_agents=True)
    assert tokens.state.shape == (4, schema.STATE_DIM + schema.PRIVILEGED_AGENTS_DIM)
    torch.testing.assert_close(tokens.state[:, :schema.STATE_DIM], arrays.state)
    torch.testing.assert_close(tokens.state[:, schema.STATE_DIM:], arrays.privileged_agents)
    assert tokenize_arrays(model.tokenizer, arrays).state.shape == (4, schema.STATE_DIM)
