"""A tiny transformer-style planner with the unified model's ``plan`` signature (tests only)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

from explorevla_rl import schema

FRAMES = 2  # T + 1
IMAGE_HW = (8, 8)


class TinyBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.q_proj, self.k_proj, self.v_proj = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.out_proj = nn.Linear(dim, dim)
        self.fc1, self.fc2 = nn.Linear(dim, 2 * dim), nn.Linear(2 * dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        attn = torch.softmax(self.q_proj(h) @ self.k_proj(h).transpose(-1, -2) / h.shape[-1] ** 0.5, dim=-1)
        x = x + self.out_proj(attn @ self.v_proj(h))
        return x + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm2(x))))


class TinyPlanner(nn.Module):
    """plan(image uint8 [N, 2, 3, 8, 8], state [N, 8], command [N]) -> (loc [N, 8, 3], log_std [N, 8, 3])."""

    def __init__(self, dim: int = 16, num_blocks: int = 2) -> None:
        super().__init__()
        self.image_proj = nn.Linear(FRAMES * 3, dim)
        self.state_proj = nn.Linear(schema.STATE_DIM, dim)
        self.command_emb = nn.Embedding(len(schema.Command), dim)
        self.queries = nn.Parameter(torch.randn(schema.NUM_POSES, dim) * 0.1)
        self.blocks = nn.ModuleList([TinyBlock(dim) for _ in range(num_blocks)])
        self.trajectory_head = nn.Linear(dim, 6)

    def lora_target_modules(self) -> list[str]:
        return ["q_proj", "k_proj", "v_proj", "out_proj", "fc1", "fc2"]

    def plan(self, image: torch.Tensor, state: torch.Tensor,
             command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = state.shape[0]
        pixels = image.float().div(255.0).mean(dim=(-1, -2)).reshape(n, -1)  # [N, (T+1) * 3]
        context = torch.stack([self.image_proj(pixels), self.state_proj(state), self.command_emb(command)], 1)
        x = torch.cat([context, self.queries.expand(n, -1, -1)], dim=1)  # [N, 3 + 8, D]
        for block in self.blocks:
            x = block(x)
        out = self.trajectory_head(x[:, -schema.NUM_POSES:])  # [N, 8, 6]
        loc, log_std = out.split(3, dim=-1)
        return loc, log_std.tanh() - 1.0


def tiny_observation(n: int = 6, *, seed: int = 0) -> TensorDict:
    """An observation TensorDict [n] with the schema's keys."""
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        schema.IMAGE_KEY: torch.randint(0, 256, (n, FRAMES, 3, *IMAGE_HW), dtype=torch.uint8, generator=g),
        schema.STATE_KEY: torch.randn(n, schema.STATE_DIM, generator=g),
        schema.COMMAND_KEY: torch.randint(0, len(schema.Command), (n,), generator=g),
    }, batch_size=[n])
