"""Transformer building blocks of the unified model, with plain ``nn.Linear`` layers named for LoRA.

Attention projections are ``q_proj``, ``k_proj``, ``v_proj``, ``out_proj``; the MLP is ``fc1``, ``fc2``
(the names peft's ``target_modules`` matches by suffix). A block can run on a chunk of the sequence whose
earlier positions' keys and values were computed before (``past_kv``): this is how the prefix of a scene
is computed once and shared by its G candidate trajectories.

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.layers import Block
    >>> block = Block(dim=16, num_heads=2)
    >>> y, (k, v) = block(torch.zeros(3, 5, 16), mask=torch.zeros(1, 1, 5, 5))
    >>> y.shape, k.shape
    (torch.Size([3, 5, 16]), torch.Size([3, 2, 5, 8]))
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["KV", "Attention", "Block", "fourier_features"]

KV = tuple[torch.Tensor, torch.Tensor]


class Attention(nn.Module):
    """Multi-head attention with an additive mask, eager or SDPA, over ``past_kv + current`` keys.

    Shapes:
        x [R, Lq, D], mask [R or 1, 1, Lq, Lp + Lq], past_kv ([R, H, Lp, D/H]) x 2 ->
        out [R, Lq, D], this chunk's (k, v) [R, H, Lq, D/H]

    Example:
        >>> import torch
        >>> att = Attention(dim=8, num_heads=2, implementation="eager")
        >>> att(torch.zeros(1, 4, 8), mask=torch.zeros(1, 1, 4, 4))[0].shape
        torch.Size([1, 4, 8])
    """

    def __init__(
        self, *, dim: int, num_heads: int, dropout: float = 0.0, implementation: str = "sdpa"
    ) -> None:
        super().__init__()
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(dim, dim)
        self.v_proj = nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)
        self.dropout = dropout
        self.implementation = implementation

    def forward(
        self, x: torch.Tensor, *, mask: torch.Tensor, past_kv: KV | None = None
    ) -> tuple[torch.Tensor, KV]:
        R, Lq, D = x.shape

        def heads(t: torch.Tensor) -> torch.Tensor:
            return t.view(R, Lq, self.num_heads, self.head_dim).transpose(1, 2)  # [R, H, Lq, Dh]

        q, k, v = heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        keys, values = k, v
        if past_kv is not None:
            keys, values = (
                torch.cat([past_kv[0], k], dim=2),
                torch.cat([past_kv[1], v], dim=2),
            )  # [R, H, L, Dh]
        p = self.dropout if self.training else 0.0
        mask = mask.to(q.dtype)
        if self.implementation == "sdpa":
            out = nn.functional.scaled_dot_product_attention(q, keys, values, attn_mask=mask, dropout_p=p)
        else:
            scores = q @ keys.transpose(-1, -2) / math.sqrt(self.head_dim) + mask  # [R, H, Lq, L]
            attn = nn.functional.dropout(scores.softmax(dim=-1), p=p, training=self.training)
            out = attn @ values
        out = out.transpose(1, 2).reshape(R, Lq, D)  # [R, Lq, D]
        return self.out_proj(out), (k, v)


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(ln(x))``, then ``x + fc2(gelu(fc1(ln(x))))``.

    Example:
        >>> import torch
        >>> Block(dim=8, num_heads=2)(torch.zeros(1, 2, 8), mask=torch.zeros(1, 1, 2, 2))[0].shape
        torch.Size([1, 2, 8])
    """

    def __init__(
        self,
        *,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        implementation: str = "sdpa",
    ) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.ln1 = nn.LayerNorm(dim)
        self.attn = Attention(dim=dim, num_heads=num_heads, dropout=dropout, implementation=implementation)
        self.ln2 = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, *, mask: torch.Tensor, past_kv: KV | None = None
    ) -> tuple[torch.Tensor, KV]:
        h, kv = self.attn(self.ln1(x), mask=mask, past_kv=past_kv)
        x = x + self.drop(h)
        x = x + self.drop(self.fc2(nn.functional.gelu(self.fc1(self.ln2(x)))))
        return x, kv


def fourier_features(x: torch.Tensor, *, num_frequencies: int = 4) -> torch.Tensor:
    """``[x, sin(2^k x), cos(2^k x)]`` for k < num_frequencies (smooth embedding of coordinates).

    Shapes:
        x [..., C] -> [..., C * (1 + 2 * num_frequencies)]
    """
    freqs = 2.0 ** torch.arange(num_frequencies, device=x.device, dtype=x.dtype)  # [F]
    arg = x[..., None] * freqs  # [..., C, F]
    return torch.cat([x, arg.sin().flatten(-2), arg.cos().flatten(-2)], dim=-1)
