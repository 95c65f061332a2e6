"""The shared prefix of a scene: what the unified model computes once and reuses for every candidate.

Every candidate trajectory of a scene sees the same ``[text | ego | frames]`` tokens, so the models run
them once (``prefix``), keep each layer's keys and values, and attend to them from each candidate's
suffix (``future_logits_from_prefix``). This file holds that record, shared by both backbones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from explorevla_rl.world_model.layers import KV

__all__ = ["Prefix"]


@dataclass
class Prefix:
    """Keys/values of the shared prefix ``[text | ego | frames]`` for each layer, and its padding; the
    current frame itself where the model warps it for the future (``ModelConfig.future_warp_camera``).
    Both backbones (`UnifiedModel`, `HFUnifiedModel`) compute it once per scene and reuse it for every
    candidate of the scene.

    Shapes:
        kv: per layer (k, v) [B, H, Lp, D/H] (``H``: the key/value heads); key_padding bool [B, Lp];
        current_image uint8 [B, 3, H, W] or None

    Example:
        >>> import torch
        >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
        >>> from explorevla_rl.world_model.model import UnifiedModel
        >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
        >>> model = UnifiedModel(ModelConfig(tokenizer=tiny, dim=16, num_layers=1, num_heads=2)).eval()
        >>> codes, state = torch.zeros(2, 2, 4, dtype=torch.long), torch.zeros(2, 8)  # 2 frames of 4 tokens
        >>> prefix = model.prefix(codes, state, torch.tensor([1, 3]))  # Lp = 4 text + ego + 8
        >>> shared = prefix.repeat_interleave(3)  # 3 candidates per scene, rows b*3 .. b*3+2
        >>> shared.batch_size, shared.kv[0][0].shape, prefix.key_padding[:, :4].tolist()
        (6, torch.Size([6, 2, 13, 8]), [[False, False, False, True], [False, False, False, False]])
    """

    kv: list[KV]
    key_padding: torch.Tensor
    current_image: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.key_padding.shape[0]

    def repeat_interleave(self, repeats: int) -> Prefix:
        """Each scene's prefix repeated for its ``repeats`` candidates (rows b*G .. b*G+G-1)."""
        kv = [(k.repeat_interleave(repeats, 0), v.repeat_interleave(repeats, 0)) for k, v in self.kv]
        image = None if self.current_image is None else self.current_image.repeat_interleave(repeats, 0)
        return Prefix(kv=kv, key_padding=self.key_padding.repeat_interleave(repeats, 0), current_image=image)

    def select(self, rows: torch.Tensor) -> Prefix:
        """The prefix of the scenes ``rows`` (int64 [R]) only."""
        image = None if self.current_image is None else self.current_image[rows]
        return Prefix(kv=[(k[rows], v[rows]) for k, v in self.kv], key_padding=self.key_padding[rows],
                      current_image=image)
