"""The Hugging Face (Phi) backbone: local loading, shapes, prefix sharing, LoRA + GRPO, checkpoint layouts."""

import json
import os

import pytest
import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from transformers import AutoTokenizer, PhiConfig, PhiForCausalLM, PreTrainedTokenizerFast

from explorevla_rl import schema
from explorevla_rl.losses import GRPOLoss
from explorevla_rl.policies import adapters_disabled, apply_lora, make_trajectory_actor, trainable_parameters
from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.checkpoint import save_tokenizer
from explorevla_rl.world_model.config import TokenizerConfig
from explorevla_rl.world_model.entropy import token_entropy
from explorevla_rl.world_model.hf_backbone import BackboneConfig, HFUnifiedModel, tokenize_commands
from explorevla_rl.world_model.hf_loading import (
    SHOWO_NUM_NEW_SPECIAL_TOKENS,
    backbone_from_showo,
    load_backbone,
    load_causal_lm,
    load_image_tokenizer,
    load_showo_checkpoint,
    save_backbone,
)
from explorevla_rl.world_model.tokenizer import ImageTokenizer

from .conftest import tiny_inputs

WORDS = ["[PAD]", "[UNK]", "[BOS]", "turn", "left", "right", "go", "straight", "follow", "the", "road"]
TEXT_VOCAB = 16  # text ids; then Show-o's 10 new tokens, then K codes, then the mask token
K = 16
VOCAB = TEXT_VOCAB + SHOWO_NUM_NEW_SPECIAL_TOKENS + K + 1


def _phi_config(vocab_size: int = VOCAB, **kw) -> PhiConfig:
    values = dict(
        vocab_size=vocab_size,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=256,
        pad_token_id=0,
        bos_token_id=2,
        eos_token_id=2,
    )
    values.update(kw)
    return PhiConfig(**values)


def _tokenizer() -> ImageTokenizer:
    cfg = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=K, base_channels=8, max_channels=16)
    return ImageTokenizer(cfg).eval()


@pytest.fixture
def text_tokenizer(tmp_path):
    from tokenizers import Tokenizer, models, pre_tokenizers

    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]", bos_token="[BOS]"
    )
    fast.save_pretrained(tmp_path / "text_tokenizer")
    return AutoTokenizer.from_pretrained(str(tmp_path / "text_tokenizer"), local_files_only=True)


@pytest.fixture
def phi_dir(tmp_path):
    torch.manual_seed(0)
    PhiForCausalLM(_phi_config()).save_pretrained(tmp_path / "phi")
    return tmp_path / "phi"


def _model(lm, text_tokenizer, **kw) -> HFUnifiedModel:
    cfg = BackboneConfig(
        rgb_code_offset=TEXT_VOCAB + SHOWO_NUM_NEW_SPECIAL_TOKENS,
        mask_token_id=VOCAB - 1,
        command_token_ids=tokenize_commands(text_tokenizer, bos_token_id=2),
        text_len=4,
        **kw,
    )
    torch.manual_seed(1)
    return HFUnifiedModel(lm, config=cfg, tokenizer=_tokenizer()).eval()


@pytest.fixture
def model(phi_dir, text_tokenizer) -> HFUnifiedModel:
    return _model(load_causal_lm(phi_dir), text_tokenizer)


def test_loads_from_a_local_folder_offline(phi_dir):
    from huggingface_hub import constants

    assert os.environ["HF_HUB_OFFLINE"] == "1" and constants.HF_HUB_OFFLINE
    torch.manual_seed(0)
    expected = PhiForCausalLM(_phi_config()).state_dict()
    lm = load_causal_lm(phi_dir)
    assert lm.config._attn_implementation == "sdpa"
    for k, v in lm.state_dict().items():
        assert torch.equal(v, expected[k]), k
    with pytest.raises(FileNotFoundError, match="not a local folder"):
        load_causal_lm("microsoft/phi-1_5")


def test_commands_come_from_the_local_text_tokenizer(model, text_tokenizer):
    ids = model.command_tokens[int(schema.Command.LEFT)].tolist()
    assert ids == [2, WORDS.index("turn"), WORDS.index("left"), 0]
    assert model.command_padding[int(schema.Command.LEFT)].tolist() == [False, False, False, True]


def test_plan_and_future_logits_shapes(model):
    image, state, command, traj = tiny_inputs(B=2, G=3)
    loc, log_std = model.plan(image, state, command)
    assert loc.shape == log_std.shape == (2, 8, 3)
    rgb, depth = model.future_logits(image, state, command, traj)
    assert rgb.shape == depth.shape == (2, 3, 8, K)  # M = 2 x 4 tokens at downsample 8
    assert model.lora_target_modules() == ["q_proj", "k_proj", "v_proj", "dense", "fc1", "fc2"]
    with pytest.raises(ValueError, match="trajectories"):
        model.future_logits(image, state, command, traj[:, :, :5])
    with pytest.raises(ValueError, match="command"):
        model.plan(image, state, torch.tensor([0, 7]))


def test_prefix_shared_logits_and_entropy_equal_independent_forwards(model):
    image, state, command, traj = tiny_inputs(B=2, G=3)
    rgb, depth = model.future_logits(image, state, command, traj)
    entropy = token_entropy(model, image, state, command, traj)  # [B, G], one prefix per scene
    codes = model.frame_codes(image)
    for b in range(2):
        for g in range(3):
            ref_rgb, ref_depth = model.full_sequence_logits(
                codes[b : b + 1], state[b : b + 1], command[b : b + 1], traj[b, g][None]
            )
            torch.testing.assert_close(rgb[b, g], ref_rgb[0], atol=1e-5, rtol=1e-5)
            torch.testing.assert_close(depth[b, g], ref_depth[0], atol=1e-5, rtol=1e-5)
            ref = torch.cat([WF.categorical_entropy(ref_rgb[0]), WF.categorical_entropy(ref_depth[0])]).mean()
            torch.testing.assert_close(entropy[b, g], ref, atol=1e-5, rtol=1e-5)
    # the omni-attention mask: the candidates differ, so do their futures; the prefix does not see them
    assert not torch.allclose(rgb[0, 0], rgb[0, 1])


def test_eager_attention_gives_the_same_logits(phi_dir, text_tokenizer, model):
    """The additive mask is honoured by eager attention too (a boolean one would be silently ignored)."""
    eager = _model(load_causal_lm(phi_dir, attn_implementation="eager"), text_tokenizer)
    assert eager.lm.config._attn_implementation == "eager"
    eager.load_state_dict(model.state_dict())
    image, state, command, traj = tiny_inputs(B=2, G=2)
    with torch.no_grad():
        for a, b in zip(
            eager.future_logits(image, state, command, traj), model.future_logits(image, state, command, traj)
        ):
            torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_bfloat16_lm(phi_dir, text_tokenizer, model):
    half = _model(load_causal_lm(phi_dir, dtype=torch.bfloat16), text_tokenizer)
    assert half.lm.dtype == torch.bfloat16 and half.plan_queries.dtype == torch.float32
    half.load_state_dict(model.state_dict())
    image, state, command, traj = tiny_inputs(B=2, G=2)
    with torch.no_grad():
        loc, _ = half.plan(image, state, command)
        ref, _ = model.plan(image, state, command)
    assert loc.dtype == torch.float32
    torch.testing.assert_close(loc, ref, atol=0.05, rtol=0.05)
    entropy = token_entropy(half, image, state, command, traj)
    torch.testing.assert_close(
        entropy, token_entropy(model, image, state, command, traj), atol=0.02, rtol=0.02
    )


def test_grpo_step_on_phi_changes_only_adapter_parameters(model):
    apply_lora(model, rank=4, alpha=8)
    actor = make_trajectory_actor(model)
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    assert names and all(("lora_" in n) or ("modules_to_save" in n) for n in names)
    assert any(".self_attn.q_proj.lora_A" in n for n in names) and any(".mlp.fc2.lora_B" in n for n in names)
    image, state, command, _ = tiny_inputs(B=4, G=1)
    td = TensorDict(
        {schema.IMAGE_KEY: image, schema.STATE_KEY: state, schema.COMMAND_KEY: command}, batch_size=[4]
    )
    with torch.no_grad():
        td = actor(td)
    td["advantage"] = torch.tensor([1.0, -1.0, 0.5, -0.5])
    loss_fn = GRPOLoss(actor, kl_coef=0.1)
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    out = loss_fn(td)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-5)
    opt = torch.optim.AdamW(trainable_parameters(model), lr=1e-2)
    (out["loss_objective"] + out["loss_kl"]).backward()
    opt.step()
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed and changed <= names
    assert any("lora_B" in n for n in changed)
    # the prefix keys/values carry gradients into the adapters of the prefix positions
    prefix = model.prefix(model.frame_codes(image), state, command)
    assert prefix.kv[0][0].requires_grad and prefix.kv[-1][1].requires_grad
    with adapters_disabled(model), torch.no_grad():  # the reference is the untouched base model
        ref_loc, _ = model.plan(image, state, command)
    with torch.no_grad():
        new_loc, _ = model.plan(image, state, command)
    assert not torch.allclose(ref_loc, new_loc)


def _save_showo(folder, lm, llm_dir) -> None:
    folder.mkdir()
    state = {"showo." + k: v.contiguous() for k, v in lm.state_dict().items()}
    state["mm_projector.0.weight"] = torch.zeros(2, 2)
    save_file(state, str(folder / "model.safetensors"))
    config = {
        "_class_name": "Showo",
        "w_clip_vit": False,
        "vocab_size": VOCAB,
        "llm_vocab_size": TEXT_VOCAB,
        "llm_model_path": str(llm_dir),
        "codebook_size": K,
        "num_vq_tokens": 8,
    }
    (folder / "config.json").write_text(json.dumps(config))


def test_showo_checkpoint_round_trip(tmp_path, text_tokenizer):
    llm_dir = tmp_path / "phi-config"
    base = _phi_config(vocab_size=TEXT_VOCAB)  # Phi's own text vocabulary, resized by Show-o
    base.save_pretrained(llm_dir)
    torch.manual_seed(3)
    lm = PhiForCausalLM(base)
    lm.resize_token_embeddings(VOCAB)
    _save_showo(tmp_path / "showo", lm, llm_dir)
    ckpt = load_showo_checkpoint(tmp_path / "showo")
    assert (ckpt.code_offset, ckpt.mask_token_id, ckpt.codebook_size) == (TEXT_VOCAB + 10, VOCAB - 1, K)
    for k, v in lm.state_dict().items():
        assert torch.equal(ckpt.lm.state_dict()[k], v), k
    ids = torch.tensor([[2, 3, 4, 30, 40]])
    torch.testing.assert_close(ckpt.lm(ids).logits, lm.eval()(ids).logits)
    model = backbone_from_showo(
        tmp_path / "showo", tokenizer=_tokenizer(), text_tokenizer=text_tokenizer, text_len=4
    )
    assert (model.config.rgb_code_offset, model.config.mask_token_id) == (TEXT_VOCAB + 10, VOCAB - 1)
    assert model.command_tokens[0].tolist() == [2, WORDS.index("turn"), WORDS.index("left"), TEXT_VOCAB]
    image, state, command, traj = tiny_inputs(B=1, G=2)
    with torch.no_grad():
        assert model.future_logits(image, state, command, traj)[0].shape == (1, 2, 8, K)
    with pytest.raises(ValueError, match="Show-o has 16 image codes, the tokenizer 8"):
        small = TokenizerConfig(
            image_hw=(16, 32), downsample=8, codebook_size=8, base_channels=8, max_channels=16
        )
        backbone_from_showo(
            tmp_path / "showo", tokenizer=ImageTokenizer(small), text_tokenizer=text_tokenizer
        )
    (tmp_path / "showo" / "model.safetensors").unlink()
    save_file(
        {"showo.lm_head.weight": lm.lm_head.weight.detach()}, str(tmp_path / "showo" / "model.safetensors")
    )
    with pytest.raises(ValueError, match="missing"):
        load_showo_checkpoint(tmp_path / "showo")


def test_save_and_load_backbone_round_trip(tmp_path, model):
    save_backbone(tmp_path / "ckpt", model)
    back = load_backbone(tmp_path / "ckpt")
    image, state, command, traj = tiny_inputs(B=2, G=2)
    with torch.no_grad():
        torch.testing.assert_close(back.plan(image, state, command), model.plan(image, state, command))
        torch.testing.assert_close(
            back.future_logits(image, state, command, traj), model.future_logits(image, state, command, traj)
        )
    apply_lora(model, rank=2, alpha=4)
    with pytest.raises(ValueError, match="LoRA adapters"):
        save_backbone(tmp_path / "adapted", model)


def test_image_tokenizer_scale_is_checked(tmp_path):
    save_tokenizer(tmp_path / "tok", _tokenizer())
    assert (
        load_image_tokenizer(tmp_path / "tok", codebook_size=K, image_hw=(16, 32)).config.codebook_size == K
    )
    with pytest.raises(ValueError, match="codebook_size is 16, expected 8192"):
        load_image_tokenizer(tmp_path / "tok", codebook_size=8192)


def test_real_scale_layout_fits_phi_positions():
    """256 x 448 frames (448 tokens each), K = 8192 codes after Show-o's 50295 + 10 text ids."""
    tok_cfg = TokenizerConfig.paper()
    tokenizer = torch.nn.Module()
    tokenizer.config = tok_cfg  # only the sizes are read here; encoding is skipped (random codes)
    vocab = 50295 + 10 + tok_cfg.codebook_size + 1
    lm = PhiForCausalLM(
        _phi_config(
            vocab_size=vocab,
            hidden_size=16,
            intermediate_size=16,
            num_hidden_layers=1,
            num_attention_heads=2,
            max_position_embeddings=2048,
        )
    ).eval()
    cfg = BackboneConfig(rgb_code_offset=50305, mask_token_id=vocab - 1, command_token_ids=((1, 5),) * 4)
    model = HFUnifiedModel(lm, config=cfg, tokenizer=tokenizer)
    assert model.layout.length == 8 + 1 + 2 * 448 + 8 + 2 * 448 <= 2048
    codes = torch.randint(0, 8192, (1, 2, 448))
    with torch.no_grad():
        prefix = model.prefix(codes, torch.zeros(1, 8), torch.tensor([1]))
        rgb, depth = model.future_logits_from_prefix(prefix, torch.zeros(1, 2, 8, 3))
    assert rgb.shape == depth.shape == (1, 2, 448, 8192)
    with pytest.raises(ValueError, match="exceeds the LM vocabulary"):
        HFUnifiedModel(
            lm,
            config=BackboneConfig(rgb_code_offset=50400, mask_token_id=0, command_token_ids=((1,),) * 4),
            tokenizer=tokenizer,
        )


def test_exploration_bonus_runs_unchanged_on_phi(model):
    from explorevla_rl.rewards.bonus import ExplorationBonus
    from explorevla_rl.world_model.normalizer import EntropyNormalizer

    image, state, command, traj = tiny_inputs(B=2, G=3)
    entropy = token_entropy(model, image, state, command, traj)  # [B, G]
    normalizer = EntropyNormalizer()
    normalizer.calibrate(entropy)
    td = TensorDict(
        {
            schema.IMAGE_KEY: image.repeat_interleave(3, 0),
            schema.STATE_KEY: state.repeat_interleave(3, 0),
            schema.COMMAND_KEY: command.repeat_interleave(3, 0),
            schema.ACTION_KEY: traj.flatten(0, 1),
            schema.GROUP_ID_KEY: torch.arange(2).repeat_interleave(3),
        },
        batch_size=[6],
    )
    out = ExplorationBonus(model, normalizer).evaluate(td, scenes=None)
    torch.testing.assert_close(out["entropy"], entropy.flatten())
    assert ((out["bonus"] >= 0) & (out["bonus"] <= 1)).all()
    torch.testing.assert_close(out["bonus"], normalizer(entropy).flatten().float())
    from explorevla_rl.world_model.entropy import entropy_gain

    gain = entropy_gain(model, image, state, command, traj)  # minus the entropy of the model's own plan
    with torch.no_grad():
        plan_entropy = token_entropy(
            model, image, state, command, model.plan(image, state, command)[0][:, None]
        )
    torch.testing.assert_close(gain, entropy - plan_entropy, atol=1e-5, rtol=1e-5)
