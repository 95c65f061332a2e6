"""LoRA through peft: trainable set, reference = adapters off, save/load, merge, bad targets."""

import copy

import pytest
import torch
from peft.tuners.lora import LoraLayer
from torch import nn

from explorevla_rl import defaults, schema
from explorevla_rl.policies import (
    adapters_disabled,
    apply_lora,
    has_adapters,
    load_adapters,
    make_trajectory_actor,
    merge_adapters,
    save_adapters,
    trainable_parameters,
)

from ._tiny import TinyPlanner, tiny_observation


def _plan(model, obs):
    return model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])


def _train_step(model, obs, *, lr=0.05):
    opt = torch.optim.SGD(trainable_parameters(model), lr=lr)
    loc, log_std = _plan(model, obs)
    (loc.pow(2).mean() + log_std.mean() - loc.sum() * 0.1).backward()
    opt.step()
    opt.zero_grad()


def test_defaults_and_trainable_set():
    model = apply_lora(TinyPlanner())
    layer = model.blocks[0].q_proj
    assert isinstance(layer, LoraLayer)
    assert layer.r["default"] == defaults.LORA_RANK and layer.lora_alpha["default"] == defaults.LORA_ALPHA
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    assert names and all(".lora_" in n or n.startswith("trajectory_head.modules_to_save.") for n in names)
    head = "trajectory_head.modules_to_save.default."
    assert {head + "weight", head + "bias"} <= names
    assert sum(".lora_A." in n for n in names) == 2 * 6  # 2 blocks x 6 targets
    frozen = apply_lora(TinyPlanner(), rank=4, train_head=False)
    assert all(".lora_" in n for n, p in frozen.named_parameters() if p.requires_grad)


def test_gradients_only_on_adapters_and_head():
    model = apply_lora(TinyPlanner(), rank=4)
    actor = make_trajectory_actor(model)
    td = actor(tiny_observation(4))
    actor.get_dist(td).log_prob(td["action"]).sum().backward()
    for name, p in model.named_parameters():
        if p.requires_grad:
            assert p.grad is not None, name
        else:
            assert p.grad is None, name
    assert model.trajectory_head.modules_to_save["default"].weight.grad.abs().sum() > 0
    assert model.blocks[1].fc2.lora_B["default"].weight.grad.abs().sum() > 0


def test_reference_is_base_model_before_and_after_update():
    base = TinyPlanner()
    original = copy.deepcopy(base)  # test-only copy to compare against
    model = apply_lora(base, rank=4)
    obs = tiny_observation(5)
    ref_loc, ref_log_std = _plan(original, obs)
    with adapters_disabled(model):
        loc, log_std = _plan(model, obs)
    assert torch.equal(loc, ref_loc) and torch.equal(log_std, ref_log_std)
    assert torch.equal(_plan(model, obs)[0], ref_loc)  # B = 0: the adapted model starts equal
    requires = [p.requires_grad for p in model.parameters()]
    _train_step(model, obs)
    assert [p.requires_grad for p in model.parameters()] == requires
    with adapters_disabled(model):
        loc_after, _ = _plan(model, obs)
        assert not any(p.requires_grad for p in model.parameters())
    assert [p.requires_grad for p in model.parameters()] == requires  # restored on exit
    assert torch.equal(loc_after, ref_loc)
    assert not torch.allclose(_plan(model, obs)[0], ref_loc)


def test_adapters_disabled_nests_and_needs_adapters():
    model = apply_lora(TinyPlanner(), rank=2)
    _train_step(model, tiny_observation(3))
    obs = tiny_observation(3)
    with adapters_disabled(model):
        with adapters_disabled(model):
            pass
        inner = _plan(model, obs)[0]
    with adapters_disabled(model):
        assert torch.equal(_plan(model, obs)[0], inner)
    assert not torch.equal(_plan(model, obs)[0], inner)
    with pytest.raises(ValueError, match="no LoRA adapters"), adapters_disabled(TinyPlanner()):
        pass


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(3)
    model = apply_lora(TinyPlanner(), rank=4)
    obs = tiny_observation(4)
    _train_step(model, obs)
    folder = save_adapters(model, tmp_path / "adapters")
    assert sorted(p.name for p in folder.iterdir()) == ["adapter_config.json", "adapter_model.safetensors"]
    torch.manual_seed(3)
    fresh = TinyPlanner()  # same base weights, no adapters
    load_adapters(fresh, folder)
    assert has_adapters(fresh)
    for a, b in zip(_plan(model, obs), _plan(fresh, obs)):
        assert torch.equal(a, b)
    with adapters_disabled(fresh), adapters_disabled(model):
        assert torch.equal(_plan(fresh, obs)[0], _plan(model, obs)[0])
    # loading into a model that already has adapters overwrites them
    torch.manual_seed(3)
    again = apply_lora(TinyPlanner(), rank=4)
    load_adapters(again, folder)
    assert torch.equal(_plan(again, obs)[0], _plan(model, obs)[0])
    assert {n for n, p in fresh.named_parameters() if p.requires_grad} == \
        {n for n, p in model.named_parameters() if p.requires_grad}


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"adapter_model\.safetensors"):
        load_adapters(TinyPlanner(), tmp_path)
    folder = save_adapters(apply_lora(TinyPlanner(), rank=4), tmp_path / "a")
    with pytest.raises(ValueError, match="does not fit"):
        load_adapters(apply_lora(TinyPlanner(), rank=4, target_modules=["q_proj"]), folder)


def test_merge_matches_adapted_model():
    model = apply_lora(TinyPlanner(), rank=4)
    obs = tiny_observation(4)
    _train_step(model, obs)
    before = _plan(model, obs)
    merged = merge_adapters(model)
    assert merged is model and not has_adapters(model) and not hasattr(model, "peft_config")
    assert type(model.blocks[0].q_proj) is nn.Linear and type(model.trajectory_head) is nn.Linear
    for a, b in zip(before, _plan(model, obs)):
        assert torch.allclose(a, b, atol=1e-5)
    assert apply_lora(model, rank=2) is model  # a merged model can be adapted again


def test_targets_defaults_and_errors():
    class NoList(nn.Module):
        def __init__(self):
            super().__init__()
            self.blocks = nn.ModuleList([nn.ModuleDict({"proj": nn.Linear(4, 4)}) for _ in range(2)])
            self.trajectory_head = nn.Linear(4, 2)

    model = apply_lora(NoList(), rank=2)  # default: the Linear layers inside the ModuleList, not the head
    assert isinstance(model.blocks[1]["proj"], LoraLayer) and not isinstance(model.trajectory_head, LoraLayer)
    with pytest.raises(ValueError, match=r"LoRA target 'nope' matches no module.*q_proj"):
        apply_lora(TinyPlanner(), target_modules=["q_proj", "nope"])
    with pytest.raises(ValueError, match="regex"):
        apply_lora(TinyPlanner(), target_modules=r"blocks\.9\..*")
    one = apply_lora(TinyPlanner(), target_modules=r"blocks\.0\.q_proj")
    assert isinstance(one.blocks[0].q_proj, LoraLayer) and not isinstance(one.blocks[1].q_proj, LoraLayer)
    with pytest.raises(ValueError, match="already has LoRA adapters"):
        apply_lora(apply_lora(TinyPlanner(), rank=2))
    with pytest.raises(ValueError, match="train_head=True"):
        apply_lora(nn.Sequential(nn.ModuleList([nn.Linear(2, 2)])))
    with pytest.raises(ValueError, match="head module 'missing'"):
        apply_lora(TinyPlanner(), head_modules=["missing"])
