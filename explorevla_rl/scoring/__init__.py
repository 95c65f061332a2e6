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

from explorevla_rl.scoring.scorer import V1_KEYS, V2_KEYS, InvalidReason, PDMScorer

__all__ = ["V1_KEYS", "V2_KEYS", "InvalidReason", "PDMScorer"]
