"""A Hugging Face causal LM (Phi, as in Show-o) as the backbone of the unified model, loaded from local files.

`HFUnifiedModel` has the interface of `explorevla_rl.world_model.model.UnifiedModel` (``plan``,
``future_logits``, ``prefix`` / ``future_logits_from_prefix``, ``frame_codes``, ``lora_target_modules``,
``tokens_per_frame``, ``mask_id``, ``tokenizer``), so the trajectory actor, `apply_lora`, `token_entropy`
and `GRPOLoss` run on it unchanged. Sequence (fixed length, one token id space, Show-o style)::

    [command text (text_len) | ego (1) | frames (M each) | trajectory slot (P) | future RGB | future depth]
     causal                    causal    full per block    full                  full         full

* text, image codes and the mask token are rows of the LM's own embedding matrix: image code ``c`` is
  token ``rgb_code_offset + c`` (Show-o: ``llm_vocab_size + 10 + c``), the mask token is
  ``mask_token_id`` (Show-o: ``vocab_size - 1``);
* the ego status, the trajectory embedding, the P plan queries and the Gaussian trajectory head
  (``traj_head``) are small modules added beside the LM;
* the omni-attention rule is the additive 4D mask of `explorevla_rl.world_model.attention`; positions are
  explicit ``position_ids`` (RoPE), so a scene's prefix runs once (``use_cache=True``) and its G candidates
  run as G suffixes over the same keys/values (spec world_model.md section 1.6);
* the code logits of the future positions are the LM head's code rows applied to the final hidden
  states (no shift at image positions, as in Show-o; the mask and text columns are left out).

Loading and saving (local folders only: a causal LM, the image tokenizer, a Show-o checkpoint, a trained
backbone) live in `explorevla_rl.world_model.hf_loading`. See ``docs/real_backbone.md`` for the folder
layouts.

Example:
    >>> import torch
    >>> from transformers import PhiConfig, PhiForCausalLM
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.world_model.tokenizer import ImageTokenizer
    >>> from explorevla_rl.world_model.hf_backbone import BackboneConfig, HFUnifiedModel
    >>> tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 32), codebook_size=16))
    >>> lm = PhiForCausalLM(PhiConfig(vocab_size=40, hidden_size=32, intermediate_size=64,
    ...                               num_hidden_layers=1, num_attention_heads=2, pad_token_id=0))
    >>> cfg = BackboneConfig(rgb_code_offset=20, mask_token_id=39, text_len=3,
    ...                      command_token_ids=((1, 2), (1, 3), (1, 4), (1, 5)))
    >>> model = HFUnifiedModel(lm, config=cfg, tokenizer=tok).eval()
    >>> image = torch.zeros(2, 2, 3, 16, 32, dtype=torch.uint8)
    >>> state, command = torch.zeros(2, 8), torch.tensor([1, 0])
    >>> loc, log_std = model.plan(image, state, command)
    >>> rgb, depth = model.future_logits(image, state, command, torch.zeros(2, 3, 8, 3))
    >>> loc.shape, rgb.shape, model.lora_target_modules()
    (torch.Size([2, 8, 3]), torch.Size([2, 3, 2, 16]), ['q_proj', 'k_proj', 'v_proj', 'dense', 'fc1', 'fc2'])
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from explorevla_rl import defaults, schema
from explorevla_rl.world_model.attention import DrivingLayouts, SequenceLayout
from explorevla_rl.world_model.config import LOG_STD_MAX, LOG_STD_MIN, POSE_SCALE
from explorevla_rl.world_model.layers import fourier_features
from explorevla_rl.world_model.prefix import Prefix

__all__ = [
    "BackboneConfig",
    "HFUnifiedModel",
    "tokenize_commands",
]


@dataclass
class BackboneConfig:
    """How the driving sequence maps onto a causal LM's token ids, plus the added heads' settings.

    ``command_token_ids`` holds the text token ids of each `schema.Command` (index = command value), e.g.
    from `tokenize_commands` with the LM's own text tokenizer; each is right-padded with ``pad_token_id``
    to ``text_len`` (padding keys are masked). ``depth_code_offset`` defaults to ``rgb_code_offset``: one
    image vocabulary for both modalities, as Show-o has one.

    Example:
        >>> import json
        >>> cfg = BackboneConfig(rgb_code_offset=20, mask_token_id=39, command_token_ids=((1, 2),) * 4)
        >>> BackboneConfig(**json.loads(json.dumps(cfg.to_dict()))) == cfg, cfg.depth_code_offset
        (True, 20)
        >>> cfg.check_vocabulary(vocab_size=40, codebook_size=32)
        Traceback (most recent call last):
        ...
        ValueError: BackboneConfig.rgb_code_offset=20 + codebook_size 32 exceeds the LM vocabulary ...
    """

    rgb_code_offset: int
    mask_token_id: int
    command_token_ids: tuple[tuple[int, ...], ...]
    depth_code_offset: int | None = None
    pad_token_id: int = 0
    text_len: int = 8
    num_frames: int = defaults.NUM_PAST_FRAMES + 1
    state_dim: int = schema.STATE_DIM
    num_poses: int = schema.NUM_POSES
    joint_future_block: bool = False
    pose_scale: tuple[float, float, float] = POSE_SCALE
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX

    def __post_init__(self) -> None:
        self.command_token_ids = tuple(tuple(int(i) for i in ids) for ids in self.command_token_ids)
        self.pose_scale = tuple(float(v) for v in self.pose_scale)
        if self.depth_code_offset is None:
            self.depth_code_offset = self.rgb_code_offset
        if len(self.command_token_ids) != len(schema.Command):
            raise ValueError(
                f"BackboneConfig.command_token_ids needs one id list per schema.Command "
                f"({len(schema.Command)}), got {len(self.command_token_ids)}"
            )
        for cmd, ids in enumerate(self.command_token_ids):
            if not 0 < len(ids) <= self.text_len:
                raise ValueError(
                    f"BackboneConfig.command_token_ids[{cmd}] has {len(ids)} tokens; it needs "
                    f"1 to text_len={self.text_len} (raise text_len)"
                )
        for name in ("text_len", "num_frames", "state_dim", "num_poses"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BackboneConfig.{name} must be > 0, got {getattr(self, name)}")
        if len(self.pose_scale) != 3 or min(self.pose_scale) <= 0:
            raise ValueError(f"BackboneConfig.pose_scale must be 3 positive numbers, got {self.pose_scale}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError("BackboneConfig.log_std_min must be < log_std_max")

    def check_vocabulary(self, *, vocab_size: int, codebook_size: int) -> None:
        """Raise when the code ranges or the mask id do not fit an LM with ``vocab_size`` rows."""
        for name in ("rgb_code_offset", "depth_code_offset"):
            start = getattr(self, name)
            if start < 0 or start + codebook_size > vocab_size:
                raise ValueError(
                    f"BackboneConfig.{name}={start} + codebook_size {codebook_size} exceeds the "
                    f"LM vocabulary ({vocab_size} rows); resize_token_embeddings first"
                )
            if start <= self.mask_token_id < start + codebook_size:
                raise ValueError(
                    f"mask_token_id {self.mask_token_id} lies inside the {name} code range "
                    f"[{start}, {start + codebook_size})"
                )
        if not 0 <= self.mask_token_id < vocab_size:
            raise ValueError(
                f"mask_token_id {self.mask_token_id} is outside the vocabulary [0, {vocab_size})"
            )
        used = [i for ids in self.command_token_ids for i in ids] + [self.pad_token_id]
        if max(used) >= vocab_size or min(used) < 0:
            raise ValueError(
                f"command/pad token ids must be in [0, {vocab_size}), got range [{min(used)}, {max(used)}]"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def tokenize_commands(text_tokenizer: Any, *, bos_token_id: int | None = None) -> tuple[tuple[int, ...], ...]:
    """Token ids of each `schema.COMMAND_TEXT` under an HF text tokenizer (optionally led by a BOS id).

    Example:
        >>> class Words:  # anything callable like an HF tokenizer
        ...     def __call__(self, text, add_special_tokens=False):
        ...         return {"input_ids": [len(w) for w in text.split()]}
        >>> tokenize_commands(Words(), bos_token_id=1)[0]
        (1, 4, 4)
    """
    table = []
    for cmd in schema.Command:
        ids = list(text_tokenizer(schema.COMMAND_TEXT[cmd], add_special_tokens=False)["input_ids"])
        table.append(tuple(([] if bos_token_id is None else [bos_token_id]) + ids))
    return tuple(table)


def _cache_tensors(cache: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(keys, values) of each layer of a transformers ``DynamicCache`` (4.5x ``layers`` and 5.x)."""
    if hasattr(cache, "layers"):
        return [(layer.keys, layer.values) for layer in cache.layers]
    return list(zip(cache.key_cache, cache.value_cache))


class HFUnifiedModel(nn.Module):
    """The unified planning-and-generation model on a Hugging Face causal LM (Phi).

    Shapes:
        plan: image uint8 [N, T+1, 3, H, W], state [N, S], command int64 [N] -> loc, log_std [N, P, 3]
        future_logits: image [B, ...], state [B, S], command [B], trajectories [B, G, P, 3] ->
            rgb_logits, depth_logits [B, G, M, K]

    Args:
        lm: a ``*ForCausalLM`` (``lm.base_model`` the decoder, ``lm.get_output_embeddings()`` the head).
        config: the token-id mapping and head settings (`BackboneConfig`).
        tokenizer: the frozen image tokenizer (`ImageTokenizer`, or any module with ``encode_rgb``,
            ``decode_rgb``, ``encode_depth``, ``decode_depth`` and a ``config`` holding ``image_hw``,
            ``codebook_size`` and ``tokens_per_frame``).

    Example:
        >>> from transformers import PhiConfig, PhiForCausalLM
        >>> from explorevla_rl.world_model.config import TokenizerConfig
        >>> from explorevla_rl.world_model.tokenizer import ImageTokenizer
        >>> tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 16), codebook_size=16))
        >>> lm = PhiForCausalLM(PhiConfig(vocab_size=40, hidden_size=16, intermediate_size=32,
        ...                               num_hidden_layers=1, num_attention_heads=2))
        >>> cfg = BackboneConfig(rgb_code_offset=20, mask_token_id=39, command_token_ids=((1,),) * 4)
        >>> HFUnifiedModel(lm, config=cfg, tokenizer=tok).prefix_layout.length  # 8 text + ego + 2 x 1
        11
    """

    def __init__(self, lm: nn.Module, *, config: BackboneConfig, tokenizer: nn.Module) -> None:
        super().__init__()
        self.config = config
        self.lm = lm
        self.tokenizer = tokenizer
        self.tokenizer.requires_grad_(False)
        self.tokenizer.eval()
        tc = tokenizer.config
        K, M, P = tc.codebook_size, tc.tokens_per_frame, config.num_poses
        self.codebook_size, self.tokens_per_frame, self.mask_id = K, M, K
        config.check_vocabulary(vocab_size=lm.get_input_embeddings().num_embeddings, codebook_size=K)
        D = lm.get_input_embeddings().embedding_dim

        layouts = DrivingLayouts.build(
            text_len=config.text_len,
            num_frames=config.num_frames,
            tokens_per_frame=M,
            num_poses=P,
            joint_future_block=config.joint_future_block,
        )
        self.prefix_layout, self.plan_layout, self.layout = layouts.prefix, layouts.plan, layouts.full
        max_pos = getattr(lm.config, "max_position_embeddings", None)
        if max_pos is not None and self.layout.length > max_pos:
            raise ValueError(
                f"the driving sequence has {self.layout.length} positions, the LM's "
                f"max_position_embeddings is {max_pos}"
            )

        table = torch.full((len(schema.Command), config.text_len), config.pad_token_id, dtype=torch.int64)
        padding = torch.ones(len(schema.Command), config.text_len, dtype=torch.bool)
        for cmd, ids in enumerate(config.command_token_ids):
            table[cmd, : len(ids)] = torch.tensor(ids)
            padding[cmd, : len(ids)] = False
        self.register_buffer("command_tokens", table, persistent=False)  # [4, text_len]
        self.register_buffer("command_padding", padding, persistent=False)  # [4, text_len]

        self.ego_mlp = nn.Sequential(nn.Linear(config.state_dim, D), nn.GELU(), nn.Linear(D, D))
        self.traj_mlp = nn.Sequential(nn.Linear(3 * (1 + 2 * 4), D), nn.GELU(), nn.Linear(D, D))
        self.plan_queries = nn.Parameter(torch.randn(P, D) * 0.02)
        self.traj_head = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, 6))
        self.register_buffer("pose_scale", torch.tensor(config.pose_scale), persistent=False)
        forward_params = inspect.signature(self.lm.base_model.forward).parameters
        self._cache_kwarg = "cache" if "cache" in forward_params else "past_key_values"

    def train(self, mode: bool = True) -> HFUnifiedModel:
        super().train(mode)
        self.tokenizer.eval()  # the tokenizer stays frozen
        return self

    @property
    def _dtype(self) -> torch.dtype:
        return self.lm.get_input_embeddings().weight.dtype

    def lora_target_modules(self) -> list[str]:
        """The leaf names of the ``nn.Linear`` layers inside the LM's decoder layers (Phi: ``q_proj``,
        ``k_proj``, ``v_proj``, ``dense``, ``fc1``, ``fc2``), in module order; the LM head is left out."""
        decoder = self.lm.base_model
        lists = [n + "." for n, m in decoder.named_modules() if isinstance(m, nn.ModuleList) and n]
        names: list[str] = []
        for name, module in decoder.named_modules():
            leaf = name.rsplit(".", 1)[-1]
            if isinstance(module, nn.Linear) and any(name.startswith(p) for p in lists) and leaf not in names:
                names.append(leaf)
        if not names:
            raise ValueError(
                f"{type(self.lm).__name__} has no nn.Linear inside a decoder ModuleList; pass "
                f"target_modules=[...] to apply_lora"
            )
        return names

    # ---- inputs ---------------------------------------------------------------------------------
    @torch.no_grad()
    def frame_codes(self, image: torch.Tensor) -> torch.Tensor:
        """Tokenize the latest ``num_frames`` frames of an observation (it may hold more).

        Shapes: uint8 [N, T+1, 3, H, W] (T+1 >= num_frames) -> int64 [N, num_frames, M]
        """
        T1 = self.config.num_frames
        image = schema.latest_frames(image, T1, image_hw=self.tokenizer.config.image_hw)
        codes = self.tokenizer.encode_rgb(image.flatten(0, 1))  # [N * num_frames, M]
        return codes.view(image.shape[0], T1, -1)

    def _check_state(self, state: torch.Tensor, command: torch.Tensor, n: int) -> None:
        schema.check_state_command(state, command, n=n, state_dim=self.config.state_dim)

    def _embed_codes(self, codes: torch.Tensor, offset: int) -> torch.Tensor:
        """Code (or ``mask_id``) indices [...] -> LM input embeddings [..., D]."""
        ids = torch.where(codes == self.mask_id, self.config.mask_token_id, codes + offset)
        return self.lm.get_input_embeddings()(ids)

    def embed_trajectory(self, trajectories: torch.Tensor) -> torch.Tensor:
        """Shapes: [..., P, 3] (x m, y m, heading rad) -> [..., P, D]."""
        x = trajectories.to(self.plan_queries.dtype) / self.pose_scale
        return self.traj_mlp(fourier_features(x, num_frequencies=4)).to(self._dtype)

    def _prefix_embeddings(
        self, frame_codes: torch.Tensor, state: torch.Tensor, command: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``[text | ego | frames]`` embeddings [B, Lp, D] and key padding bool [B, Lp]."""
        B = frame_codes.shape[0]
        self._check_state(state, command, B)
        text = self.lm.get_input_embeddings()(self.command_tokens[command.long()])  # [B, text_len, D]
        ego = self.ego_mlp(state.to(self.plan_queries.dtype)).to(self._dtype)[:, None]  # [B, 1, D]
        x = torch.cat([text, ego, self._embed_codes(frame_codes.flatten(1), self.config.rgb_code_offset)], 1)
        Lp = self.prefix_layout.length
        if x.shape[1] != Lp:
            raise ValueError(f"frame_codes give {x.shape[1]} prefix positions, the layout expects {Lp}")
        key_padding = torch.zeros(B, Lp, dtype=torch.bool, device=x.device)
        key_padding[:, : self.config.text_len] = self.command_padding[command.long()]
        return x, key_padding

    def _run(self, x: torch.Tensor, mask: torch.Tensor, start: int, past: Any = None) -> Any:
        """One decoder pass over embeddings ``x [R, L, D]`` at positions ``start .. start+L-1``."""
        R, L, _ = x.shape
        position_ids = torch.arange(start, start + L, device=x.device).expand(R, L)
        return self.lm.base_model(
            inputs_embeds=x,
            attention_mask=mask.to(x.dtype),
            position_ids=position_ids,
            use_cache=True,
            **{self._cache_kwarg: past},
        )

    # ---- prefix ---------------------------------------------------------------------------------
    def prefix(self, frame_codes: torch.Tensor, state: torch.Tensor, command: torch.Tensor) -> Prefix:
        """Run ``[text | ego | frames]`` once and keep each layer's keys/values.

        Shapes:
            frame_codes int64 [B, T+1, M], state [B, S], command int64 [B] -> Prefix (Lp positions)
        """
        x, key_padding = self._prefix_embeddings(frame_codes, state, command)
        mask = self.prefix_layout.additive_mask(key_padding=key_padding, dtype=x.dtype, device=x.device)
        out = self._run(x, mask, 0)
        cache = out.get("cache")  # transformers 5.x; 4.x names it past_key_values
        if cache is None:
            cache = out.past_key_values
        return Prefix(kv=_cache_tensors(cache), key_padding=key_padding)

    def _suffix(self, prefix: Prefix, x: torch.Tensor, layout: SequenceLayout) -> torch.Tensor:
        """Final hidden states [R, Ls, D] of suffix embeddings ``x [R, Ls, D]`` over the shared prefix."""
        from transformers import DynamicCache

        R, Ls, _ = x.shape
        B, Lp = prefix.batch_size, self.prefix_layout.length
        if R % B:
            raise ValueError(f"{R} suffix rows cannot share a prefix of {B} scenes")
        g = R // B
        kv = [(k.repeat_interleave(g, 0), v.repeat_interleave(g, 0)) for k, v in prefix.kv]  # rows b*g+j
        cache = DynamicCache(kv)
        padding = torch.cat(
            [prefix.key_padding.repeat_interleave(g, 0), prefix.key_padding.new_zeros(R, Ls)], dim=1
        )  # [R, Lp+Ls]
        mask = layout.additive_mask(
            key_padding=padding, rows=slice(Lp, Lp + Ls), dtype=x.dtype, device=x.device
        )  # [R, 1, Ls, Lp+Ls]
        return self._run(x, mask, Lp, past=cache).last_hidden_state

    # ---- heads ----------------------------------------------------------------------------------
    def _gaussian(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.traj_head(h.to(self.plan_queries.dtype))  # [B, P, 6]
        c = self.config
        return out[..., :3] * self.pose_scale, out[..., 3:].clamp(c.log_std_min, c.log_std_max)

    def plan_from_prefix(self, prefix: Prefix) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian trajectory head on the plan queries. Shapes: -> loc, log_std [B, P, 3]."""
        queries = self.plan_queries.to(self._dtype).expand(prefix.batch_size, -1, -1)  # [B, P, D]
        return self._gaussian(self._suffix(prefix, queries, self.plan_layout))

    #: an HF backbone reads the trajectory as poses only (no warped current frame)
    warps_future = False

    def scene_prefix(self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor) -> Prefix:
        """`prefix` of the observation. Shapes: image uint8 [B, T+1, 3, H, W], ... -> Prefix."""
        return self.prefix(self.frame_codes(image), state, command)

    def plan(
        self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes: image uint8 [N, T+1, 3, H, W], state [N, S], command [N] -> loc, log_std [N, P, 3]."""
        return self.plan_from_prefix(self.prefix(self.frame_codes(image), state, command))

    def code_logits(self, hidden: torch.Tensor, offset: int) -> torch.Tensor:
        """The LM head restricted to the K code rows from ``offset``. Shapes: [..., D] -> [..., K]."""
        head = self.lm.get_output_embeddings()
        rows = slice(offset, offset + self.codebook_size)
        bias = None if head.bias is None else head.bias[rows]
        return nn.functional.linear(hidden, head.weight[rows], bias)

    def future_logits_from_prefix(
        self,
        prefix: Prefix,
        trajectories: torch.Tensor,
        rgb_codes: torch.Tensor | None = None,
        depth_codes: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Code logits of the future frames for each candidate; ``None`` codes mask every position.

        Shapes:
            trajectories [B, G, P, 3], rgb_codes / depth_codes int64 [B, G, M] ->
            rgb_logits, depth_logits [B, G, M, K]
        """
        B, P, M = prefix.batch_size, self.config.num_poses, self.tokens_per_frame
        schema.check_shape(
            trajectories,
            (B, None, P, 3),
            key="trajectories",
            hint="B scenes x G candidates x P poses x (x, y, heading)",
        )
        G = trajectories.shape[1]
        full = torch.full((B, G, M), self.mask_id, dtype=torch.long, device=trajectories.device)
        rgb_codes = full if rgb_codes is None else rgb_codes
        depth_codes = full if depth_codes is None else depth_codes
        schema.check_shape(rgb_codes, (B, G, M), key="rgb_codes")
        schema.check_shape(depth_codes, (B, G, M), key="depth_codes")
        c = self.config
        x = torch.cat(
            [
                self.embed_trajectory(trajectories.flatten(0, 1)),
                self._embed_codes(rgb_codes.flatten(0, 1), c.rgb_code_offset),
                self._embed_codes(depth_codes.flatten(0, 1), c.depth_code_offset),
            ],
            dim=1,
        )  # [B*G, P+2M, D]
        h = self._suffix(prefix, x, self.layout)[:, P:]  # [B*G, 2M, D]
        rgb = self.code_logits(h[:, :M], c.rgb_code_offset)
        depth = self.code_logits(h[:, M:], c.depth_code_offset)
        return rgb.view(B, G, M, -1), depth.view(B, G, M, -1)

    def future_logits(
        self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor, trajectories: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """All future positions masked. Shapes: trajectories [B, G, P, 3] -> [B, G, M, K] x 2."""
        return self.future_logits_from_prefix(
            self.prefix(self.frame_codes(image), state, command), trajectories
        )

    def full_sequence_logits(
        self,
        frame_codes: torch.Tensor,
        state: torch.Tensor,
        command: torch.Tensor,
        trajectories: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference path without a cache: one full-sequence forward per row, future positions masked.

        Shapes:
            frame_codes [R, T+1, M], state [R, S], command [R], trajectories [R, P, 3] -> [R, M, K] x 2
        """
        x, key_padding = self._prefix_embeddings(frame_codes, state, command)
        R, M, c = x.shape[0], self.tokens_per_frame, self.config
        masked = torch.full((R, M), self.mask_id, dtype=torch.long, device=x.device)
        x = torch.cat(
            [
                x,
                self.embed_trajectory(trajectories),
                self._embed_codes(masked, c.rgb_code_offset),
                self._embed_codes(masked, c.depth_code_offset),
            ],
            dim=1,
        )  # [R, L, D]
        padding = torch.cat([key_padding, key_padding.new_zeros(R, x.shape[1] - key_padding.shape[1])], 1)
        mask = self.layout.additive_mask(key_padding=padding, dtype=x.dtype, device=x.device)
        h = self._run(x, mask, 0).last_hidden_state
        start = self.layout.offset("trajectory") + c.num_poses
        return (
            self.code_logits(h[:, start : start + M], c.rgb_code_offset),
            self.code_logits(h[:, start + M :], c.depth_code_offset),
        )

    def heads_state_dict(self) -> dict[str, torch.Tensor]:
        """Weights of the modules added beside the LM (ego, trajectory embedding, plan queries, head)."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith(("lm.", "tokenizer."))}
