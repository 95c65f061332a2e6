"""NAVSIM PDMS (v1.1) and EPDMS (v2.2) in pure torch, batched over scenes and candidates.

`PDMScorer` is the entry point; the sub-metrics are pure functions in `explorevla_rl.scoring.metrics`,
the geometry in `explorevla_rl.scoring.geometry`, the simulation in `explorevla_rl.scoring.simulation`,
the weights of the final scores in `explorevla_rl.scoring.aggregate`, the path of a call's rows
from poses to output columns in `explorevla_rl.scoring.pipeline`, and invalid proposals' reason codes in
`explorevla_rl.scoring.validity`.

Example:
    >>> from explorevla_rl.scoring import PDMScorer, InvalidReason
    >>> PDMScorer("v1").version, int(InvalidReason.NON_FINITE)
    ('v1', 1)
"""

from __future__ import annotations

import importlib

# loaded on first use, so that importing a light submodule (`parallel`, the CLI's `commands`) stays light
_EXPORTS = {name: "explorevla_rl.scoring.scorer" for name in ("V1_KEYS", "V2_KEYS", "InvalidReason",
                                                              "PDMScorer")}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
