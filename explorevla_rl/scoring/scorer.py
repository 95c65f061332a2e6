"""`PDMScorer`: NAVSIM's PDM score (v1.1 PDMS) and extended PDM score (v2.2 EPDMS), batched and stateless.

One call scores ``[B, G]`` proposals of ``B`` scenes. Per scene, the reference (PDM-Closed) trajectory is
simulated and scored once, and every candidate's ego progress is normalised pairwise against it, as the
benchmark does (one official call per proposal); a batch gives the same numbers as scoring each alone.
Proposals are processed in chunks of ``chunk_size`` rows so memory stays bounded for any ``B x G``.

Example:
    >>> import os, torch
    >>> from explorevla_rl.scenes.reference import load_cases, case_to_scene
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scoring.scorer import PDMScorer
    >>> case = next(load_cases(os.path.join("tests", "assets", "pdm_cases_public.jsonl.gz")))
    >>> scenes = stack_scenes([case_to_scene(case)])
    >>> poses = torch.tensor([case["proposals"][0]["poses"]], dtype=torch.float64)[None]  # [1, 1, 8, 3]
    >>> out = PDMScorer("v1")(scenes, poses)
    >>> round(out["score"].item(), 6) == round(case["proposals"][0]["v1"]["score"], 6)
    True
    >>> bad = PDMScorer("v1")(scenes, torch.full((1, 1, 8, 3), float("nan"), dtype=torch.float64))
    >>> bad["score"].item(), bad["invalid"].item(), bad["invalid_reason"].item()
    (0.0, True, 1)
"""

from __future__ import annotations

import math
from enum import IntEnum

import torch
from tensordict import TensorDict

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.scoring import comfort as comfort_fn
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.simulation import initial_state, simulate
from explorevla_rl.scoring.trajectory import resample_to_states

__all__ = ["V1_KEYS", "V2_KEYS", "InvalidReason", "PDMScorer"]

V1_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}  # v1.1 PDMScorerConfig (driving direction weight 0)
V2_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0}  # v2.2 pdm_scorer.yaml
EC_WEIGHT = 2.0
V1_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")
V2_KEYS = (
    "nc",
    "dac",
    "ddc",
    "tlc",
    "ep",
    "ttc",
    "lk",
    "hc",
    "ec",
    "multiplicative_metrics_prod",
    "pdm_score_without_ec",
    "epdms",
    "score",
)
#: metrics the v2 human filter may override (EC never)
FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")
EC_MAX_GAP_S = 0.55  # one-stage adjacency (run_pdm_score_one_stage.infer_start_adjacent_mapping)


class InvalidReason(IntEnum):
    """Why a proposal was not scored (its score is 0)."""

    OK = 0
    NON_FINITE = 1  # NaN or inf in the poses
    WRONG_SHAPE = 2  # poses not [P >= 1, 3]
    SIMULATION_FAILED = 3  # the tracker produced non-finite states


def _local(states: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
    """States with x, y relative to their scene origin. states [..., 41, 11], origin [..., 2]."""
    out = states.clone()
    out[..., :2] = out[..., :2] - origin[..., None, :]
    return out


def _resample_per_scene(
    poses: torch.Tensor,
    origin: torch.Tensor,
    interval_s: torch.Tensor,
    time_us: torch.Tensor,
    count: torch.Tensor,
) -> torch.Tensor:
    """Resample poses whose sampling may differ per scene (usually one group).

    Shapes:
        poses [B, P, 3], origin [B, 3], interval_s [B], time_us int64 [B], count int64 [B] -> [B, 41, 3]
    """
    out = poses.new_zeros(poses.shape[0], M.NUM_STATES, 3)
    keys = torch.stack([interval_s.double(), time_us.double(), count.double()], -1).cpu()
    for key in torch.unique(keys, dim=0):
        sel = (keys == key).all(-1).nonzero().flatten().to(poses.device)
        interval, t_us, c = float(key[0]), int(key[1]), int(key[2])
        if c < 1:
            out[sel] = origin[sel, None, :]
            continue
        out[sel] = resample_to_states(poses[sel, :c], origin[sel], interval_s=interval, origin_time_us=t_us)
    return out


class PDMScorer:
    """Score trajectories of a batch of scenes with NAVSIM's PDMS (``"v1"``) or EPDMS (``"v2"``).

    Args:
        version: ``"v1"`` (NAVSIM v1.1 PDMS) or ``"v2"`` (NAVSIM v2.2 EPDMS).
        human_filter: v2 only: a metric that the logged human trajectory scores 0 is set to 1 (v2.2 fix).
        strict: raise a ``ValueError`` naming the invalid rows instead of scoring them 0.
        chunk_size: proposals simulated and scored together (memory is bounded by it).
        return_internals: also return ``states`` [B, G, 41, 11], ``ego_areas`` [B, G, 41, 3],
            ``progress_raw``, ``reference_progress_raw``, ``collision_time_idx``, ``ttc_time_idx``
            (inf = none), ``comfort_flags`` [B, G, 6] (v1) and ``prev_states`` (v2 with previous proposals).

    Call:
        ``scorer(scenes [B], proposals [B, G, P, 3], *, interval_s=0.5, prev_proposals=None,
        prev_interval_s=0.5)``; proposals are in the current rear-axle frame at ``t = interval_s * (1..P)``;
        ``prev_proposals [B, G, P', 3]`` (v2) are the previous frame's proposals relative to the ego pose
        0.5 s earlier (ego history index 2), for two-frame extended comfort; without them EC is NaN and
        EPDMS uses the /14 weights.

    Returns:
        TensorDict ``[B, G]`` of float64 sub-scores by name (see `V1_KEYS` / `V2_KEYS`; ``"score"`` is PDMS
        or EPDMS), ``"invalid"`` bool and ``"invalid_reason"`` int64 (`InvalidReason`).

    Example:
        >>> PDMScorer("v2", human_filter=True).version
        'v2'
    """

    def __init__(
        self,
        version: str = "v1",
        *,
        human_filter: bool = False,
        strict: bool = False,
        chunk_size: int = 4096,
        return_internals: bool = False,
    ) -> None:
        if version not in ("v1", "v2"):
            raise ValueError(f"PDMScorer version must be 'v1' (PDMS) or 'v2' (EPDMS), got {version!r}")
        if human_filter and version != "v2":
            raise ValueError(
                "human_filter is part of NAVSIM v2 (EPDMS); use PDMScorer('v2', human_filter=True)"
            )
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be a positive number of proposals, got {chunk_size}")
        self.version = version
        self.human_filter = bool(human_filter)
        self.strict = bool(strict)
        self.chunk_size = int(chunk_size)
        self.return_internals = bool(return_internals)

    # ----------------------------------------------------------------------------------------------
    def __call__(
        self,
        scenes: Scene,
        proposals: torch.Tensor,
        *,
        interval_s: float = 0.5,
        prev_proposals: torch.Tensor | None = None,
        prev_interval_s: float = 0.5,
    ) -> TensorDict:
        if scenes.batch_dims == 0:
            scenes = stack_scenes([scenes])
        if not isinstance(proposals, torch.Tensor) or proposals.ndim != 4:
            shape = (
                tuple(proposals.shape) if isinstance(proposals, torch.Tensor) else type(proposals).__name__
            )
            raise ValueError(f"proposals must be a tensor [B, G, P, 3] (rear-axle frame), got {shape}")
        B, G = proposals.shape[:2]
        if scenes.batch_size[0] != B:
            raise ValueError(
                f"proposals cover {B} scenes but {scenes.batch_size[0]} scenes were given; "
                "proposals must be [B, G, P, 3] with B = len(scenes)"
            )
        if prev_proposals is not None and tuple(prev_proposals.shape[:2]) != (B, G):
            raise ValueError(
                f"prev_proposals must be [B={B}, G={G}, P, 3], got {tuple(prev_proposals.shape)}"
            )
        device = proposals.device
        if scenes.ego_pose.device != device:
            scenes = scenes.to(device)
        proposals = proposals.to(torch.float64)
        reason = self._check(proposals)  # [B, G]
        if self.strict and bool((reason != InvalidReason.OK).any()):
            self._raise(reason)
        per_scene = self._prepare(scenes)
        N = B * G
        scene_index = torch.arange(B, device=device).repeat_interleave(G)
        if reason.ndim == 2 and proposals.shape[-1] == 3 and proposals.shape[-2] >= 1:
            flat = proposals.reshape(N, proposals.shape[-2], 3)
            flat = torch.where(
                (reason.reshape(N) == InvalidReason.OK)[:, None, None], flat, torch.zeros_like(flat)
            )
        else:
            flat = proposals.new_zeros(N, 1, 3)
        prev_flat = None
        if prev_proposals is not None and prev_proposals.shape[-1] == 3 and prev_proposals.ndim == 4:
            prev_flat = prev_proposals.to(device=device, dtype=torch.float64).reshape(N, -1, 3)
        pieces = []
        for start in range(0, N, self.chunk_size):
            rows = slice(start, min(start + self.chunk_size, N))
            pieces.append(
                self._score_rows(
                    flat[rows],
                    None if prev_flat is None else prev_flat[rows],
                    scene_index[rows],
                    per_scene,
                    float(interval_s),
                    float(prev_interval_s),
                )
            )
        if not pieces:  # no proposals (G = 0)
            empty = {k: proposals.new_zeros(0) for k in self._score_keys()}
            empty["invalid"] = torch.zeros(0, dtype=torch.bool, device=device)
            empty["invalid_reason"] = torch.zeros(0, dtype=torch.int64, device=device)
            return TensorDict(
                {k: v.reshape(B, G) for k, v in empty.items()}, batch_size=[B, G], device=device
            )
        out = {k: torch.cat([p[k] for p in pieces]) for k in pieces[0]}
        sim_bad = out.pop("_sim_bad")
        reason = reason.reshape(N).clone()
        reason[(reason == InvalidReason.OK) & sim_bad] = InvalidReason.SIMULATION_FAILED
        if self.strict and bool((reason != InvalidReason.OK).any()):
            self._raise(reason.reshape(B, G))
        invalid = reason != InvalidReason.OK
        for k in self._score_keys():
            out[k] = torch.where(invalid, torch.zeros_like(out[k]), out[k])
        out["invalid"] = invalid
        out["invalid_reason"] = reason
        return TensorDict(
            {k: v.reshape(B, G, *v.shape[1:]) for k, v in out.items()}, batch_size=[B, G], device=device
        )

    # ----------------------------------------------------------------------------------------------
    def _score_keys(self) -> tuple[str, ...]:
        return V1_KEYS if self.version == "v1" else V2_KEYS

    @staticmethod
    def _check(proposals: torch.Tensor) -> torch.Tensor:
        B, G = proposals.shape[:2]
        reason = torch.zeros(B, G, dtype=torch.int64, device=proposals.device)
        if proposals.shape[-1] != 3 or proposals.shape[-2] < 1:
            return reason.fill_(int(InvalidReason.WRONG_SHAPE))
        finite = torch.isfinite(proposals).flatten(2).all(-1)
        return torch.where(finite, reason, torch.full_like(reason, int(InvalidReason.NON_FINITE)))

    @staticmethod
    def _raise(reason: torch.Tensor) -> None:
        bad = (reason != InvalidReason.OK).nonzero().tolist()
        shown = ", ".join(
            f"(scene {b}, proposal {g}): {InvalidReason(int(reason[b, g])).name}" for b, g in bad[:10]
        )
        more = f" and {len(bad) - 10} more" if len(bad) > 10 else ""
        raise ValueError(
            f"{len(bad)} invalid proposal(s): {shown}{more}. Proposals must be finite [B, G, P, 3] "
            "poses (x, y, heading) in the rear-axle frame; use strict=False to score them 0"
        )

    # ----------------------------------------------------------------------------------------------
    def _prepare(self, scenes: Scene) -> dict:
        """Everything per scene: metric context, initial states, history, the reference's masked progress,
        the human's zero flags (v2 filter)."""
        ctx = M.build_context(scenes, version=self.version)
        B = scenes.batch_size[0]
        cur = -1
        s0 = initial_state(
            scenes.ego_pose[:, cur],
            scenes.ego_velocity_mps[:, cur],
            scenes.ego_acceleration_mps2[:, cur],
            scenes.ego_steering_rad[:, cur],
        )  # [B, 11]
        t0 = scenes.ego_time_us[:, cur]
        ref_count = scenes.reference_valid.sum(-1)
        ref = _resample_per_scene(
            scenes.reference_poses,
            scenes.ego_pose[:, cur],
            scenes.reference_interval_s.to(torch.float64),
            t0,
            ref_count,
        )
        ref_states = simulate(ref, s0)  # [B, 41, 11]
        ident = torch.arange(B, device=s0.device)
        ref_scores = self._metrics(ref_states, ident, ctx)
        per = {
            "ctx": ctx,
            "s0": s0,
            "t0": t0,
            "ref_progress": ref_scores["progress_raw"],
            "ref_masked": ref_scores["progress_raw"] * ref_scores["_mult"],
        }
        if self.version == "v2":
            # a scene without an increasing ego history has no past trajectory: HC = 1 (as NAVSIM with None)
            times = scenes.ego_time_us
            has_history = (times[:, 1:] > times[:, :-1]).all(-1)
            grid = times[:, -1:] + torch.tensor([-1_500_000, -1_000_000, -500_000, 0], device=times.device)
            times = torch.where(has_history[:, None], times, grid)
            hist, hist_valid = comfort_fn.history_states(
                times, scenes.ego_pose, scenes.ego_velocity_mps, scenes.ego_acceleration_mps2
            )
            per["history"], per["history_valid"], per["has_history"] = hist, hist_valid, has_history
            prev = 2  # the previous frame starts 0.5 s earlier (ego history index 2)
            per["prev_s0"] = initial_state(
                scenes.ego_pose[:, prev],
                scenes.ego_velocity_mps[:, prev],
                scenes.ego_acceleration_mps2[:, prev],
                scenes.ego_steering_rad[:, prev],
            )
            per["prev_pose"] = scenes.ego_pose[:, prev]
            per["prev_t"] = scenes.ego_time_us[:, prev]
            gap_s = (t0 - per["prev_t"]).to(torch.float64) * 1e-6
            per["ec_overlap"] = torch.round(gap_s / M.DT_S).to(torch.int64)
            per["ec_ok"] = (gap_s > 0) & (gap_s < EC_MAX_GAP_S)
            if self.human_filter:
                eight = torch.full_like(t0, scenes.expert_poses.shape[-2])
                human = _resample_per_scene(
                    scenes.expert_poses,
                    scenes.ego_pose[:, cur],
                    torch.full((B,), 0.5, dtype=torch.float64, device=s0.device),
                    t0,
                    eight,
                )
                h = self._metrics(simulate(human, s0), ident, ctx)
                per["human_zero"] = {k: (h[k] == 0.0) & scenes.has_expert for k in FILTERED if k in h}
        return per

    def _metrics(self, states: torch.Tensor, scene_index: torch.Tensor, ctx: M.MetricContext) -> dict:
        """Map- and agent-based sub-metrics of global ``states [n, 41, 11]`` (no EP, no comfort)."""
        local = _local(states, ctx.origin[scene_index])
        areas, center_inter, rear_inter = M.ego_areas(local, scene_index, ctx)
        nc, coll_idx = M.no_at_fault_collision(local, areas, scene_index, ctx)
        dac = M.drivable_area(areas)
        center, step = M.center_steps(local)
        oncoming = areas[..., M.EgoAreaIndex.ONCOMING_TRAFFIC]
        ttc, ttc_idx = M.time_to_collision(local, areas, rear_inter, scene_index, ctx)
        out = {
            "nc": nc,
            "dac": dac,
            "ttc": ttc,
            "collision_time_idx": coll_idx,
            "ttc_time_idx": ttc_idx,
            "progress_raw": M.progress_raw(center, scene_index, ctx),
            "ego_areas": areas,
        }
        if self.version == "v1":
            out["ddc"] = M.driving_direction(step, oncoming)
            out["_mult"] = nc * dac
        else:
            out["ddc"] = M.driving_direction(step, oncoming & ~center_inter)
            out["tlc"] = M.traffic_light_compliance(local, scene_index, ctx)
            out["lk"] = M.lane_keeping(M.lane_keeping_far(center, scene_index, ctx), center_inter)
            out["hc"] = torch.ones_like(nc)
            out["ep"] = torch.ones_like(nc)
            out["_mult"] = nc * dac * out["ddc"] * out["tlc"]
        return out

    def _score_rows(
        self,
        poses: torch.Tensor,
        prev: torch.Tensor | None,
        scene_index: torch.Tensor,
        per: dict,
        interval_s: float,
        prev_interval_s: float,
    ) -> dict:
        ctx = per["ctx"]
        t0 = per["t0"][scene_index]
        s0 = per["s0"][scene_index]
        ego_pose = torch.cat([ctx.origin[scene_index], s0[:, 2:3]], -1)  # current rear-axle pose
        ref = self._resample_rows(poses, ego_pose, t0, interval_s)
        states = simulate(ref, s0)  # [n, 41, 11] global
        sim_bad = ~torch.isfinite(states).flatten(1).all(-1)
        states = torch.where(sim_bad[:, None, None], s0[:, None, :].expand_as(states), states)
        m = self._metrics(states, scene_index, ctx)
        mult = m.pop("_mult")
        ref_masked = per["ref_masked"][scene_index]
        ep = M.ego_progress(m["progress_raw"], mult, ref_masked, version=self.version)
        out = {"_sim_bad": sim_bad}
        if self.version == "v1":
            flags = comfort_fn.comfort_v1(states)  # [n, 6]
            c = flags.all(-1).to(torch.float64)
            w = V1_WEIGHTS
            score = mult * (w["ep"] * ep + w["ttc"] * m["ttc"] + w["comfort"] * c) / sum(w.values())
            out.update(nc=m["nc"], dac=m["dac"], ddc=m["ddc"], ep=ep, ttc=m["ttc"], comfort=c, score=score)
            if self.return_internals:
                out["comfort_flags"] = flags
        else:
            hc = comfort_fn.history_comfort(
                per["history"][scene_index], per["history_valid"][scene_index], states
            ).to(torch.float64)
            hc = torch.where(per["has_history"][scene_index], hc, torch.ones_like(hc))
            ec = torch.full_like(ep, math.nan)
            if prev is not None:
                ec, prev_states = self._extended_comfort(prev, states, scene_index, per, prev_interval_s)
            sub = {
                "nc": m["nc"],
                "dac": m["dac"],
                "ddc": m["ddc"],
                "tlc": m["tlc"],
                "ep": ep,
                "ttc": m["ttc"],
                "lk": m["lk"],
                "hc": hc,
            }
            raw = self._aggregate_v2(sub, ec)
            if self.human_filter:
                zero = {k: v[scene_index] for k, v in per["human_zero"].items()}
                filtered = {
                    k: torch.where(zero[k], torch.ones_like(v), v) if k in zero else v for k, v in sub.items()
                }
                agg = self._aggregate_v2(filtered, ec)
                agg["pdm_score_without_ec"] = raw["pdm_score_without_ec"]  # the official filter leaves it
                sub = filtered
            else:
                agg = raw
            out.update(sub)
            out.update(agg)
            out["ec"] = ec
            out["score"] = agg["epdms"]
            if self.return_internals and prev is not None:
                out["prev_states"] = prev_states
        if self.return_internals:
            out.update(
                states=states,
                ego_areas=m["ego_areas"],
                progress_raw=m["progress_raw"],
                reference_progress_raw=per["ref_progress"][scene_index],
                collision_time_idx=m["collision_time_idx"],
                ttc_time_idx=m["ttc_time_idx"],
            )
        return out

    @staticmethod
    def _aggregate_v2(sub: dict, ec: torch.Tensor) -> dict:
        mult = sub["nc"] * sub["dac"] * sub["ddc"] * sub["tlc"]
        weighted = sum(w * sub[k] for k, w in V2_WEIGHTS.items())
        wsum = sum(V2_WEIGHTS.values())
        has_ec = ~torch.isnan(ec)
        epdms = torch.where(
            has_ec,
            mult * (weighted + EC_WEIGHT * torch.nan_to_num(ec)) / (wsum + EC_WEIGHT),
            mult * weighted / wsum,
        )
        return {
            "multiplicative_metrics_prod": mult,
            "pdm_score_without_ec": mult * weighted / wsum,
            "epdms": epdms,
        }

    def _resample_rows(
        self, poses: torch.Tensor, origin: torch.Tensor, t0: torch.Tensor, interval_s: float
    ) -> torch.Tensor:
        """Resample rows whose current times may differ (grouped by time; one group in practice)."""
        times = torch.unique(t0)
        if times.numel() == 1:
            return resample_to_states(poses, origin, interval_s=interval_s, origin_time_us=int(times[0]))
        out = poses.new_zeros(poses.shape[0], M.NUM_STATES, 3)
        for t in times.tolist():
            sel = (t0 == t).nonzero().flatten()
            out[sel] = resample_to_states(
                poses[sel], origin[sel], interval_s=interval_s, origin_time_us=int(t)
            )
        return out

    def _extended_comfort(
        self,
        prev: torch.Tensor,
        states: torch.Tensor,
        scene_index: torch.Tensor,
        per: dict,
        interval_s: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """EC from the previous frame's proposal simulated from the ego state 0.5 s earlier (NaN if none)."""
        finite = torch.isfinite(prev).flatten(1).all(-1)
        prev = torch.where(finite[:, None, None], prev, torch.zeros_like(prev))
        ref = self._resample_rows(prev, per["prev_pose"][scene_index], per["prev_t"][scene_index], interval_s)
        prev_states = simulate(ref, per["prev_s0"][scene_index])
        ok = finite & per["ec_ok"][scene_index] & torch.isfinite(prev_states).flatten(1).all(-1)
        ec = torch.full((states.shape[0],), math.nan, dtype=torch.float64, device=states.device)
        overlap = per["ec_overlap"][scene_index]
        for o in torch.unique(overlap[ok]).tolist():
            sel = (ok & (overlap == o)).nonzero().flatten()
            ec[sel] = comfort_fn.extended_comfort(states[sel], prev_states[sel], overlap=int(o)).to(
                torch.float64
            )
        return ec, prev_states
