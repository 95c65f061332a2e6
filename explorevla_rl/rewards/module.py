"""`RewardModule`: compose reward terms into the env's reward and its logged parts.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.rewards.module import RewardModule
    >>> fwd = lambda td, scenes: td["action"][:, -1, 0]
    >>> fwd.name = "forward"
    >>> module = RewardModule([fwd])
    >>> out = module(TensorDict(action=torch.ones(2, 8, 3), batch_size=[2]), None)
    >>> out["reward"].shape, out["reward_terms", "forward"], out["reward_terms", "gate_open"]
    (torch.Size([2, 1]), tensor([1., 1.]), tensor([False, False]))
    >>> bad = torch.ones(2, 8, 3)
    >>> bad[1, 3, 0] = float("nan")
    >>> out = module(TensorDict(action=bad, batch_size=[2]), None)
    >>> out["reward"].squeeze(-1), out["reward_terms", "invalid"]
    (tensor([1., 0.]), tensor([False,  True]))
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded

from explorevla_rl import schema
from explorevla_rl.rewards.base import RewardFn, evaluate_term, term_name, term_outputs, term_parts
from explorevla_rl.scenes.scene import Scene

GATE_OPEN = schema.GATE_OPEN_TERM
INVALID = schema.INVALID_TERM


class RewardParts(NamedTuple):
    """The reward's driving-quality part and exploration-bonus part, each ``[N]`` or None (no such term).

    Example:
        >>> RewardParts(quality=None, bonus=None).quality is None
        True
    """

    quality: torch.Tensor | None
    bonus: torch.Tensor | None


class RewardModule:
    """Sum of weighted reward terms; every term's entries are kept for logging.

    ``reward = sum_i weights[i] * terms[i](td, scenes)`` (weights default to 1). The output holds
    ``"reward"`` float32 ``[N, 1]`` and ``"reward_terms"``: each term's value under its name, each
    term's extra entries (sub-scores, ...), ``"gate_open"`` bool ``[N]`` (from the safety-gated term;
    all False when no term gates a bonus) and ``"invalid"`` bool ``[N]`` (from the scorer; when no term
    reports it, the rows whose action has a non-finite value). Entry names must be unique.
    Rows whose ``"action"`` is not finite get reward 0 whatever the terms say, so that one NaN
    trajectory never poisons a batch.

    `parts` splits the reward into its quality part (the weighted sum of the terms' ``quality_entry``,
    e.g. the PDMS) and its bonus part (their ``bonus_entry``), for the diagnostics that compare them; a
    reward with no quality term (e.g. comfort alone) has quality part None and trains all the same.

    Shapes:
        td [N], scenes [N] -> TensorDict [N]: reward [N, 1], reward_terms/<entry> [N]

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> a = lambda td, scenes: torch.ones(td.shape[0])
        >>> a.name = "a"
        >>> b = lambda td, scenes: torch.full((td.shape[0],), 2.0)
        >>> b.name = "b"
        >>> RewardModule([a, b], weights=[1.0, 0.25])(TensorDict(batch_size=[3]), None)["reward"].squeeze(-1)
        tensor([1.5000, 1.5000, 1.5000])
        >>> sorted(RewardModule([a, b]).outputs())
        ['a', 'b', 'gate_open', 'invalid']
        >>> RewardModule([a, b]).parts(TensorDict(a=torch.ones(3), b=torch.ones(3), batch_size=[3]))
        RewardParts(quality=None, bonus=None)
    """

    def __init__(self, terms: Sequence[RewardFn], *, weights: Sequence[float] | None = None) -> None:
        terms = list(terms)
        if not terms:
            raise ValueError("RewardModule needs at least one reward term (e.g. PDMReward('v1'))")
        if weights is None:
            weights = [1.0] * len(terms)
        if len(weights) != len(terms):
            raise ValueError(f"RewardModule got {len(terms)} terms but {len(weights)} weights; give one "
                             "weight per term")
        self.terms = terms
        self.weights = [float(w) for w in weights]
        self.names = [term_name(t) for t in terms]
        self._outputs: dict[str, torch.dtype] = {}
        owners: dict[str, str] = {}
        for term, name in zip(terms, self.names):
            for key, dtype in term_outputs(term).items():
                if key in owners:
                    raise ValueError(f"reward entry {key!r} is written by both {owners[key]!r} and {name!r}; "
                                     "reward-term entries must have unique names (rename one term)")
                owners[key] = name
                self._outputs[key] = dtype
        #: (entry, weight) of every term's quality and bonus entries, in term order
        self.quality_entries: list[tuple[str, float]] = []
        self.bonus_entries: list[tuple[str, float]] = []
        for term, weight in zip(terms, self.weights):
            quality, bonus = term_parts(term)
            if quality is not None:
                self.quality_entries.append((quality, weight))
            if bonus is not None:
                self.bonus_entries.append((bonus, weight))
        self._has_gate = GATE_OPEN in self._outputs
        self._has_invalid = INVALID in self._outputs
        self._outputs.setdefault(GATE_OPEN, torch.bool)
        self._outputs.setdefault(INVALID, torch.bool)

    def bind_source(self, source: object) -> None:
        """Tell every term (and the parts of gated terms) that defines ``bind_source`` which scene source its
        rows' ``"scene_index"`` refers to (`SceneReplayEnv` does this with its own source)."""
        for term in self.terms:
            for part in (term, getattr(term, "quality", None), getattr(term, "bonus", None)):
                if callable(getattr(part, "bind_source", None)):
                    part.bind_source(source)

    def outputs(self) -> dict[str, torch.dtype]:
        """Every entry written under ``"reward_terms"`` and its dtype."""
        return dict(self._outputs)

    def parts(self, terms: TensorDictBase) -> RewardParts:
        """The quality and bonus parts of the rewards whose ``reward_terms`` are ``terms``.

        ``quality = sum of weight * entry`` over the terms' ``quality_entry`` (the PDMS of `PDMReward`,
        of a `SafetyGatedReward`'s quality term), ``bonus`` likewise over ``bonus_entry`` (an
        `ExplorationBonus`, a gated term's ``"bonus_contribution"``); None where no term has one.

        Shapes:
            terms [N] (``("next", "reward_terms")`` of the rows) -> (quality [N] | None, bonus [N] | None)
        """
        def weighted_sum(entries: list[tuple[str, float]]) -> torch.Tensor | None:
            if not entries:
                return None
            return sum(weight * terms.get(entry).to(torch.float32) for entry, weight in entries)

        return RewardParts(quality=weighted_sum(self.quality_entries), bonus=weighted_sum(self.bonus_entries))

    def __call__(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        n = td.shape[0]
        terms = TensorDict(batch_size=[n])
        reward = None
        for term, name, weight in zip(self.terms, self.names, self.weights):
            out = evaluate_term(term, td, scenes)
            terms.update(out)
            value = out[name] * weight
            reward = value if reward is None else reward + value
        reward = reward.to(torch.float32)
        if not self._has_gate:
            terms.set(GATE_OPEN, torch.zeros(n, dtype=torch.bool, device=reward.device))
        if schema.ACTION_KEY in td:
            non_finite = ~torch.isfinite(td.get(schema.ACTION_KEY)).flatten(1).all(-1)  # [N]
            non_finite = non_finite.to(reward.device)
            reward = torch.where(non_finite, torch.zeros_like(reward), reward)
        else:
            non_finite = torch.zeros(n, dtype=torch.bool, device=reward.device)
        if not self._has_invalid:
            terms.set(INVALID, non_finite)
        return TensorDict(reward=reward.unsqueeze(-1), reward_terms=terms, batch_size=[n])

    def reward_spec(self, batch_shape: torch.Size | Sequence[int], *, device: torch.device | str | None = None
                    ) -> Composite:
        """The TorchRL reward spec: ``reward`` float32 ``[*batch, 1]``, the env's only reward key."""
        shape = torch.Size(batch_shape)
        return Composite(reward=Unbounded(shape=(*shape, 1), dtype=torch.float32, device=device),
                         shape=shape, device=device)

    def terms_spec(self, batch_shape: torch.Size | Sequence[int], *, device: torch.device | str | None = None
                   ) -> Composite:
        """The spec of ``reward_terms`` (each entry ``[*batch]``): an observation of the env, as TorchRL's
        ``RewardSum`` makes its ``episode_reward``, so that ``env.reward_key`` stays ``"reward"``."""
        shape = torch.Size(batch_shape)
        leaves = {}
        for key, dtype in self._outputs.items():
            if dtype == torch.bool:
                leaves[key] = Categorical(2, shape=shape, dtype=torch.bool, device=device)
            else:
                leaves[key] = Unbounded(shape=shape, dtype=dtype, device=device)
        return Composite(leaves, shape=shape, device=device)

    def __repr__(self) -> str:
        return f"RewardModule(terms={self.terms!r}, weights={self.weights})"
