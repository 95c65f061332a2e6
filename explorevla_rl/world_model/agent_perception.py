"""`AgentPerception`: the agents ahead of the ego, as the front camera shows them.

A small convolutional network that reads the latest front-camera frames (the current one and its
differences to the earlier ones, by default) and the ego status and predicts the agent features of
`explorevla_rl.scenes.privileged` (distance and closing speed of the two nearest agents in the ego's
corridor ahead, the number of agents within 30 m). It is trained by supervision on the logged agents of
labelled scenes (`explorevla_rl.training.perception`), like the auxiliary detection heads of end-to-end
driving models; at run time it reads only the camera and the ego status, so a policy that reads its
output stays camera-only.

Why it exists: a residual GRPO head that reads the true agent features gains about one PDMS point more
than one that reads the ego status alone, while the stage-1 planner's own features predict the nearest
agent's distance poorly (`benchmarks/results/training.md`, round 6). `ResidualPlanner(perception=...)`
gives the head what this network sees. A closing speed is a change of a few pixels between frames: it
is read from four frames (``scenes generate --past-frames 3``) and thousands of labelled scenes, not from
two frames of the 800 training scenes (round 7).

Example:
    >>> import torch
    >>> from explorevla_rl import schema
    >>> from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
    >>> net = AgentPerception(AgentPerceptionConfig(image_hw=(32, 48), channels=(4, 8), hidden=8))
    >>> image = torch.zeros(3, 2, 3, 32, 48, dtype=torch.uint8)   # [N, T+1, 3, H, W]
    >>> agents = net(image, torch.zeros(3, schema.STATE_DIM))
    >>> agents.shape, agents.shape[1] == len(schema.PRIVILEGED_AGENT_FEATURES)
    (torch.Size([3, 5]), True)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from explorevla_rl import schema
from explorevla_rl.choices import PERCEPTION_INPUTS

__all__ = ["AgentPerception", "AgentPerceptionConfig"]


@dataclass(frozen=True)
class AgentPerceptionConfig:
    """Shape of an `AgentPerception` network.

    Args:
        image_hw: the frames' (height, width) in pixels.
        frames: how many of the latest frames it reads (2: the current one and the one before, so that a
            closing speed can be seen; the scenes' whole history, up to 4, when `train_agent_perception`
            chooses).
        inputs: what the first convolution sees, one of `choices.PERCEPTION_INPUTS`: ``"frames"``, the
            frames stacked as channels; ``"differences"``, the current frame, then its difference to each
            earlier frame (the motion a closing speed is read from, made explicit).
        channels: output channels of the stride-2 convolutions, in order (the first has a 5 x 5 kernel,
            the others 3 x 3).
        hidden: width of the hidden layer between the flattened feature map (with the ego status) and the
            outputs.

    Example:
        >>> AgentPerceptionConfig(image_hw=[32, 48]).image_hw         # stored as a tuple
        (32, 48)
        >>> AgentPerceptionConfig(frames=0)
        Traceback (most recent call last):
        ...
        ValueError: AgentPerceptionConfig.frames must be an int >= 1, got 0
    """

    image_hw: tuple[int, int] = (64, 112)
    frames: int = 2
    inputs: str = "differences"
    channels: tuple[int, ...] = (16, 32, 32, 16)
    hidden: int = 64

    def __post_init__(self) -> None:
        hw = tuple(self.image_hw)
        if len(hw) != 2 or any(not isinstance(v, int) or v < 1 for v in hw):
            raise ValueError(f"AgentPerceptionConfig.image_hw must be two positive ints (height, width), "
                             f"got {self.image_hw!r}")
        if not isinstance(self.frames, int) or self.frames < 1:
            raise ValueError(f"AgentPerceptionConfig.frames must be an int >= 1, got {self.frames!r}")
        if self.inputs not in PERCEPTION_INPUTS:
            raise ValueError(f"AgentPerceptionConfig.inputs must be one of {PERCEPTION_INPUTS}, got "
                             f"{self.inputs!r}")
        channels = tuple(self.channels)
        if not channels or any(not isinstance(c, int) or c < 1 for c in channels):
            raise ValueError(f"AgentPerceptionConfig.channels must be one or more positive ints, got "
                             f"{self.channels!r}")
        if not isinstance(self.hidden, int) or self.hidden < 1:
            raise ValueError(f"AgentPerceptionConfig.hidden must be an int >= 1, got {self.hidden!r}")
        object.__setattr__(self, "image_hw", hw)
        object.__setattr__(self, "channels", channels)

    def to_dict(self) -> dict[str, object]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


class AgentPerception(nn.Module):
    """``(image, ego status) -> agent features`` in the units of `schema.PRIVILEGED_AGENT_FEATURES`.

    The outputs are learnt standardized (``target_mean``, ``target_std``: buffers set by training and
    saved with the weights) and returned in metres, metres per second and counts.

    Shapes:
        image uint8 [N, T+1, 3, H, W] (``T + 1 >= config.frames``), state [N, S] (the ego status,
        `schema.STATE_FEATURES`) -> float32 [N, 5]

    Example:
        >>> import torch
        >>> net = AgentPerception(AgentPerceptionConfig(image_hw=(16, 16), channels=(4,), hidden=4))
        >>> _ = net.target_mean.fill_(30.0)      # training sets the targets' mean and std
        >>> _ = torch.nn.init.zeros_(net.mlp[-1].weight), torch.nn.init.zeros_(net.mlp[-1].bias)
        >>> net(torch.zeros(1, 2, 3, 16, 16, dtype=torch.uint8), torch.zeros(1, 8)).tolist()
        [[30.0, 30.0, 30.0, 30.0, 30.0]]
    """

    def __init__(self, config: AgentPerceptionConfig | None = None) -> None:
        super().__init__()
        self.config = config or AgentPerceptionConfig()
        c = self.config
        layers: list[nn.Module] = []
        width = 3 * c.frames
        for i, out in enumerate(c.channels):
            kernel = 5 if i == 0 else 3
            layers += [nn.Conv2d(width, out, kernel, stride=2, padding=kernel // 2), nn.ReLU()]
            width = out
        self.conv = nn.Sequential(*layers)
        h, w = c.image_hw
        for _ in c.channels:  # each stride-2 convolution halves a side, rounding up
            h, w = (h + 1) // 2, (w + 1) // 2
        self.mlp = nn.Sequential(nn.Linear(width * h * w + schema.STATE_DIM, c.hidden), nn.ReLU(),
                                 nn.Linear(c.hidden, schema.PRIVILEGED_AGENTS_DIM))
        self.register_buffer("state_scale", torch.tensor(schema.STATE_FEATURE_SCALES), persistent=False)
        self.register_buffer("target_mean", torch.zeros(schema.PRIVILEGED_AGENTS_DIM))
        self.register_buffer("target_std", torch.ones(schema.PRIVILEGED_AGENTS_DIM))

    def standardized(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The raw outputs: the features minus ``target_mean``, over ``target_std``. Shapes: -> [N, 5]."""
        c = self.config
        if image.dtype != torch.uint8 or image.ndim != 5 or image.shape[1] < c.frames or image.shape[2] != 3 \
                or tuple(image.shape[-2:]) != c.image_hw:
            raise ValueError(f"AgentPerception reads uint8 frames [N, T+1 >= {c.frames}, 3, "
                             f"{c.image_hw[0]}, {c.image_hw[1]}] ({schema.IMAGE_KEY}), got "
                             f"{image.dtype} {tuple(image.shape)}")
        if state.shape != (image.shape[0], schema.STATE_DIM):
            raise ValueError(f"AgentPerception reads the ego status [N, {schema.STATE_DIM}] "
                             f"(schema.STATE_FEATURES) for N = {image.shape[0]} frames, got "
                             f"{tuple(state.shape)}")
        x = image[:, -c.frames:].to(self.target_mean.dtype) / 255.0  # [N, frames, 3, H, W]
        if c.inputs == "differences":  # the current frame, then current - each earlier one
            x = torch.cat([x[:, -1:], x[:, -1:] - x[:, :-1]], dim=1)  # [N, frames, 3, H, W]
        x = x.flatten(1, 2)  # [N, frames * 3, H, W]
        ego = state.to(x.dtype) / self.state_scale  # [N, S], order 1
        return self.mlp(torch.cat([self.conv(x).flatten(1), ego], dim=1))  # [N, 5]

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.standardized(image, state) * self.target_std + self.target_mean
