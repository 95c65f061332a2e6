"""NAVSIM-style result tables: per-scene PDM sub-scores -> means -> markdown and JSON.

Pure functions over the scorer's output (`explorevla_rl.scoring.PDMScorer`, a TensorDict of per-candidate
sub-scores). NAVSIM reports each metric as the mean over scenes of the per-scene value, and the PDMS
(v1) or EPDMS (v2) as the mean of the per-scene scores (not a score of the means); tables print them in
percent, JSON keeps fractions in [0, 1].

Best-of-N rows (the paper's dagger rows) pick, for each scene, the candidate with the highest score
among N samples; every sub-score of that row is the chosen candidate's.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.eval.tables import summarize, select_best, markdown_table
    >>> s = TensorDict({k: torch.tensor([[1.0, 0.5], [1.0, 1.0]], dtype=torch.float64)
    ...                 for k in ("nc", "dac", "ttc", "comfort", "ep")}, batch_size=[2, 2])
    >>> s["score"] = torch.tensor([[0.6, 0.2], [0.8, 0.9]], dtype=torch.float64)
    >>> best, index = select_best(s)
    >>> index.tolist(), best["score"].tolist()
    ([0, 1], [0.6, 0.9])
    >>> summarize(best, version="v1")["pdms"]
    0.75
    >>> print(markdown_table({"stage 1": summarize(best, version="v1")}, version="v1"))
    | Method | NC ↑ | DAC ↑ | TTC ↑ | Comf. ↑ | EP ↑ | PDMS ↑ |
    |---|---|---|---|---|---|---|
    | stage 1 | 100.0 | 100.0 | 100.0 | 100.0 | 100.0 | 75.0 |
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase

#: (scorer key, JSON name, table header), in the paper's column order
COLUMNS: dict[str, tuple[tuple[str, str, str], ...]] = {
    "v1": (("nc", "nc", "NC"), ("dac", "dac", "DAC"), ("ttc", "ttc", "TTC"), ("comfort", "comfort", "Comf."),
           ("ep", "ep", "EP"), ("score", "pdms", "PDMS")),
    "v2": (("nc", "nc", "NC"), ("dac", "dac", "DAC"), ("ddc", "ddc", "DDC"), ("tlc", "tlc", "TLC"),
           ("ep", "ep", "EP"), ("ttc", "ttc", "TTC"), ("lk", "lk", "LK"), ("hc", "hc", "HC"),
           ("ec", "ec", "EC"), ("score", "epdms", "EPDMS")),
}
#: scorer keys that are bookkeeping, not scores
_NOT_SCORES = ("invalid", "invalid_reason")


def _check_version(version: str) -> None:
    if version not in COLUMNS:
        raise ValueError(f"version={version!r} is not one of {tuple(COLUMNS)} (NAVSIM v1 PDMS or v2 EPDMS)")


def score_name(version: str) -> str:
    """``"pdms"`` for v1, ``"epdms"`` for v2: the JSON name of the headline score."""
    _check_version(version)
    return COLUMNS[version][-1][1]


def select_best(scores: TensorDictBase, *, key: str = "score") -> tuple[TensorDictBase, torch.Tensor]:
    """For each scene, the candidate with the highest ``key`` (ties: the first).

    Shapes:
        scores [B, G] -> (best [B], index int64 [B])
    """
    if scores.batch_dims != 2:
        raise ValueError(f"select_best needs scores with batch_size [B, G], got {list(scores.batch_size)}")
    if key not in scores:
        raise KeyError(f"scores have no {key!r} entry; keys are {sorted(scores.keys())}")
    values = scores[key].nan_to_num(nan=-math.inf)  # [B, G]
    index = values.argmax(dim=-1)  # [B]
    rows = torch.arange(scores.batch_size[0], device=index.device)
    return scores[rows, index], index


def summarize(scores: TensorDictBase, *, version: str = "v1") -> dict[str, Any]:
    """Means over scenes of every sub-score of one candidate per scene, in [0, 1].

    The headline score is named ``"pdms"`` (v1) or ``"epdms"`` (v2); metrics that are NaN for a scene
    (EC without a previous proposal) average over the scenes that have them, and are None when no scene
    has them. Also reports ``num_scenes`` and ``num_invalid``.

    Shapes:
        scores [B] (one candidate per scene) -> dict of floats
    """
    _check_version(version)
    if scores.batch_dims != 1:
        raise ValueError(f"summarize needs one candidate per scene (batch_size [B]), got "
                         f"{list(scores.batch_size)}; "
                         "use select_best or index the candidate dimension first")
    out: dict[str, Any] = {}
    rename = {"score": score_name(version)}
    for key in scores.keys():  # noqa: SIM118 (iterating a TensorDict walks its rows)
        if key in _NOT_SCORES or not isinstance(key, str):
            continue
        value = scores[key]
        if not isinstance(value, torch.Tensor) or value.dtype == torch.bool or not value.is_floating_point():
            continue
        name = rename.get(key, key)
        if key != "score" and name in rename.values():
            continue  # e.g. v2's "epdms" duplicates "score"
        finite = value.double()[~torch.isnan(value)]
        out[name] = float(finite.mean()) if finite.numel() else None
    out["num_scenes"] = int(scores.batch_size[0])
    out["num_invalid"] = int(scores["invalid"].sum()) if "invalid" in scores else 0
    return out


def paired_difference(new: torch.Tensor, base: torch.Tensor) -> dict[str, float | int]:
    """The mean per-scene difference ``new - base`` of two policies scored on the same scenes, its standard
    error, and how many scenes moved by more than one point (0.01) either way.

    Pairing removes what the scenes share (an easy scene is easy for both), so the standard error is that
    of the difference, not of either mean: the number to read a stage-2 gain against.

    Shapes:
        new, base [N] (per-scene scores in [0, 1], the same scenes in the same order) -> dict of scalars

    Example:
        >>> d = paired_difference(torch.tensor([0.9, 0.8, 1.0, 0.7]), torch.tensor([0.8, 0.8, 0.9, 0.7]))
        >>> round(d["delta"], 3), round(d["se"], 4), d["better"], d["worse"], d["num_scenes"]
        (0.05, 0.0289, 2, 0, 4)
    """
    if new.shape != base.shape or new.dim() != 1 or new.numel() == 0:
        raise ValueError(f"paired_difference needs two [N] score vectors of the same scenes (N >= 1), got "
                         f"{tuple(new.shape)} and {tuple(base.shape)}")
    diff = new.double() - base.double()  # [N]
    se = float(diff.std() / math.sqrt(diff.numel())) if diff.numel() > 1 else float("nan")
    return {"delta": float(diff.mean()), "se": se, "better": int((diff > 0.01).sum()),
            "worse": int((diff < -0.01).sum()), "num_scenes": int(diff.numel())}


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100.0 * value:.1f}"


def markdown_table(rows: Mapping[str, Mapping[str, Any]], *, version: str = "v1") -> str:
    """One markdown row per method (a `summarize` dict), the paper's columns, values in percent."""
    _check_version(version)
    columns = COLUMNS[version]
    lines = ["| Method | " + " | ".join(f"{header} ↑" for _, _, header in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for method, summary in rows.items():
        missing = [name for _, name, _ in columns if name not in summary]
        if missing:
            raise KeyError(f"row {method!r} lacks {missing}; was it summarized with version={version!r}?")
        lines.append(f"| {method} | " + " | ".join(_cell(summary[name]) for _, name, _ in columns) + " |")
    return "\n".join(lines)


def to_json(obj: Any) -> str:
    """JSON text with NaN written as null (JSON has no NaN)."""
    return json.dumps(_jsonable(obj), indent=2, sort_keys=False)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
