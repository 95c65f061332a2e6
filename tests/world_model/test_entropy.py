import math

import pytest
import torch

from explorevla_rl.world_model.entropy import decode_future, entropy_gain, token_entropy

from .conftest import tiny_inputs


def test_uniform_heads_give_log_k(tiny_model):
    for head in (tiny_model.rgb_head, tiny_model.depth_head):
        torch.nn.init.zeros_(head.weight)
        torch.nn.init.zeros_(head.bias)
    image, state, command, traj = tiny_inputs(B=2, G=3)
    h = token_entropy(tiny_model, image, state, command, traj)
    assert h.shape == (2, 3)
    assert torch.allclose(h, torch.full((2, 3), math.log(16)), atol=1e-5)


def test_shared_prefix_equals_independent_forwards(tiny_model):
    image, state, command, traj = tiny_inputs(B=2, G=5)
    batched = token_entropy(tiny_model, image, state, command, traj, candidate_chunk=2)
    single = torch.stack(
        [
            torch.cat(
                [
                    token_entropy(
                        tiny_model,
                        image[b : b + 1],
                        state[b : b + 1],
                        command[b : b + 1],
                        traj[b : b + 1, g : g + 1],
                    )
                    for g in range(5)
                ],
                dim=1,
            )[0]
            for b in range(2)
        ]
    )
    assert torch.allclose(batched, single, atol=1e-5)


def test_restores_training_mode_and_has_no_grad(tiny_model):
    tiny_model.train()
    image, state, command, traj = tiny_inputs()
    h = token_entropy(tiny_model, image, state, command, traj)
    assert tiny_model.training and not h.requires_grad


def test_iterative_mode_is_deterministic_and_bounded(tiny_model):
    image, state, command, traj = tiny_inputs(B=1, G=2)
    a = token_entropy(tiny_model, image, state, command, traj, mode="iterative", steps=3)
    b = token_entropy(tiny_model, image, state, command, traj, mode="iterative", steps=3)
    assert torch.equal(a, b) and (a >= 0).all() and (a <= math.log(16) + 1e-5).all()
    with pytest.raises(ValueError, match="mode must be"):
        token_entropy(tiny_model, image, state, command, traj, mode="cfg")


def test_decode_future_shapes(tiny_model):
    image, state, command, traj = tiny_inputs(B=1, G=2)
    rgb, depth = decode_future(tiny_model, image, state, command, traj, steps=2)
    assert rgb.shape == (1, 2, 3, 16, 32) and depth.shape == (1, 2, 16, 32)
    assert (rgb >= 0).all() and (rgb <= 1).all()


def test_entropy_gain_is_relative_to_the_plan(tiny_model):
    image, state, command, traj = tiny_inputs(B=2, G=3)
    plan, _ = tiny_model.plan(image, state, command)
    cand = torch.cat([plan[:, None], traj], dim=1)  # the plan itself as the first candidate
    gain = entropy_gain(tiny_model, image, state, command, cand)
    assert torch.allclose(gain[:, 0], torch.zeros(2), atol=1e-5)
    h = token_entropy(tiny_model, image, state, command, cand)
    assert torch.allclose(gain, h - h[:, :1], atol=1e-5)


def test_the_automatic_candidate_chunk_bounds_the_logits_and_changes_no_entropy(tiny_model, monkeypatch):
    from explorevla_rl.world_model import entropy as E

    image, state, command, traj = tiny_inputs(B=2, G=5)
    whole = token_entropy(tiny_model, image, state, command, traj, candidate_chunk=5)
    row_bytes = tiny_model.tokens_per_frame * tiny_model.tokenizer.config.codebook_size * 4
    assert E._candidate_chunk(tiny_model, 2, None) >= 5  # tiny logits: every candidate in one chunk
    monkeypatch.setattr(E, "ALLOCATION_CHUNK_BYTES", 2 * 2 * row_bytes)  # two candidates of 2 scenes
    assert E._candidate_chunk(tiny_model, 2, None) == 2
    monkeypatch.setattr(E, "ALLOCATION_CHUNK_BYTES", 1)  # smaller than one row: still one candidate a chunk
    assert E._candidate_chunk(tiny_model, 2, None) == 1
    assert torch.allclose(token_entropy(tiny_model, image, state, command, traj), whole, atol=1e-6)
    with pytest.raises(ValueError, match="candidate_chunk=0 must be >= 1"):
        token_entropy(tiny_model, image, state, command, traj, candidate_chunk=0)
