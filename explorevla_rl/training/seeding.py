"""The random streams of a GRPO run: one seed per step, split into the streams each part draws from.

Both loops (`explorevla_rl.training.grpo`, `explorevla_rl.training.closed_loop_grpo`) draw a step's scenes
from ``step_seed(seed, step)`` and its sampling noise and minibatch order from
``distributed.split_seed(step_seed, stream)``, so that a resumed run and every ``torchrun`` rank draw what
one uninterrupted process would.

Example:
    >>> step_seed(0, 1) != step_seed(0, 2) != step_seed(1, 1)
    True
    >>> seed_everything(3); a = torch.rand(1); seed_everything(3)
    >>> bool(torch.equal(a, torch.rand(1)))
    True
"""

from __future__ import annotations

import random

import numpy as np
import torch

from explorevla_rl.seeds import offset_seed

__all__ = ["NOISE_STREAM", "PROBE_STREAM", "SHUFFLE_STREAM", "seed_everything", "step_seed"]

#: streams of `distributed.split_seed` derived from a step's seed (the scene draw uses the step seed itself)
NOISE_STREAM, SHUFFLE_STREAM, PROBE_STREAM = 1, 2, 3


def step_seed(seed: int, step: int) -> int:
    """The seed of step ``step``'s scene draw (`offset_seed` with offset ``7919 * step``; below 2**62)."""
    return offset_seed(seed, int(step) * 7_919)


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
