"""The policy pieces on the real unified model (tiny config)."""

import copy

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl import schema
from explorevla_rl.losses import GRPOLoss
from explorevla_rl.policies import (
    adapters_disabled,
    apply_lora,
    load_adapters,
    make_trajectory_actor,
    merge_adapters,
    save_adapters,
    trainable_parameters,
)
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel

HW = (16, 32)


def _model(seed=0):
    torch.manual_seed(seed)
    tokenizer = TokenizerConfig(image_hw=HW, codebook_size=16)
    cfg = ModelConfig(tokenizer=tokenizer, dim=32, num_layers=2, num_heads=2)
    return UnifiedModel(cfg)


def _obs(n=4):
    g = torch.Generator().manual_seed(1)
    return TensorDict({
        schema.IMAGE_KEY: torch.randint(0, 256, (n, 2, 3, *HW), dtype=torch.uint8, generator=g),
        schema.STATE_KEY: torch.randn(n, schema.STATE_DIM, generator=g),
        schema.COMMAND_KEY: torch.randint(0, 4, (n,), generator=g),
    }, batch_size=[n])


def _grpo_steps(loss, td, steps=2):
    opt = torch.optim.Adam(trainable_parameters(loss.actor_network), lr=1e-2)
    for _ in range(steps):
        out = loss(td)
        (out["loss_objective"] + out["loss_kl"]).backward()
        opt.step()
        opt.zero_grad()


def test_lora_on_unified_model_targets_blocks_and_head():
    model = apply_lora(_model(), rank=4)
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained and all(n.startswith(("blocks.", "traj_head.modules_to_save.")) for n in trained)
    assert not any(n.startswith("tokenizer.") for n in trained)


def test_grpo_on_unified_model_ratio_one_then_reference_fixed():
    base = _model()
    original = make_trajectory_actor(copy.deepcopy(base).eval())
    model = apply_lora(base, rank=4).eval()
    actor = make_trajectory_actor(model)
    td = actor(_obs())
    td["advantage"] = torch.tensor([1.0, -1.0, 0.5, -0.5])
    loss = GRPOLoss(actor, kl_coef=0.1)
    out = loss(td)
    assert float(out["ratio_mean"]) == 1.0 and float(out["kl_ref"]) == 0.0
    base_lp = original.get_dist(td.clone()).log_prob(td["action"])
    assert torch.equal(loss.reference_log_prob(td), base_lp)
    _grpo_steps(loss, td)
    assert torch.equal(loss.reference_log_prob(td), base_lp)
    assert float(loss(td)["kl_ref"]) > 0
    with adapters_disabled(model):
        loc_ref, _ = model.plan(td[schema.IMAGE_KEY], td[schema.STATE_KEY], td[schema.COMMAND_KEY])
    assert torch.equal(loc_ref, original.get_dist(td.clone()).mean)


def test_unified_save_load_merge(tmp_path):
    model = apply_lora(_model(), rank=4).eval()
    actor = make_trajectory_actor(model, deterministic=True)
    td = make_trajectory_actor(model)(_obs())
    td["advantage"] = torch.tensor([1.0, -1.0, 0.5, -0.5])
    _grpo_steps(GRPOLoss(actor, kl_coef=0.0), td)
    trained = actor(_obs())["action"]
    folder = save_adapters(model, tmp_path / "adapters")
    fresh = load_adapters(_model(), folder).eval()
    assert torch.equal(make_trajectory_actor(fresh, deterministic=True)(_obs())["action"], trained)
    merge_adapters(fresh)
    merged = make_trajectory_actor(fresh, deterministic=True)(_obs())["action"]
    assert torch.allclose(merged, trained, atol=1e-4)
    with pytest.raises(ValueError, match="no LoRA adapters"), adapters_disabled(fresh):
        pass
