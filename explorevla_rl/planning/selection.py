"""Scoring PDM-Closed's proposals for selection (``PDMScorer.score_proposals`` inside the planner).

The unrolled proposals are simulated with the scorer's LQR tracker and bicycle model from the true ego
state, then scored against the planner observation (`observation.scoring_scene`) with the scorer's
sub-metrics (`scoring.pipeline.row_metrics`) and weights (`scoring.aggregate`). Unlike the benchmark call,
all proposals of a scene are one scorer call, so ego progress is normalised by the largest masked progress
over all of them (NAVSIM's MPC-style use).

* v1 (NAVSIM v1.1): ``NC * DAC * (5 EP + 5 TTC + 2 C) / 12``; EP = masked / max masked if max > 5 m,
  else 1 (0 where NC * DAC = 0).
* v2 (NAVSIM v2.2 ``pdm_score``): ``NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC) / 14`` with HC = 1
  (no past trajectory); EP = clip(raw / max masked, 0, 1) if max > 5 m, else 1.

Example:
    >>> import torch
    >>> from explorevla_rl.planning.selection import select_best
    >>> select_best(torch.tensor([[0.2, 0.9, 0.9], [0.0, 0.0, 0.0]], dtype=torch.float64)).tolist()
    [1, 0]
"""

from __future__ import annotations

import torch
from torch import Tensor

from explorevla_rl.scoring import aggregate
from explorevla_rl.scoring import comfort as comfort_fn
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.pipeline import ego_state, row_metrics
from explorevla_rl.scoring.simulation import simulate

__all__ = ["score_proposals", "select_best"]


def select_best(scores: Tensor) -> Tensor:
    """Index of the best proposal per scene; ties go to the lowest index. scores [B, N] -> int64 [B]."""
    best = scores.amax(-1, keepdim=True)
    N = scores.shape[-1]
    idx = torch.arange(N, device=scores.device).expand_as(scores)
    return torch.where(scores == best, idx, torch.full_like(idx, N)).amin(-1)


def score_proposals(obs_scenes, proposals: Tensor, *, version: str) -> dict[str, Tensor]:
    """Simulate and score ``N`` proposals per scene in one normalisation group per scene.

    Shapes:
        obs_scenes: `Scene` [B] (agents = planner observation); proposals [B, N, 41, 3] global poses at
        0.1 s from t0 -> dict of [B, N] float64 ("score", "nc", "dac", "ddc", "ep", "ttc", "progress_raw",
        and "comfort" (v1) or "tlc", "lk", "hc" (v2)) plus "states" [B, N, 41, 11]
    """
    if version not in ("v1", "v2"):
        raise ValueError(f"version must be 'v1' (PDMS) or 'v2' (EPDMS), got {version!r}")
    B, N = proposals.shape[:2]
    ctx = M.build_context(obs_scenes, version=version)
    s0 = ego_state(obs_scenes, -1)  # [B, 11]: the logged t0 ego state
    states = simulate(proposals, s0[:, None, :].expand(B, N, s0.shape[-1]))  # [B, N, 41, 11]
    flat = states.reshape(B * N, *states.shape[2:])  # [n, 41, 11]
    scene_index = torch.arange(B, device=proposals.device).repeat_interleave(N)
    local = flat.clone()
    local[..., :2] = local[..., :2] - ctx.origin[scene_index][:, None, :]
    m = row_metrics(local, scene_index, ctx, version)
    keys = ("nc", "dac", "ddc", "ttc", "progress_raw") + (("tlc", "lk", "hc") if version == "v2" else ())
    out = {k: m[k].reshape(B, N) for k in keys}
    mult = m["_mult"].reshape(B, N)
    group_max = (out["progress_raw"] * mult).amax(-1, keepdim=True).expand(B, N)  # over the N proposals
    out["ep"] = M.ego_progress(out["progress_raw"], mult, group_max, version=version)
    if version == "v1":
        out["comfort"] = comfort_fn.comfort_v1(flat).all(-1).to(torch.float64).reshape(B, N)
        out["score"] = aggregate.pdms_v1(mult, ep=out["ep"], ttc=out["ttc"], comfort=out["comfort"])
    else:  # no previous frame: EPDMS without EC
        out["score"] = aggregate.epdms(out, torch.full_like(mult, float("nan")))["epdms"]
    out["states"] = states
    return out
