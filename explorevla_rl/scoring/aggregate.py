"""How sub-scores combine into PDMS (v1.1) and EPDMS (v2.2), and the v2.2 human filter (pure torch).

* v1: ``NC * DAC * (5 EP + 5 TTC + 2 C) / 12`` (NAVSIM v1.1 ``PDMScorerConfig``; the driving-direction
  weight is 0, so DDC is reported but not scored).
* v2: ``NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16``, or ``/ 14`` without EC (no
  previous frame). With the human filter (`metrics.human_filter`), the sub-scores in `FILTERED` that the
  scene's logged human trajectory scores 0 count as 1.

Every weight lives here; the scorer and PDM-Closed's proposal selection both read them.

Example:
    >>> import torch
    >>> one, half = torch.ones(1, dtype=torch.float64), torch.full((1,), 0.5, dtype=torch.float64)
    >>> pdms_v1(one, ep=half, ttc=one, comfort=one).tolist()  # (5 * 0.5 + 5 + 2) / 12
    [0.7916666666666666]
    >>> sub = dict(nc=one, dac=one, ddc=one, tlc=one, ep=half, ttc=one, lk=one, hc=one)
    >>> epdms(sub, ec=torch.full((1,), float("nan"), dtype=torch.float64))["epdms"].tolist()  # no EC: / 14
    [0.8214285714285714]
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["EC_WEIGHT", "FILTERED", "V1_WEIGHTS", "V2_WEIGHTS", "epdms", "pdms_v1"]

V1_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}  # v1.1 PDMScorerConfig (driving direction weight 0)
V2_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0}  # v2.2 pdm_scorer.yaml
EC_WEIGHT = 2.0  # v2.2 extended comfort, when a previous frame is given
#: metrics the v2 human filter may override (EC never)
FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")


def pdms_v1(mult: Tensor, *, ep: Tensor, ttc: Tensor, comfort: Tensor) -> Tensor:
    """PDMS from the multiplicative product ``NC * DAC`` and the weighted sub-scores. All shapes ``[N]``."""
    w = V1_WEIGHTS
    return mult * (w["ep"] * ep + w["ttc"] * ttc + w["comfort"] * comfort) / sum(w.values())


def epdms(sub: dict[str, Tensor], ec: Tensor) -> dict[str, Tensor]:
    """EPDMS from the v2 sub-scores ``sub`` (NC, DAC, DDC, TLC, EP, TTC, LK, HC) and ``ec`` (NaN: none).

    Shapes:
        every value ``[N]`` -> ``multiplicative_metrics_prod``, ``pdm_score_without_ec``, ``epdms`` ``[N]``
    """
    mult = sub["nc"] * sub["dac"] * sub["ddc"] * sub["tlc"]
    weighted = sum(w * sub[k] for k, w in V2_WEIGHTS.items())
    wsum = sum(V2_WEIGHTS.values())
    without_ec = mult * weighted / wsum
    with_ec = mult * (weighted + EC_WEIGHT * torch.nan_to_num(ec)) / (wsum + EC_WEIGHT)
    return {
        "multiplicative_metrics_prod": mult,
        "pdm_score_without_ec": without_ec,
        "epdms": torch.where(torch.isnan(ec), without_ec, with_ec),
    }
