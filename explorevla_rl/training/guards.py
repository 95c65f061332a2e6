"""Non-finite guards of the GRPO loop: find NaN/inf in a collected batch or in the loss outputs.

A collected batch is checked on its sampled trajectory (``action``), its log-probability
(``action_log_prob``), the policy's Gaussian (``loc``, ``scale``, when the actor wrote them), the
reward ``("next", "reward")`` and every ``("next", "reward_terms", *)`` entry; the loss outputs on every
``loss_*`` entry. A row is bad when any of its values is NaN or infinite. The loop skips a bad batch
(no update), counts it (``train/skipped_batches``) and warns with `NonFiniteBatchWarning`, whose message
names the step, each bad key, its number of bad rows and the first row indices.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.training.guards import find_non_finite, describe
    >>> td = TensorDict({"action": torch.zeros(4, 8, 3), "action_log_prob": torch.zeros(4),
    ...                  ("next", "reward"): torch.tensor([[0.0], [float("nan")], [1.0], [float("inf")]])},
    ...                 batch_size=[4])
    >>> found = find_non_finite(td)
    >>> [(f.key, f.bad_rows, f.first_rows) for f in found]
    [(('next', 'reward'), 2, [1, 3])]
    >>> describe(found, step=7)
    "step 7: non-finite values in ('next', 'reward') on 2 of 4 rows (first rows [1, 3])"
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from explorevla_rl import schema

__all__ = ["BATCH_KEYS", "NonFinite", "NonFiniteBatchWarning", "batch_keys", "describe", "find_non_finite",
           "non_finite_losses"]

#: always-checked entries of a collected batch (when present); reward terms are added by `batch_keys`
BATCH_KEYS: tuple[NestedKey, ...] = (schema.ACTION_KEY, schema.ACTION_LOG_PROB_KEY, "loc", "scale",
                                     schema.REWARD_KEY)
#: how many bad row indices a message lists
FIRST_ROWS = 5


class NonFiniteBatchWarning(RuntimeWarning):
    """A collected batch or a loss had NaN/inf values; the loop skipped it.

    Example:
        >>> import warnings
        >>> from tensordict import TensorDict
        >>> td = TensorDict(action=torch.zeros(2, 8, 3), batch_size=[2])
        >>> td["action"][1, 0, 0] = float("inf")
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("error", NonFiniteBatchWarning)  # stop a run at its first skipped batch
        ...     warnings.warn(describe(find_non_finite(td), step=3), NonFiniteBatchWarning)
        Traceback (most recent call last):
        ...
        explorevla_rl.training.guards.NonFiniteBatchWarning: step 3: non-finite values in 'action' on 1 ...
        >>> issubclass(NonFiniteBatchWarning, RuntimeWarning)
        True
    """


@dataclass(frozen=True)
class NonFinite:
    """One entry with non-finite values: its key, how many of ``rows`` rows are bad, the first of them.

    Example:
        >>> NonFinite(key="action", bad_rows=1, rows=8, first_rows=[3]).key
        'action'
    """

    key: NestedKey
    bad_rows: int
    rows: int
    first_rows: list[int]


def batch_keys(batch: TensorDictBase) -> list[NestedKey]:
    """The entries of ``batch`` to check: `BATCH_KEYS` present in it and every reward term."""
    present = set(batch.keys(include_nested=True, leaves_only=True))
    keys = [key for key in BATCH_KEYS if key in present]
    if schema.REWARD_TERMS_KEY in batch.keys(include_nested=True):
        terms = batch.get(schema.REWARD_TERMS_KEY)
        for key in sorted(terms.keys(include_nested=True, leaves_only=True), key=str):
            sub = (key,) if isinstance(key, str) else tuple(key)
            keys.append((*schema.REWARD_TERMS_KEY, *sub))
    return keys


def _bad_rows(value: torch.Tensor, rows: int) -> torch.Tensor:
    """Bool [rows]: rows with any non-finite value (bool/int entries are always finite)."""
    if not (value.is_floating_point() or value.is_complex()):
        return torch.zeros(rows, dtype=torch.bool, device=value.device)
    return ~torch.isfinite(value.reshape(rows, -1)).all(dim=-1)


def find_non_finite(batch: TensorDictBase, keys: Iterable[NestedKey] | None = None) -> list[NonFinite]:
    """Every checked entry of ``batch`` (``keys``, default `batch_keys`) that has a non-finite value.

    Rows are the flattened batch dimensions (a collector's ``[N, 1]`` counts ``N`` rows).

    Shapes:
        batch [*R] -> one `NonFinite` per bad entry, rows counted over ``prod(R)``
    """
    rows = batch.batch_size.numel()
    found = []
    for key in (batch_keys(batch) if keys is None else keys):
        bad = _bad_rows(batch.get(key), rows)  # [rows]
        count = int(bad.sum())
        if count:
            first = torch.nonzero(bad).reshape(-1)[:FIRST_ROWS].tolist()
            found.append(NonFinite(key=key, bad_rows=count, rows=rows, first_rows=first))
    return found


def non_finite_losses(outputs: Mapping[str, torch.Tensor]) -> list[NonFinite]:
    """The ``loss_*`` entries of a loss output that are not finite (each counted as one bad row)."""
    found = []
    for key, value in outputs.items():
        if key.startswith("loss_") and not bool(torch.isfinite(value.detach()).all()):
            found.append(NonFinite(key=key, bad_rows=1, rows=1, first_rows=[0]))
    return found


def describe(found: Sequence[NonFinite], *, step: int, what: str = "values") -> str:
    """One message naming the step and each bad entry (key, bad rows of all rows, first row indices)."""
    if not found:
        raise ValueError("describe needs at least one NonFinite entry")
    parts = [f"{f.key!r} on {f.bad_rows} of {f.rows} rows (first rows {f.first_rows})" for f in found]
    return f"step {step}: non-finite {what} in " + "; ".join(parts)
