"""Pure reward maths (no state, no TensorDicts).

Example:
    >>> import torch
    >>> from explorevla_rl.rewards.functional import safety_gated_reward
    >>> q = torch.tensor([0.95, 0.9, 0.5])
    >>> b = torch.tensor([1.0, 1.0, 1.0])
    >>> safety_gated_reward(q, b, delta=0.9, weight=0.5)
    tensor([1.4500, 0.9000, 0.5000])
"""

from __future__ import annotations

import torch


def safety_gate(quality: torch.Tensor, *, delta: float) -> torch.Tensor:
    """Where the exploration bonus is allowed: ``quality > delta`` (strict, as in the paper's eq. 7).

    Shapes:
        quality [...] -> bool [...]
    """
    return quality > delta


def safety_gated_reward(quality: torch.Tensor, bonus: torch.Tensor, *, delta: float,
                        weight: float) -> torch.Tensor:
    """The paper's equation 7: ``R = Q + weight * b`` if ``Q > delta`` else ``R = Q``.

    The bonus of a row whose gate is shut never reaches the reward (not even a NaN bonus).

    Shapes:
        quality [...], bonus [...] -> [...] (dtype of ``quality``)
    """
    gate = safety_gate(quality, delta=delta)
    return torch.where(gate, quality + weight * bonus.to(quality.dtype), quality)
