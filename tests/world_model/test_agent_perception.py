"""AgentPerception: its units, refused inputs, the checkpoint round trip, training on the logged agents."""

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.world import ROAD_TYPES, generate_scene
from explorevla_rl.training.functional import r_squared
from explorevla_rl.training.perception import (
    PerceptionInputs,
    perception_inputs,
    perception_quality,
    train_agent_perception,
)
from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
from explorevla_rl.world_model.checkpoint import load_agent_perception, load_checkpoint, save_agent_perception

HW = (16, 32)
SMALL = AgentPerceptionConfig(image_hw=HW, channels=(8, 8), hidden=16)


def _frames(n=3, hw=HW, frames=2):
    g = torch.Generator().manual_seed(0)
    return (torch.randint(0, 256, (n, frames, 3, *hw), dtype=torch.uint8, generator=g),
            torch.randn(n, schema.STATE_DIM, generator=g))


@pytest.fixture(scope="module")
def scenes():
    return stack_scenes([generate_scene(seed=s, road_type=ROAD_TYPES[s % len(ROAD_TYPES)], image_hw=HW)
                         for s in range(24)])


def test_it_answers_in_the_units_of_the_privileged_features():
    torch.manual_seed(0)
    net = AgentPerception(SMALL)
    image, state = _frames()
    with torch.no_grad():
        net.target_mean.copy_(torch.tensor([40.0, 1.0, 55.0, 0.0, 3.0]))
        net.target_std.copy_(torch.tensor([15.0, 3.0, 8.0, 2.0, 1.5]))
        raw = net.standardized(image, state)
        agents = net(image, state)
    assert agents.shape == (3, len(schema.PRIVILEGED_AGENT_FEATURES))
    torch.testing.assert_close(agents, raw * net.target_std + net.target_mean)


@pytest.mark.parametrize("change, match", [
    (dict(frames=0), "frames must be an int >= 1"),
    (dict(image_hw=(16,)), "image_hw must be two positive ints"),
    (dict(channels=()), "channels must be one or more positive ints"),
    (dict(hidden=0), "hidden must be an int >= 1"),
    (dict(inputs="flow"), r"inputs must be one of \('frames', 'differences'\), got 'flow'"),
])
def test_a_bad_config_is_refused(change, match):
    with pytest.raises(ValueError, match=match):
        AgentPerceptionConfig(**{**SMALL.to_dict(), **change})


def test_frames_and_states_of_another_shape_are_refused_by_name():
    net = AgentPerception(SMALL)
    image, state = _frames()
    with pytest.raises(ValueError, match=r"uint8 frames \[N, T\+1 >= 2, 3, 16, 32\].*got torch.float32"):
        net(image.float(), state)
    with pytest.raises(ValueError, match=r"reads uint8 frames .* got torch.uint8 \(3, 2, 3, 8, 8\)"):
        net(_frames(hw=(8, 8))[0], state)
    with pytest.raises(ValueError, match=r"T\+1 >= 2"):
        net(_frames(frames=1)[0], state)
    with pytest.raises(ValueError, match=r"reads the ego status \[N, 8\] .* for N = 3 frames, got \(3, 5\)"):
        net(image, state[:, :5])


def test_the_checkpoint_gives_back_the_same_network_frozen(tmp_path):
    torch.manual_seed(1)
    net = AgentPerception(SMALL)
    with torch.no_grad():
        net.target_mean.fill_(2.0)
    save_agent_perception(tmp_path / "p", net, extra={"note": "x"})
    loaded = load_agent_perception(tmp_path / "p")
    image, state = _frames()
    torch.testing.assert_close(loaded(image, state), net(image, state).detach())
    assert loaded.config == SMALL and not loaded.training
    assert not any(p.requires_grad for p in loaded.parameters())
    with pytest.raises(ValueError, match="holds a 'agent_perception' checkpoint, expected 'unified_model'"):
        load_checkpoint(tmp_path / "p")
    weights = tmp_path / "p" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="SHA-256 differs"):
        load_agent_perception(tmp_path / "p")


def test_training_learns_the_logged_agents_and_is_reproducible(scenes):
    before = torch.random.get_rng_state()
    net = train_agent_perception(scenes, SMALL, epochs=100, batch_size=8, seed=3)
    assert torch.equal(torch.random.get_rng_state(), before)  # the caller's RNG is left alone
    again = train_agent_perception(scenes, SMALL, epochs=100, batch_size=8, seed=3)
    image, state, agents = perception_inputs(scenes)
    torch.testing.assert_close(net(image, state), again(image, state))
    torch.testing.assert_close(net.target_mean, agents.mean(0))
    quality = perception_quality(net, scenes)
    assert set(quality) == {f"r2_{name}" for name in schema.PRIVILEGED_AGENT_FEATURES}
    assert min(quality.values()) > 0.4  # fitted on these scenes (100 passes): well above the mean's 0
    assert not net.training and not any(p.requires_grad for p in net.parameters())


def test_training_refuses_what_it_cannot_learn_from(scenes):
    with pytest.raises(ValueError, match="epochs=0 and batch_size=8 must both be >= 1"):
        train_agent_perception(scenes, SMALL, epochs=0, batch_size=8)
    with pytest.raises(ValueError, match="learning_rate=0 must be > 0"):
        train_agent_perception(scenes, SMALL, learning_rate=0)
    with pytest.raises(ValueError, match="needs two or more scenes, got 1"):
        train_agent_perception(scenes[:1], SMALL)


def test_r_squared_against_hand_computed_values():
    target = torch.tensor([[1.0, 2.0], [3.0, 2.0], [5.0, 2.0]])
    predicted = torch.tensor([[1.0, 0.0], [2.0, 0.0], [4.0, 0.0]])
    r2 = r_squared(predicted, target)
    assert r2[0].item() == pytest.approx(1 - (0 + 1 + 1) / 3 / (8 / 3))  # 0.625
    assert torch.isnan(r2[1])  # a constant target has no variance to explain
    assert r_squared(target, target)[0].item() == 1.0
    with pytest.raises(ValueError, match=r"predicted \(3,\) and target \(3, 2\) must both be \[N, F\]"):
        r_squared(predicted[:, 0], target)


def test_differences_are_the_stacked_frames_linearly_reparametrized():
    # conv(current, current - previous) with weights (C, D) equals conv(previous, current) with weights
    # (-D, C + D): the two inputs span the same functions, only the optimisation differs
    torch.manual_seed(2)
    stacked = AgentPerception(AgentPerceptionConfig(**{**SMALL.to_dict(), "inputs": "frames"}))
    diff = AgentPerception(SMALL)
    diff.load_state_dict(stacked.state_dict())
    with torch.no_grad():
        w = stacked.conv[0].weight  # [out, 6, k, k]: previous frame's 3 channels, then the current one's
        diff.conv[0].weight.copy_(torch.cat([w[:, :3] + w[:, 3:], -w[:, :3]], dim=1))
    image, state = _frames()
    with torch.no_grad():
        torch.testing.assert_close(diff(image, state), stacked(image, state), atol=1e-4, rtol=1e-4)
        # and a differences network sees what changed between the frames
        still = image.clone()
        still[:, 0] = still[:, 1]
        assert not torch.allclose(diff(still, state), diff(image, state))


def test_the_default_config_reads_every_frame_held_and_frames_with_a_config_is_refused(scenes):
    image, state, agents = perception_inputs(scenes)
    longer = PerceptionInputs(torch.cat([image, image], dim=1), state, agents)  # [N, 4, 3, H, W]
    net = train_agent_perception(longer, epochs=1, batch_size=8)
    assert net.config.frames == 4 and net.config.inputs == "differences" and net.config.image_hw == HW
    two = train_agent_perception(longer, epochs=1, batch_size=8, frames=2, inputs="frames")
    assert (two.config.frames, two.config.inputs) == (2, "frames")
    with pytest.raises(ValueError, match=r"frames=3 and inputs=None are for the default config; .*frames=2"):
        train_agent_perception(longer, SMALL, frames=3)


def test_perception_inputs_join_only_alike_frames():
    a = PerceptionInputs(*_frames(n=2), torch.zeros(2, 5))
    b = PerceptionInputs(*_frames(n=3), torch.ones(3, 5))
    joined = PerceptionInputs.cat([a, b])
    assert joined.image.shape[0] == 5 and torch.equal(joined.agents[2:], torch.ones(3, 5))
    c = PerceptionInputs(*_frames(n=1, frames=4), torch.zeros(1, 5))
    with pytest.raises(ValueError, match=r"the scenes of more have frames \(4, 3, 16, 32\) .*those of own "
                                         r"\(2, 3, 16, 32\): generate .* --past-frames"):
        PerceptionInputs.cat([a, c], sources=["own", "more"])
    with pytest.raises(ValueError, match="no perception inputs to join"):
        PerceptionInputs.cat([])


def test_a_checkpoint_from_before_the_inputs_choice_reads_stacked_frames(tmp_path):
    import json

    torch.manual_seed(4)
    old = AgentPerception(AgentPerceptionConfig(**{**SMALL.to_dict(), "inputs": "frames"}))
    save_agent_perception(tmp_path / "p", old)
    config = tmp_path / "p" / "config.json"
    meta = json.loads(config.read_text())
    del meta["perception"]["inputs"]  # as round 6 wrote it
    config.write_text(json.dumps(meta))
    loaded = load_agent_perception(tmp_path / "p")
    assert loaded.config.inputs == "frames"
    image, state = _frames()
    torch.testing.assert_close(loaded(image, state), old(image, state).detach())
