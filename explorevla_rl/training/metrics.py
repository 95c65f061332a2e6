"""The scalars a GRPO step logs (defined in docs/metrics.md, "Training scalars"), and a policy timer.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.training.metrics import reward_scalars
    >>> rows = TensorDict({("next", "reward"): torch.tensor([[1.0], [0.5]]),
    ...                    ("next", "reward_terms", "pdms"): torch.tensor([1.0, 0.5]),
    ...                    ("next", "reward_terms", "gate_open"): torch.tensor([True, False]),
    ...                    "group_id": torch.tensor([0, 0]), "advantage": torch.tensor([1.0, -1.0])},
    ...                   batch_size=[2])
    >>> s = reward_scalars(rows, quality=rows["next", "reward_terms", "pdms"], bonus=None)
    >>> s["reward/total"], s["reward/pdms"], s["reward/gate_open"], s["advantage/bonus_share"]
    (0.75, 0.75, 0.5, 0.0)
    >>> "advantage/bonus_share" in reward_scalars(rows, quality=None, bonus=None)  # n/a: no quality term
    False
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from explorevla_rl import schema
from explorevla_rl.training import functional as F
from explorevla_rl.training.stopwatch import Stopwatch


def reward_scalars(rows: TensorDictBase, *, quality: torch.Tensor | None,
                   bonus: torch.Tensor | None) -> dict[str, float]:
    """Means of the reward and of every reward term, the gate-open fraction, and advantage diagnostics.

    Float terms are averaged (``reward/<name>``); bool terms (``gate_open``, ``invalid``) give the
    fraction of rows where they are True. ``quality`` and ``bonus`` are the reward's parts
    (`RewardModule.parts`); ``advantage/bonus_share`` needs the quality part and is not logged (n/a)
    when the reward has none; a reward with no bonus part has share 0.

    Shapes:
        rows [N] with ("next", "reward") [N, 1], ("next", "reward_terms", *) [N], "group_id" [N],
        "advantage" [N, 1] or [N]; quality, bonus [N] or None
    """
    out: dict[str, float] = {"reward/total": float(rows.get(schema.REWARD_KEY).float().mean())}
    terms = rows.get(schema.REWARD_TERMS_KEY)
    for key in sorted(terms.keys(include_nested=True, leaves_only=True), key=str):
        value = terms.get(key)
        name = key if isinstance(key, str) else "/".join(key)
        out[f"reward/{name}"] = float(value.double().mean())
    group_id = rows.get(schema.GROUP_ID_KEY)
    if quality is not None:
        bonus = torch.zeros_like(quality) if bonus is None else bonus
        out["advantage/bonus_share"] = float(F.bonus_share(quality, bonus, group_id))
    out["advantage/zero_variance_groups"] = float(F.zero_variance_fraction(
        rows.get(schema.REWARD_KEY).reshape(-1), group_id))
    if schema.ADVANTAGE_KEY in rows:
        out["advantage/abs_mean"] = float(rows.get(schema.ADVANTAGE_KEY).abs().mean())
    return out


def exploration_scalars(rows: TensorDictBase, *, group_size: int) -> dict[str, float]:
    """How the G samples of a group spread, per axis, and the best reward of a group.

    ``explore/std_x_m``, ``explore/std_y_m``, ``explore/std_heading_rad``: the standard deviation over a
    group's samples of each coordinate, averaged over poses and groups; ``reward/best_of_group``: the
    mean over groups of the highest reward.

    Shapes:
        rows [N] (N = B * G, groups adjacent) with "action" [N, P, 3] and ("next", "reward") [N, 1]
    """
    action = rows.get(schema.ACTION_KEY).float()
    groups = action.shape[0] // group_size
    spread = action.reshape(groups, group_size, *action.shape[1:]).std(dim=1)  # [B, P, 3]
    reward = rows.get(schema.REWARD_KEY).reshape(groups, group_size).float()  # [B, G]
    return {"explore/std_x_m": float(spread[..., 0].mean()), "explore/std_y_m": float(spread[..., 1].mean()),
            "explore/std_heading_rad": float(spread[..., 2].mean()),
            "reward/best_of_group": float(reward.max(dim=1).values.mean())}


#: GRPOLoss outputs -> logged names
_LOSS_NAMES = {"loss_objective": "loss/objective", "loss_kl": "loss/kl", "loss_entropy": "loss/entropy",
               "loss_hold": "loss/hold", "loss_bc": "loss/bc", "hold_m": "policy/hold_m",
               "bc_error": "policy/bc_error", "kl_ref": "policy/kl_ref", "kl_approx": "policy/kl_approx",
               "clip_fraction": "policy/clip_fraction",
               "ess": "policy/ess", "entropy": "policy/entropy", "ratio_mean": "policy/ratio_mean",
               "ratio_max": "policy/ratio_max"}


def loss_scalars(outputs: Sequence[TensorDictBase], grad_norms: Sequence[torch.Tensor]) -> dict[str, float]:
    """Means over a step's minibatch updates of the loss outputs and of the pre-clip gradient norm.

    ``policy/ratio_max`` is the maximum over the updates, every other entry the mean.
    """
    if not outputs:
        raise ValueError("loss_scalars needs the outputs of at least one minibatch update")
    out: dict[str, float] = {}
    for key, name in _LOSS_NAMES.items():
        values = [float(o.get(key)) for o in outputs if key in o]
        if values:
            out[name] = max(values) if key == "ratio_max" else sum(values) / len(values)
    parts = ("loss/objective", "loss/kl", "loss/entropy", "loss/hold", "loss/bc")
    out["loss/total"] = sum(out.get(n, 0.0) for n in parts)
    out["optim/grad_norm"] = float(torch.stack([g.detach().float().cpu() for g in grad_norms]).mean())
    return out


def perf_scalars(watch: Stopwatch, *, scenes: int) -> dict[str, float]:
    """The ``perf/*`` scalars of a step from its `Stopwatch` phases ``collect``, ``sample`` (the policy's
    forward inside ``collect``), ``update`` and ``comm`` (the loop's collectives), for ``scenes`` scenes.

    Example:
        >>> watch = Stopwatch()
        >>> watch.add("collect", 3.0); watch.add("sample", 1.0); watch.add("update", 1.0)
        >>> s = perf_scalars(watch, scenes=8)
        >>> s["perf/env_s"], s["perf/comm_s"], s["perf/scenes_per_s"]
        (2.0, 0.0, 2.0)
    """
    collect_s, sample_s, update_s = watch.seconds("collect"), watch.seconds("sample"), watch.seconds("update")
    return {"perf/collect_s": collect_s, "perf/sample_s": sample_s,
            "perf/env_s": max(collect_s - sample_s, 0.0), "perf/update_s": update_s,
            "perf/comm_s": watch.seconds("comm"),
            "perf/scenes_per_s": scenes / max(collect_s + update_s, 1e-9)}


class ForwardTimer:
    """Wall time spent in a module's forward calls, accumulated until `reset` (CUDA-synchronised).

    Example:
        >>> import torch
        >>> timer = ForwardTimer(torch.nn.Linear(2, 2))
        >>> _ = timer.module(torch.ones(1, 2))
        >>> timer.seconds > 0, timer.calls
        (True, 1)
        >>> timer.remove()
    """

    def __init__(self, module: nn.Module) -> None:
        self.module = module
        self.seconds = 0.0
        self.calls = 0
        self._start: float | None = None
        self._handles = [module.register_forward_pre_hook(self._pre),
                         module.register_forward_hook(self._post)]

    @staticmethod
    def _sync() -> None:
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            torch.cuda.synchronize()

    def _pre(self, module: nn.Module, args: object) -> None:
        self._sync()
        self._start = time.perf_counter()

    def _post(self, module: nn.Module, args: object, output: object) -> None:
        self._sync()
        if self._start is not None:
            self.seconds += time.perf_counter() - self._start
            self.calls += 1
            self._start = None

    def reset(self) -> None:
        self.seconds, self.calls = 0.0, 0

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
