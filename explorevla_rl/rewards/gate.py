"""The safety-gated reward of the paper (equation 7): the exploration bonus counts only on safe rows.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.rewards.gate import SafetyGatedReward
    >>> quality = lambda td, scenes: td["q"]
    >>> quality.name = "q"
    >>> bonus = lambda td, scenes: torch.ones(td.shape[0])
    >>> bonus.name = "b"
    >>> td = TensorDict(q=torch.tensor([0.95, 0.5]), batch_size=[2])
    >>> out = SafetyGatedReward(quality=quality, bonus=bonus).evaluate(td, None)
    >>> out["safety_gated"], out["gate_open"]
    (tensor([1.4500, 0.5000]), tensor([ True, False]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from explorevla_rl import defaults, schema
from explorevla_rl.rewards.base import RewardTerm, evaluate_term, term_name, term_outputs, term_parts
from explorevla_rl.rewards.functional import safety_gate, safety_gated_reward
from explorevla_rl.scenes.scene import Scene


class SafetyGatedReward(RewardTerm):
    """``R = Q + weight * b`` if ``Q > delta`` else ``Q`` (paper eq. 7), with the parts reported.

    ``quality`` (e.g. ``PDMReward("v1")``) and ``bonus`` (e.g. ``ExplorationBonus(model, normalizer)``)
    are reward terms; their own entries (``"pdms"``, ``"invalid"``, ``"bonus"``, ...) are passed through,
    plus ``"gate_open"`` (bool: the bonus was added) and ``"bonus_contribution"`` (``weight * b`` where
    the gate is open, else 0), so that training can log how often the gate opens and how much of the
    reward the bonus gives. The bonus is computed for every row (one batched call), then gated. Its
    quality part is the quality term's (``quality_entry``) and its bonus part ``"bonus_contribution"``.

    Shapes:
        td [N], scenes [N] -> entries [N] (float32; ``gate_open`` bool)

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = lambda td, scenes: torch.tensor([0.91, 0.90])
        >>> q.name = "pdms"
        >>> b = lambda td, scenes: torch.tensor([0.2, 0.2])
        >>> b.name = "bonus"
        >>> gated = SafetyGatedReward(quality=q, bonus=b, delta=0.9, weight=0.5)
        >>> gated(TensorDict(batch_size=[2]), None)
        tensor([1.0100, 0.9000])
    """

    name = schema.SAFETY_GATED_TERM
    bonus_entry = schema.BONUS_CONTRIBUTION_TERM

    def __init__(self, *, quality: object, bonus: object, delta: float = defaults.SAFETY_DELTA,
                 weight: float = defaults.BONUS_WEIGHT, name: str = schema.SAFETY_GATED_TERM) -> None:
        self.quality = quality
        self.bonus = bonus
        self.delta = float(delta)
        self.weight = float(weight)
        self.name = name
        self._quality_name = term_name(quality)
        self._bonus_name = term_name(bonus)
        extras: dict[str, torch.dtype] = {}
        for part in (quality, bonus):
            for key, dtype in term_outputs(part).items():
                if key in extras or key in (name, schema.GATE_OPEN_TERM, schema.BONUS_CONTRIBUTION_TERM):
                    raise ValueError(f"SafetyGatedReward: entry {key!r} is written by more than one part "
                                     f"(quality {self._quality_name!r}, bonus {self._bonus_name!r}); "
                                     "give the parts distinct names")
                extras[key] = dtype
        self.extra_outputs = {**extras, schema.GATE_OPEN_TERM: torch.bool,
                              schema.BONUS_CONTRIBUTION_TERM: torch.float32}
        # the gated value is the quality where the gate is shut: the quality term's score is the quality part
        self.quality_entry = term_parts(quality)[0] or self._quality_name

    def evaluate(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        q_out = evaluate_term(self.quality, td, scenes)
        b_out = evaluate_term(self.bonus, td, scenes)
        q = q_out[self._quality_name]  # [N]
        b = b_out[self._bonus_name]  # [N]
        reward = safety_gated_reward(q, b, delta=self.delta, weight=self.weight)
        gate = safety_gate(q, delta=self.delta)
        out = q_out.update(b_out)
        out.set(self.name, reward.to(torch.float32))
        out.set(schema.GATE_OPEN_TERM, gate)
        contribution = torch.where(gate, self.weight * b, torch.zeros_like(b)).float()
        out.set(schema.BONUS_CONTRIBUTION_TERM, contribution)
        return out

    def __repr__(self) -> str:
        return (f"SafetyGatedReward(quality={self.quality!r}, bonus={self.bonus!r}, delta={self.delta}, "
                f"weight={self.weight})")
