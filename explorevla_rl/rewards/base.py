"""The reward-term contract, and the helpers every term shares.

A reward term is any callable ``term(td, scenes) -> Tensor [N] float32`` with a ``name`` attribute:
``td`` is the step TensorDict ``[N]`` (observation keys and ``"action"`` at its root, as in
`explorevla_rl.schema`), ``scenes`` the `Scene` batch ``[N]`` of its rows (rows of one group share a
scene). Terms hold no state between calls.

A term may also report extra per-row entries (sub-scores, flags): subclass `RewardTerm`, list them in
``extra_outputs`` (name -> dtype) and return them from ``evaluate``. `RewardModule` writes the main value
and every extra under ``("next", "reward_terms", <name>)``.

A term says which of its entries is a driving-quality score (``quality_entry``, e.g. the PDMS) and which
an exploration bonus (``bonus_entry``); `RewardModule.parts` sums them into the reward's quality and bonus
parts, which training diagnostics read (`term_parts`). Both default to None: a term that is neither.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.rewards.base import RewardTerm, group_size_of
    >>> class Forward(RewardTerm):
    ...     name = "forward"
    ...     def __call__(self, td, scenes):
    ...         return td["action"][:, -1, 0].float()
    >>> td = TensorDict(action=torch.ones(4, 8, 3), group_id=torch.tensor([0, 0, 1, 1]), batch_size=[4])
    >>> Forward()(td, None)
    tensor([1., 1., 1., 1.])
    >>> Forward().evaluate(td, None)["forward"].shape
    torch.Size([4])
    >>> group_size_of(td)
    2
"""

from __future__ import annotations

from typing import ClassVar, Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene


@runtime_checkable
class RewardFn(Protocol):
    """What `RewardModule` accepts: a named callable ``(td [N], scenes [N]) -> Tensor [N] float32``.

    Example:
        >>> from explorevla_rl.rewards.module import RewardModule
        >>> def progress(td, scenes):
        ...     return td["action"][:, -1, 0]  # forward distance of the last pose
        >>> isinstance(progress, RewardFn)  # no `name` yet
        False
        >>> progress.name = "progress"
        >>> td = TensorDict(action=torch.ones(2, 8, 3), batch_size=[2])
        >>> isinstance(progress, RewardFn), RewardModule([progress])(td, None)["reward_terms", "progress"]
        (True, tensor([1., 1.]))
    """

    name: str

    def __call__(self, td: TensorDictBase, scenes: Scene) -> torch.Tensor: ...


class RewardTerm:
    """Base class for reward terms with extra outputs (optional: any `RewardFn` is a valid term).

    Subclasses set ``name`` and implement ``__call__``; those reporting more than one value per row
    override ``evaluate`` and declare the extra entries in ``extra_outputs``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class Zero(RewardTerm):
        ...     name = "zero"
        ...     def __call__(self, td, scenes):
        ...         return torch.zeros(td.shape[0])
        >>> Zero().outputs()
        {'zero': torch.float32}
    """

    name: str = ""
    #: extra per-row entries that ``evaluate`` writes beside ``name`` (entry name -> dtype)
    extra_outputs: ClassVar[dict[str, torch.dtype]] = {}
    #: the entry holding a driving-quality score (a PDMS), None when the term has none
    quality_entry: str | None = None
    #: the entry holding the exploration bonus this term adds to the reward, None when it adds none
    bonus_entry: str | None = None

    def __call__(self, td: TensorDictBase, scenes: Scene) -> torch.Tensor:
        return self.evaluate(td, scenes)[self.name]

    def evaluate(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        """The main value under ``name`` plus the ``extra_outputs``, each ``[N]``."""
        value = check_term_output(self(td, scenes), td.shape[0], name=self.name)
        return TensorDict({self.name: value}, batch_size=td.shape[:1])

    def outputs(self) -> dict[str, torch.dtype]:
        """Every entry this term writes (its ``name`` first) and its dtype."""
        return {self.name: torch.float32, **self.extra_outputs}

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"


def term_name(term: object) -> str:
    """The ``name`` of a term, with an error saying how to fix a term that has none."""
    name = getattr(term, "name", None)
    if not isinstance(name, str) or not name:
        raise TypeError(f"reward term {term!r} has no `name` (a non-empty str attribute); every term needs "
                        "one so that its value can be written under ('next', 'reward_terms', name)")
    return name


def term_outputs(term: object) -> dict[str, torch.dtype]:
    """The entries a term writes: `RewardTerm.outputs` or, for a plain callable, its name as float32."""
    if isinstance(term, RewardTerm):
        return term.outputs()
    return {term_name(term): torch.float32}


def term_parts(term: object) -> tuple[str | None, str | None]:
    """``(quality_entry, bonus_entry)`` of a term (None for a plain callable that does not set them).

    Example:
        >>> term_parts(lambda td, scenes: None)
        (None, None)
    """
    parts = (getattr(term, "quality_entry", None), getattr(term, "bonus_entry", None))
    entries = term_outputs(term) if any(parts) else {}
    for kind, entry in zip(("quality_entry", "bonus_entry"), parts):
        if entry is not None and entry not in entries:
            raise ValueError(f"reward term {term_name(term)!r} names {kind}={entry!r}, which is not one of "
                             f"its entries {sorted(entries)}")
    return parts


def evaluate_term(term: object, td: TensorDictBase, scenes: Scene) -> TensorDict:
    """Run one term; a plain callable's value is checked and wrapped as ``{name: value}``."""
    if isinstance(term, RewardTerm):
        out = term.evaluate(td, scenes)
        expected = set(term.outputs())
        if set(out.keys()) != expected:
            raise ValueError(f"reward term {term.name!r} returned entries {sorted(out.keys())}, but declares "
                             f"{sorted(expected)} (its name and `extra_outputs`)")
        return out
    name = term_name(term)
    value = check_term_output(term(td, scenes), td.shape[0], name=name)
    return TensorDict({name: value}, batch_size=td.shape[:1])


def check_term_output(value: object, num_rows: int, *, name: str) -> torch.Tensor:
    """Check a term's value is a tensor ``[N]`` and return it as float32."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"reward term {name!r} returned {type(value).__name__}; a term returns a float "
                        f"torch.Tensor of shape [{num_rows}] (one value per row)")
    if value.shape != (num_rows,):
        raise ValueError(f"reward term {name!r} returned shape {tuple(value.shape)}, expected ({num_rows},) "
                         "(one value per row; squeeze a trailing 1)")
    return value.to(torch.float32)


def group_size_of(td: TensorDictBase) -> int:
    """The group size G of a step TensorDict ``[N]`` from its ``"group_id"``, checked: the rows must be laid
    out as ``[B, G]`` flattened, each group's G rows adjacent and every group the same size (what
    `explorevla_rl.envs.SceneReplayEnv` writes). An id may come back in a later, non-adjacent group.

    Without ``"group_id"`` (or without rows) every row is its own group: 1. The GRPO loop checks each
    collected batch with this function once (`explorevla_rl.training.grpo`); the terms that score a
    group's rows together (`PDMReward`, `ExplorationBonus`) read G through it.

    Raises:
        ValueError: the ids are not in adjacent runs of one length (the message gives the run lengths).
    """
    if schema.GROUP_ID_KEY not in td:
        return 1
    gid = td.get(schema.GROUP_ID_KEY).reshape(-1)  # [N]
    n = gid.shape[0]
    if n == 0:
        return 1
    starts = torch.cat([gid.new_zeros(1), torch.nonzero(gid[1:] != gid[:-1]).flatten() + 1])  # [runs]
    lengths = torch.diff(torch.cat([starts, starts.new_full((1,), n)]))  # [runs] rows per run of one id
    g = int(lengths[0])
    if bool((lengths != g).any()):
        shown = lengths[:8].tolist()
        more = f" ... ({lengths.numel()} runs)" if lengths.numel() > 8 else ""
        raise ValueError(f"{schema.GROUP_ID_KEY!r} lays the {n} rows out in runs of {shown}{more} rows of "
                         "one id; a group's rows must be adjacent and every group the same size (rows "
                         "[B * G], i.e. [B, G] flattened, as SceneReplayEnv writes them): put each group's "
                         "rows together, or leave 'group_id' out to score every row on its own")
    return g
