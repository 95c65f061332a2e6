"""The unified planning-and-generation model: one transformer that plans and imagines the future.

Sequence (fixed length; see `ModelConfig`)::

    [command text | ego MLP | frames (T+1 blocks) | trajectory slot (P) | future RGB | future depth]
     causal         causal    full in each block    full                 full         full

The first three parts are the *prefix*: under the omni-attention rule nothing in it attends to later
positions, so `prefix` computes its keys/values once per scene and both heads reuse them:

* planning: the trajectory slot holds P learned queries; the trajectory head (an MLP on their hidden
  states) gives a Gaussian over the P x 3 waypoints (``loc``, ``log_std``);
* world model: the slot holds the embedding of a trajectory; future RGB and depth positions hold code
  embeddings or the mask token, and two linear heads give the code logits (no shift, as in Show-o).
  The G candidates of a scene run as G suffixes over the one shared prefix.

With ``ModelConfig.future_warp_camera`` the future positions also read the codes of the current frame
warped to each trajectory's pose at the future frame's time (`explorevla_rl.world_model.warp`): a motion
prior that says where the view moves, so that the model can copy what stays in sight and imagine what
comes into it. The prefix then carries the current frame (``model.scene_prefix``).

The image tokenizer is held frozen inside the model (``model.tokenizer``).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> from explorevla_rl.world_model.model import UnifiedModel
    >>> tok = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)
    >>> cfg = ModelConfig(tokenizer=tok, dim=32, num_layers=1, num_heads=2)
    >>> model = UnifiedModel(cfg).eval()
    >>> image = torch.zeros(2, 2, 3, 16, 32, dtype=torch.uint8)
    >>> state, command = torch.zeros(2, 8), torch.tensor([1, 0])
    >>> loc, log_std = model.plan(image, state, command)
    >>> loc.shape, log_std.shape
    (torch.Size([2, 8, 3]), torch.Size([2, 8, 3]))
    >>> rgb, depth = model.future_logits(image, state, command, torch.zeros(2, 3, 8, 3))
    >>> rgb.shape, depth.shape
    (torch.Size([2, 3, 8, 16]), torch.Size([2, 3, 8, 16]))
"""

from __future__ import annotations

import torch
from torch import nn

from explorevla_rl import schema
from explorevla_rl.world_model.attention import DrivingLayouts, SequenceLayout
from explorevla_rl.world_model.config import ModelConfig
from explorevla_rl.world_model.layers import KV, Block, fourier_features
from explorevla_rl.world_model.prefix import Prefix
from explorevla_rl.world_model.tokenizer import ImageTokenizer
from explorevla_rl.world_model.warp import warped_codes

__all__ = ["LORA_TARGET_MODULES", "Prefix", "UnifiedModel", "command_text_vocabulary"]

LORA_TARGET_MODULES = ("q_proj", "k_proj", "v_proj", "out_proj", "fc1", "fc2")
_PAD, _BOS = "<pad>", "<bos>"


def command_text_vocabulary() -> list[str]:
    """The word vocabulary of the command texts (`schema.COMMAND_TEXT`), specials first."""
    words = sorted({w for text in schema.COMMAND_TEXT.values() for w in text.split()})
    return [_PAD, _BOS, *words]


def _add_warp(x: torch.Tensor, warp: torch.Tensor | None, *, future_start: int) -> torch.Tensor:
    """``x`` with the warp embedding added at both future frames' positions (RGB, then depth), which
    follow ``future_start`` and end the sequence; ``x`` itself where there is no warp.

    Shapes:
        x [R, L, D], warp [R, M, D] with L = future_start + 2M -> [R, L, D]
    """
    if warp is None:
        return x
    return torch.cat([x[:, :future_start], x[:, future_start:] + warp.repeat(1, 2, 1)], dim=1)


class UnifiedModel(nn.Module):
    """Show-o-style unified model: a trajectory head and masked-token heads over one transformer.

    Shapes:
        plan: image uint8 [N, T+1, 3, H, W], state [N, S], command int64 [N] -> loc, log_std [N, P, 3]
        future_logits: image [B, ...], state [B, S], command [B], trajectories [B, G, P, 3] ->
            rgb_logits, depth_logits [B, G, M, K]

    Example:
        >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
        >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
        >>> cfg = ModelConfig(tokenizer=tiny, dim=16,
        ...                   num_layers=1, num_heads=2)
        >>> UnifiedModel(cfg).lora_target_modules()
        ['q_proj', 'k_proj', 'v_proj', 'out_proj', 'fc1', 'fc2']
    """

    def __init__(self, config: ModelConfig, *, tokenizer: ImageTokenizer | None = None) -> None:
        super().__init__()
        self.config = config
        tc = config.tokenizer
        self.tokenizer = ImageTokenizer(tc) if tokenizer is None else tokenizer
        self.tokenizer.requires_grad_(False)
        self.tokenizer.eval()
        K, M, D, P = tc.codebook_size, tc.tokens_per_frame, config.dim, config.num_poses
        self.codebook_size, self.tokens_per_frame, self.mask_id = K, M, K

        layouts = DrivingLayouts.build(
            text_len=config.text_len,
            num_frames=config.num_frames,
            tokens_per_frame=M,
            num_poses=P,
            joint_future_block=config.joint_future_block,
        )
        self.prefix_layout, self.plan_layout, self.layout = layouts.prefix, layouts.plan, layouts.full

        vocab = command_text_vocabulary()
        table = torch.zeros(len(schema.Command), config.text_len, dtype=torch.int64)
        for cmd, text in schema.COMMAND_TEXT.items():
            ids = [vocab.index(_BOS)] + [vocab.index(w) for w in text.split()]
            if len(ids) > config.text_len:
                raise ValueError(
                    f"ModelConfig.text_len={config.text_len} is too short for {text!r} "
                    f"({len(ids)} tokens with BOS)"
                )
            table[int(cmd), : len(ids)] = torch.tensor(ids)
        self.register_buffer("command_tokens", table, persistent=False)  # [4, text_len]

        self.text_embed = nn.Embedding(len(vocab), D)
        self.rgb_embed = nn.Embedding(K + 1, D)  # + mask token
        self.depth_embed = nn.Embedding(K + 1, D)
        self.pos_embed = nn.Parameter(torch.zeros(self.layout.length, D))
        self.ego_mlp = nn.Sequential(nn.Linear(config.input_state_dim, D), nn.GELU(), nn.Linear(D, D))
        traj_in = 3 * (1 + 2 * 4)
        self.traj_mlp = nn.Sequential(nn.Linear(traj_in, D), nn.GELU(), nn.Linear(D, D))
        self.plan_queries = nn.Parameter(torch.zeros(P, D))
        self.blocks = nn.ModuleList(
            Block(
                dim=D,
                num_heads=config.num_heads,
                mlp_ratio=config.mlp_ratio,
                dropout=config.dropout,
                implementation=config.attn_implementation,
            )
            for _ in range(config.num_layers)
        )
        self.norm = nn.LayerNorm(D)
        self.rgb_head = nn.Linear(D, K)
        self.depth_head = nn.Linear(D, K)
        # the warped current frame's codes, added at the future RGB and depth positions
        self.warp_embed = nn.Embedding(K, D) if config.future_warp_camera is not None else None
        self.traj_head = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, 6))
        self.register_buffer("pose_scale", torch.tensor(config.pose_scale), persistent=False)
        # the ego status enters as it is; privileged agent features are brought to order 1
        state_scale = torch.ones(config.input_state_dim)
        if config.privileged_agents:
            state_scale[config.state_dim:] = torch.tensor(schema.PRIVILEGED_AGENT_SCALES)
        self.register_buffer("state_scale", state_scale, persistent=False)
        self.apply(self._init_weights)
        nn.init.normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.plan_queries, std=0.02)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

    def train(self, mode: bool = True) -> UnifiedModel:
        super().train(mode)
        self.tokenizer.eval()  # the tokenizer stays frozen
        return self

    def lora_target_modules(self) -> list[str]:
        """Default peft ``target_modules``: the attention and MLP ``nn.Linear`` layers of every block."""
        return list(LORA_TARGET_MODULES)

    # ---- inputs ---------------------------------------------------------------------------------
    @torch.no_grad()
    def frame_codes(self, image: torch.Tensor) -> torch.Tensor:
        """Tokenize the latest ``ModelConfig.num_frames`` frames of an observation (it may hold more).

        Shapes: uint8 [N, T+1, 3, H, W] (T+1 >= num_frames) -> int64 [N, num_frames, M]
        """
        c = self.config
        image = schema.latest_frames(image, c.num_frames, image_hw=c.tokenizer.image_hw)
        N = image.shape[0]
        codes = self.tokenizer.encode_rgb(image.flatten(0, 1))  # [N * num_frames, M]
        return codes.view(N, c.num_frames, -1)

    def _check_state(self, state: torch.Tensor, command: torch.Tensor, n: int) -> None:
        schema.check_state_command(state, command, n=n, state_dim=self.config.input_state_dim)

    def warp_codes(self, current_image: torch.Tensor, trajectories: torch.Tensor) -> torch.Tensor:
        """Codes of the current frame warped to each trajectory's pose at the future frame's time
        (`explorevla_rl.world_model.warp.warped_codes` with this model's tokenizer and camera).

        Shapes:
            current_image uint8 [B, 3, H, W], trajectories [B, G, P, 3] -> int64 [B, G, M]
        """
        camera = self.config.future_warp_camera
        if camera is None:
            raise ValueError("warp_codes needs ModelConfig.future_warp_camera (this model has none)")
        h, w = self.config.tokenizer.image_hw
        schema.check_shape(current_image, (trajectories.shape[0], 3, h, w), key="current_image",
                           dtype=torch.uint8,
                           hint="the current frame of each scene, uint8, at TokenizerConfig.image_hw")
        return warped_codes(self.tokenizer, current_image, trajectories, camera=camera)

    def _warp_embedding(
        self, current_image: torch.Tensor | None, trajectories: torch.Tensor, codes: torch.Tensor | None
    ) -> torch.Tensor | None:
        """``warp_embed`` of the warp codes (``codes`` where given, else `warp_codes`) for the future
        positions, or None without a warp camera.

        Shapes:
            current_image uint8 [B, 3, H, W], trajectories [B, G, P, 3], codes int64 [B, G, M] -> [B*G, M, D]
        """
        if self.warp_embed is None:
            return None
        if codes is None:
            if current_image is None:
                raise ValueError(
                    "this model warps the current frame for the future (ModelConfig.future_warp_camera), "
                    "but its prefix has no current_image: build it with model.scene_prefix(image, state, "
                    "command) or model.prefix(..., current_image=image[:, -1])"
                )
            codes = self.warp_codes(current_image, trajectories)
        B, G = trajectories.shape[:2]
        schema.check_shape(codes, (B, G, self.tokens_per_frame), key="warp_codes",
                           hint="one frame of codes per candidate trajectory")
        return self.warp_embed(codes.flatten(0, 1))

    def embed_trajectory(self, trajectories: torch.Tensor) -> torch.Tensor:
        """Shapes: [..., P, 3] (x m, y m, heading rad) -> [..., P, D]."""
        x = trajectories.to(self.pos_embed.dtype) / self.pose_scale
        return self.traj_mlp(fourier_features(x, num_frequencies=4))

    # ---- prefix ---------------------------------------------------------------------------------
    @property
    def warps_future(self) -> bool:
        """Whether the future positions read the warped current frame (``ModelConfig.future_warp_camera``)."""
        return self.warp_embed is not None

    def scene_prefix(self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor) -> Prefix:
        """`prefix` of the observation: its frames tokenized, its current frame kept for the warp.

        Shapes:
            image uint8 [B, T+1, 3, H, W], state [B, S], command int64 [B] -> Prefix
        """
        current = image[:, -1] if self.warps_future else None
        return self.prefix(self.frame_codes(image), state, command, current_image=current)

    def prefix(
        self,
        frame_codes: torch.Tensor,
        state: torch.Tensor,
        command: torch.Tensor,
        *,
        current_image: torch.Tensor | None = None,
    ) -> Prefix:
        """Run ``[text | ego | frames]`` once and keep each layer's keys/values.

        ``current_image`` (uint8 [B, 3, H, W], the last frame) is kept for a model that warps it for the
        future (``ModelConfig.future_warp_camera``); planning does not need it.

        Shapes:
            frame_codes int64 [B, T+1, M], state [B, S], command int64 [B] -> Prefix (Lp positions)
        """
        B = frame_codes.shape[0]
        self._check_state(state, command, B)
        text_ids = self.command_tokens[command.long()]  # [B, text_len]
        x = torch.cat(
            [
                self.text_embed(text_ids),
                self.ego_mlp(state.to(self.pos_embed.dtype) / self.state_scale)[:, None],
                self.rgb_embed(frame_codes.flatten(1)),
            ],
            dim=1,
        )  # [B, Lp, D]
        Lp = self.prefix_layout.length
        if x.shape[1] != Lp:
            raise ValueError(f"frame_codes give {x.shape[1]} prefix positions, the layout expects {Lp}")
        x = x + self.pos_embed[:Lp]
        key_padding = torch.zeros(B, Lp, dtype=torch.bool, device=x.device)
        key_padding[:, : self.config.text_len] = text_ids == 0
        mask = self.prefix_layout.additive_mask(key_padding=key_padding, device=x.device)
        kv: list[KV] = []
        for block in self.blocks:
            x, layer_kv = block(x, mask=mask)
            kv.append(layer_kv)
        return Prefix(kv=kv, key_padding=key_padding, current_image=current_image)

    def _suffix(self, prefix: Prefix, x: torch.Tensor, layout: SequenceLayout) -> torch.Tensor:
        """Run suffix embeddings ``x [R, Ls, D]`` (R = a multiple of the prefix batch) over the prefix."""
        R, Ls, _ = x.shape
        B, Lp = prefix.batch_size, self.prefix_layout.length
        if R % B:
            raise ValueError(f"{R} suffix rows cannot share a prefix of {B} scenes")
        shared = prefix
        if R != B:  # the keys and values only: the suffix does not read the current frame
            shared = Prefix(kv=prefix.kv, key_padding=prefix.key_padding).repeat_interleave(R // B)
        x = x + self.pos_embed[Lp : Lp + Ls]
        padding = torch.cat([shared.key_padding, shared.key_padding.new_zeros(R, Ls)], dim=1)  # [R, Lp+Ls]
        mask = layout.additive_mask(key_padding=padding, rows=slice(Lp, Lp + Ls), device=x.device)
        for block, past in zip(self.blocks, shared.kv):
            x, _ = block(x, mask=mask, past_kv=past)
        return self.norm(x)

    # ---- heads ----------------------------------------------------------------------------------
    def plan_from_prefix(self, prefix: Prefix) -> tuple[torch.Tensor, torch.Tensor]:
        """Gaussian trajectory head on the plan queries. Shapes: -> loc, log_std [B, P, 3]."""
        B = prefix.batch_size
        h = self._suffix(prefix, self.plan_queries.expand(B, -1, -1), self.plan_layout)  # [B, P, D]
        out = self.traj_head(h)  # [B, P, 6]
        loc = out[..., :3] * self.pose_scale
        c = self.config
        log_std = out[..., 3:].clamp(c.log_std_min, c.log_std_max)
        return loc, log_std

    def future_logits_from_prefix(
        self,
        prefix: Prefix,
        trajectories: torch.Tensor,
        rgb_codes: torch.Tensor | None = None,
        depth_codes: torch.Tensor | None = None,
        *,
        warp_codes: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Code logits of the future frames for each candidate trajectory.

        ``rgb_codes``/``depth_codes`` int64 [B, G, M] are the (partly masked, ``mask_id`` = K) inputs at the
        future positions; ``None`` masks them all (the single-pass entropy setting). A model with a warp
        camera adds the embedding of each trajectory's `warp_codes` at both frames' positions (computed
        from ``prefix.current_image``, or ``warp_codes`` int64 [B, G, M] where given, e.g. cached by
        stage 1).

        Shapes:
            trajectories [B, G, P, 3] -> rgb_logits, depth_logits [B, G, M, K]
        """
        B = prefix.batch_size
        P, M = self.config.num_poses, self.tokens_per_frame
        schema.check_shape(
            trajectories,
            (B, None, P, 3),
            key="trajectories",
            hint="B scenes x G candidates x P poses x (x, y, heading)",
        )
        G = trajectories.shape[1]
        device = trajectories.device
        if rgb_codes is None:
            rgb_codes = torch.full((B, G, M), self.mask_id, dtype=torch.long, device=device)
        if depth_codes is None:
            depth_codes = torch.full((B, G, M), self.mask_id, dtype=torch.long, device=device)
        schema.check_shape(rgb_codes, (B, G, M), key="rgb_codes")
        schema.check_shape(depth_codes, (B, G, M), key="depth_codes")
        x = torch.cat(
            [
                self.embed_trajectory(trajectories.flatten(0, 1)),
                self.rgb_embed(rgb_codes.flatten(0, 1)),
                self.depth_embed(depth_codes.flatten(0, 1)),
            ],
            dim=1,
        )  # [B*G, P+2M, D]
        warp = self._warp_embedding(prefix.current_image, trajectories, warp_codes)  # [B*G, M, D] or None
        x = _add_warp(x, warp, future_start=P)
        h = self._suffix(prefix, x, self.layout)  # [B*G, P+2M, D]
        rgb = self.rgb_head(h[:, P : P + M]).view(B, G, M, -1)
        depth = self.depth_head(h[:, P + M :]).view(B, G, M, -1)
        return rgb, depth

    # ---- public API -----------------------------------------------------------------------------
    def plan(
        self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Plan from the observation. Shapes: image uint8 [N, T+1, 3, H, W] -> loc, log_std [N, P, 3]."""
        return self.plan_from_prefix(self.prefix(self.frame_codes(image), state, command))

    def future_logits(
        self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor, trajectories: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Future RGB/depth code logits with all future tokens masked, the prefix computed once per scene.

        Shapes:
            image [B, T+1, 3, H, W], state [B, S], command [B], trajectories [B, G, P, 3] ->
            rgb_logits, depth_logits [B, G, M, K]
        """
        return self.future_logits_from_prefix(self.scene_prefix(image, state, command), trajectories)

    def full_sequence_logits(
        self,
        frame_codes: torch.Tensor,
        state: torch.Tensor,
        command: torch.Tensor,
        trajectories: torch.Tensor,
        *,
        current_image: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference path without prefix sharing: one full forward per row (all future tokens masked).

        Used to check the prefix-shared path and as the benchmark's baseline; ``current_image`` as in
        `prefix`.

        Shapes:
            frame_codes [R, T+1, M], state [R, S], command [R], trajectories [R, P, 3] -> [R, M, K] x 2
        """
        R, P, M = frame_codes.shape[0], self.config.num_poses, self.tokens_per_frame
        self._check_state(state, command, R)
        text_ids = self.command_tokens[command.long()]
        masked = torch.full((R, M), self.mask_id, dtype=torch.long, device=frame_codes.device)
        x = torch.cat(
            [
                self.text_embed(text_ids),
                self.ego_mlp(state.to(self.pos_embed.dtype) / self.state_scale)[:, None],
                self.rgb_embed(frame_codes.flatten(1)),
                self.embed_trajectory(trajectories),
                self.rgb_embed(masked),
                self.depth_embed(masked),
            ],
            dim=1,
        )  # [R, L, D]
        warp = self._warp_embedding(current_image, trajectories[:, None], None)  # [R, M, D] or None
        x = _add_warp(x, warp, future_start=self.layout.offset("trajectory") + P)
        x = x + self.pos_embed
        key_padding = torch.zeros(R, self.layout.length, dtype=torch.bool, device=x.device)
        key_padding[:, : self.config.text_len] = text_ids == 0
        mask = self.layout.additive_mask(key_padding=key_padding, device=x.device)
        for block in self.blocks:
            x, _ = block(x, mask=mask)
        h = self.norm(x)
        start = self.layout.offset("trajectory") + P
        return self.rgb_head(h[:, start : start + M]), self.depth_head(h[:, start + M :])
