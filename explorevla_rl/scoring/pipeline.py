"""The rows of one `PDMScorer` call, from poses to output columns: what every span, thread and process runs.

1. `prepare_scenes`: per scene, the metric context (`metrics.build_context`), the initial and history
   states, and the resampled per-scene rows (the PDM-Closed reference and, with the v2 human filter, the
   logged human trajectory).
2. `score_span`: rows ``[lo, hi)`` of ``[per-scene rows | proposals]``, resampled, simulated and scored
   (`row_metrics` for the map and agent metrics, then comfort).
3. `reference_terms`: what proposals read of their scene's per-scene rows (the reference's progress, the
   human's sub-scores); `finish_rows`: EP against it, the aggregate score and the output columns.

4. `score_scenes` / `score_prepared`: a group of scenes (or of prepared rows) through steps 1-3 in spans of
   at most ``chunk_size`` rows (`spans`, `score_spans`, optionally in threads).

`PDMScorer` (``scorer.py``) checks the inputs; `workers.ScoringEngine` cuts a call into groups and runs
them here, in threads or worker processes. Nothing here depends on how the rows were cut (every metric is
per row), and nothing here imports the scorer or its workers.

Example:
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> setup = Setup("v1")
    >>> scenes = stack_scenes([generate_scene(seed=0, road_type="straight", image_hw=(8, 8))])
    >>> per = prepare_scenes(scenes, setup)
    >>> extra, extra_index = extra_rows(per)  # the reference row of the one scene
    >>> every, props = score_span((0, 1), Rows.none(extra), per, extra, extra_index, setup)
    >>> round(every["progress_raw"].item(), 1), props  # the reference's progress (m); no proposal rows
    (34.1, {})
"""

from __future__ import annotations

import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scoring import aggregate, geometry
from explorevla_rl.scoring import comfort as comfort_fn
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.simulation import initial_state, simulate
from explorevla_rl.scoring.trajectory import resample_grouped

__all__ = [
    "EC_MAX_GAP_S",
    "MIN_ROWS_PER_WORKER",
    "Rows",
    "Setup",
    "check_route",
    "ego_state",
    "extra_rows",
    "finish_rows",
    "prepare_and_score_reference",
    "prepare_scenes",
    "reference_terms",
    "row_metrics",
    "score_prepared",
    "score_scenes",
    "score_span",
    "score_spans",
    "spans",
]

EC_MAX_GAP_S = 0.55  # one-stage adjacency (run_pdm_score_one_stage.infer_start_adjacent_mapping)
#: fewest rows per concurrent span worth a thread (below it, one span is faster)
MIN_ROWS_PER_WORKER = 1024


@dataclass(frozen=True)
class Setup:
    """What the row pipeline needs of a `PDMScorer`: its version, v2 human filter and internals flag.

    Example:
        >>> Setup("v2", human_filter=True)
        Setup(version='v2', human_filter=True, return_internals=False)
    """

    version: str
    human_filter: bool = False
    return_internals: bool = False


class Rows(NamedTuple):
    """The proposals of one call as rows: poses [N, P, 3], prev [N, P', 3] or None, scene_index [N].

    Example:
        >>> import torch
        >>> rows = Rows(torch.zeros(2, 8, 3), None, torch.tensor([0, 0]), 0.5, 0.5)  # 2 proposals, scene 0
        >>> rows.poses.shape[0], Rows.none(rows.poses).poses.shape[0]
        (2, 0)
    """

    poses: Tensor
    prev: Tensor | None
    scene_index: Tensor
    interval_s: float
    prev_interval_s: float

    @classmethod
    def none(cls, like: Tensor) -> Rows:
        """No proposals (a call that scores only the per-scene rows)."""
        return cls(
            like.new_zeros(0, 1, 3), None, torch.zeros(0, dtype=torch.int64, device=like.device), 0.5, 0.5
        )


def cat(parts: list[Tensor]) -> Tensor:
    """``torch.cat`` that returns a single part as is (no copy)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


def ego_state(scenes: Scene, index: int) -> Tensor:
    """The simulator's state ``[B, 11]`` of each scene's logged ego at history index ``index`` (-1: t0,
    where every row starts; 2: the previous frame's start, 0.5 s earlier)."""
    return initial_state(
        scenes.ego_pose[:, index],
        scenes.ego_velocity_mps[:, index],
        scenes.ego_acceleration_mps2[:, index],
        scenes.ego_steering_rad[:, index],
    )


def check_route(scenes: Scene) -> None:
    """Every scene needs a route centerline (EP, DDC and LK are measured along it)."""
    valid = scenes.centerline_valid  # [B, C]
    has_route = valid.any(-1) if valid.shape[-1] > 0 else valid.new_zeros(valid.shape[:-1])
    if bool(has_route.all()):
        return
    missing = (~has_route).nonzero().flatten().tolist()
    tokens = list(scenes.token) if isinstance(scenes.token, (list, tuple)) else [scenes.token]
    shown = ", ".join(f"{b} ({tokens[b]!r})" for b in missing[:10])
    more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
    raise ValueError(
        f"{len(missing)} scene(s) have no route centerline (centerline_valid has no True entry): "
        f"scene {shown}{more}. PDMS needs one for ego progress, driving direction and lane keeping: "
        "convert the scenes with a map, or use a reward without PDMS"
    )


def prepare_scenes(scenes: Scene, setup: Setup, *, summarise: bool = True) -> dict:
    """Everything per scene: metric context, initial states, history, and the resampled per-scene rows
    (``extra``: the reference, then the human with the v2 filter) scored with the proposals.
    ``summarise=False``: a context for this call only (`metrics.build_context`).

    Shapes (B scenes):
        ``ctx`` `MetricContext`, ``s0`` [B, 11], ``t0`` [B] (us), ``extra`` list of [B, 41, 3] global poses;
        v2 adds the history states and the previous frame's start (``prev_s0`` [B, 11], ``prev_pose``,
        ``prev_t``, ``ec_overlap``, ``ec_ok``) and, with the human filter, ``has_expert`` [B]
    """
    ctx = M.build_context(scenes, version=setup.version, summarise=summarise)
    B = scenes.batch_size[0]
    cur = -1
    s0 = ego_state(scenes, cur)  # [B, 11]
    t0 = scenes.ego_time_us[:, cur]
    ref_count = scenes.reference_valid.sum(-1)
    ref = resample_grouped(
        scenes.reference_poses,
        scenes.ego_pose[:, cur],
        scenes.reference_interval_s.to(torch.float64),
        t0,
        ref_count,
    )
    # every row starts at its scene's initial state: project that box centre once per scene
    local0 = s0[:, None, :].clone()  # [B, 1, 11], x, y in the scene frame (as the rows' states)
    local0[..., :2] -= ctx.origin[:, None, :]
    center0, _ = M.center_steps(local0)  # [B, 1, 2]
    ctx.start_progress_m = M.progress_start(center0, ctx)  # [B]
    per = {"ctx": ctx, "s0": s0, "t0": t0, "extra": [ref]}  # extra: per-scene rows [B, 41, 3] each
    if setup.version == "v2":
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
        per["prev_s0"] = ego_state(scenes, prev)
        per["prev_pose"] = scenes.ego_pose[:, prev]
        per["prev_t"] = scenes.ego_time_us[:, prev]
        gap_s = (t0 - per["prev_t"]).to(torch.float64) * 1e-6
        per["ec_overlap"] = torch.round(gap_s / M.DT_S).to(torch.int64)
        per["ec_ok"] = (gap_s > 0) & (gap_s < EC_MAX_GAP_S)
        if setup.human_filter:
            eight = torch.full_like(t0, scenes.expert_poses.shape[-2])
            human = resample_grouped(
                scenes.expert_poses,
                scenes.ego_pose[:, cur],
                torch.full((B,), 0.5, dtype=torch.float64, device=s0.device),
                t0,
                eight,
            )
            per["extra"].append(human)
            per["has_expert"] = scenes.has_expert
    return per


def extra_rows(per: dict) -> tuple[Tensor, Tensor]:
    """The per-scene rows ``[E, 41, 3]`` (global poses: the reference, then the human with the v2
    filter) and their scene indices ``[E]``."""
    extra = cat(per["extra"])
    B = per["s0"].shape[0]
    return extra, torch.arange(B, device=extra.device).repeat(len(per["extra"]))


def reference_terms(every: dict, num_scenes: int, setup: Setup) -> dict:
    """What proposals read of the per-scene rows' metrics ``every [E]``: the reference's masked and raw
    progress ``[B]`` and, with the human filter, the human's filtered metrics ``[B]``."""
    B = num_scenes
    out = {
        "masked": every["progress_raw"][:B] * every["_mult"][:B],
        "raw": every["progress_raw"][:B],
    }
    if setup.human_filter:
        out["human"] = {k: every[k][B : 2 * B] for k in aggregate.FILTERED if k in every}
    return out


def row_metrics(local: Tensor, scene_index: Tensor, ctx: M.MetricContext, version: str) -> dict:
    """Map- and agent-based sub-metrics of ``local [n, 41, 11]`` states (x, y relative to the scene
    origin; no EP, no comfort): NC, DAC, DDC, TTC, raw progress and, for v2, TLC and LK; ``_mult`` is the
    product of the multiplicative ones. v2's ``ep`` and ``hc`` are ones here (a human row's values: the
    human filter never overrides them); proposals get theirs in `finish_rows` and `score_span`.

    Shapes:
        local [n, 41, 11], scene_index int64 [n] -> float64 [n] each, ``collision_time_idx`` and
        ``ttc_time_idx`` [n] (inf = none), ``ego_areas`` bool [n, 41, 3]
    """
    ego = geometry.ego_obb(local[..., :3])  # fields [n, 41]: every metric's ego boxes
    areas, center_inter, rear_inter = M.ego_areas(local, scene_index, ctx, ego=ego)
    contacts = M.ego_contacts(ego, scene_index, ctx)  # shared by NC and TTC (its unmoved boxes)
    nc, coll_idx = M.no_at_fault_collision(local, areas, scene_index, ctx, ego=ego, contacts=contacts)
    dac = M.drivable_area(areas)
    center, step = M.center_steps(local, ego=ego)
    oncoming = areas[..., M.EgoAreaIndex.ONCOMING_TRAFFIC]
    ttc, ttc_idx = M.time_to_collision(local, areas, rear_inter, scene_index, ctx, ego=ego, contacts=contacts)
    out = {
        "nc": nc,
        "dac": dac,
        "ttc": ttc,
        "collision_time_idx": coll_idx,
        "ttc_time_idx": ttc_idx,
        "progress_raw": M.progress_raw(center, scene_index, ctx),
        "ego_areas": areas,
    }
    if version == "v1":
        out["ddc"] = M.driving_direction(step, oncoming)
        out["_mult"] = nc * dac
    else:
        out["ddc"] = M.driving_direction(step, oncoming & ~center_inter)
        out["tlc"] = M.traffic_light_compliance(local, scene_index, ctx, ego=ego)
        out["lk"] = M.lane_keeping(M.lane_keeping_far(center, scene_index, ctx), center_inter)
        out["hc"] = torch.ones_like(nc)
        out["ep"] = torch.ones_like(nc)
        out["_mult"] = nc * dac * out["ddc"] * out["tlc"]
    return out


def score_span(
    span: tuple[int, int], rows: Rows, per: dict, extra: Tensor, extra_index: Tensor, setup: Setup
) -> tuple[dict, dict]:
    """Simulate and score rows ``[lo, hi)`` of ``[per-scene rows (E) | proposals (N)]``.

    Shapes:
        extra [E, 41, 3] global references, extra_index [E]; returns (metrics of all hi - lo rows,
        comfort and internals of the proposal rows among them)
    """
    lo, hi = span
    num_extra = extra.shape[0]
    e_lo, e_hi = min(lo, num_extra), min(hi, num_extra)  # per-scene rows in the span
    p_lo, p_hi = max(lo - num_extra, 0), max(hi - num_extra, 0)  # proposal rows in the span
    refs, index = [], []
    if e_hi > e_lo:
        refs.append(extra[e_lo:e_hi])
        index.append(extra_index[e_lo:e_hi])
    if p_hi > p_lo:
        p_index = rows.scene_index[p_lo:p_hi]
        origin = torch.cat([per["ctx"].origin[p_index], per["s0"][p_index, 2:3]], -1)  # rear-axle pose
        refs.append(resample_grouped(rows.poses[p_lo:p_hi], origin, rows.interval_s, per["t0"][p_index]))
        index.append(p_index)
    scene_index = cat(index)  # [n]
    s0 = per["s0"][scene_index]  # [n, 11]
    states = simulate(cat(refs), s0)  # [n, 41, 11] global
    n_extra = e_hi - e_lo
    sim_bad = torch.isnan((states - states).sum((1, 2)))  # [n]: x - x is NaN only for inf / NaN
    replace = sim_bad.clone()
    replace[:n_extra] = False  # an untrackable proposal is scored from its initial state (and flagged)
    if bool(replace.any()):
        states = torch.where(replace[:, None, None], s0[:, None, :].expand_as(states), states)
    local = states.clone()  # [n, 41, 11] with x, y in the scene frame
    local[..., :2] -= per["ctx"].origin[scene_index][:, None, :]
    every = row_metrics(local, scene_index, per["ctx"], setup.version)
    if not setup.return_internals:
        every.pop("ego_areas")
    props: dict = {}
    if p_hi == p_lo:
        return every, props
    mine = local[n_extra:]  # [m, 41, 11] proposal states (comfort reads no position)
    p_index = scene_index[n_extra:]
    props["_sim_bad"] = sim_bad[n_extra:]
    if setup.version == "v1":
        props["comfort_flags"] = comfort_fn.comfort_v1(mine)  # [m, 6]
    else:
        hc = comfort_fn.history_comfort(per["history"][p_index], per["history_valid"][p_index], mine)
        props["hc"] = torch.where(per["has_history"][p_index], hc, torch.ones_like(hc)).to(torch.float64)
        if rows.prev is not None:
            ec, prev_states = _extended_comfort(
                rows.prev[p_lo:p_hi], mine, p_index, per, rows.prev_interval_s
            )
            props["ec"] = ec
            if setup.return_internals:
                props["prev_states"] = prev_states
    if setup.return_internals:
        props["states"] = states[n_extra:]  # [m, 41, 11] global
    return every, props


def _extended_comfort(
    prev: Tensor, states: Tensor, scene_index: Tensor, per: dict, interval_s: float
) -> tuple[Tensor, Tensor]:
    """EC from the previous frame's proposal simulated from the ego state 0.5 s earlier (NaN if none).

    Shapes:
        prev [m, P', 3], states [m, 41, 11], scene_index [m] -> ec float64 [m], prev_states [m, 41, 11]
    """
    finite = torch.isfinite(prev).flatten(1).all(-1)
    prev = torch.where(finite[:, None, None], prev, torch.zeros_like(prev))
    ref = resample_grouped(prev, per["prev_pose"][scene_index], interval_s, per["prev_t"][scene_index])
    prev_states = simulate(ref, per["prev_s0"][scene_index])
    ok = finite & per["ec_ok"][scene_index] & ~torch.isnan((prev_states - prev_states).sum((1, 2)))
    ec = torch.full((states.shape[0],), math.nan, dtype=torch.float64, device=states.device)
    overlap = per["ec_overlap"][scene_index]
    for o in torch.unique(overlap[ok]).tolist():
        sel = (ok & (overlap == o)).nonzero().flatten()
        ec[sel] = comfort_fn.extended_comfort(states[sel], prev_states[sel], overlap=int(o)).to(torch.float64)
    return ec, prev_states


def finish_rows(m: dict, props: dict, per: dict, reference: dict, scene_index: Tensor, setup: Setup) -> dict:
    """EP against each scene's reference, the aggregate scores and the output columns of the proposals.

    Shapes:
        m, props: per-proposal metrics ``[N]``, reference: `reference_terms` ``[B]``, scene_index
        ``[N]``; returns columns ``[N]``
    """
    m = dict(m)
    ref_masked = reference["masked"][scene_index]
    mult = m.pop("_mult")
    ep = M.ego_progress(m["progress_raw"], mult, ref_masked, version=setup.version)
    out = {"_sim_bad": props["_sim_bad"]}
    if setup.version == "v1":
        flags = props["comfort_flags"]
        c = flags.all(-1).to(torch.float64)
        score = aggregate.pdms_v1(mult, ep=ep, ttc=m["ttc"], comfort=c)
        out.update(nc=m["nc"], dac=m["dac"], ddc=m["ddc"], ep=ep, ttc=m["ttc"], comfort=c, score=score)
        if setup.return_internals:
            out["comfort_flags"] = flags
    else:
        ec = props["ec"] if "ec" in props else torch.full_like(ep, math.nan)
        sub = {k: m[k] for k in ("nc", "dac", "ddc", "tlc")}
        sub.update(ep=ep, ttc=m["ttc"], lk=m["lk"], hc=props["hc"])
        raw = aggregate.epdms(sub, ec)
        if setup.human_filter:
            # a scene without a logged human trajectory filters nothing: its human scores count as 1
            has_expert = per["has_expert"][scene_index]
            human = {k: torch.where(has_expert, v[scene_index], 1.0) for k, v in reference["human"].items()}
            sub = {k: M.human_filter(v, human[k]) if k in human else v for k, v in sub.items()}
            agg = aggregate.epdms(sub, ec)
            agg["pdm_score_without_ec"] = raw["pdm_score_without_ec"]  # the official filter leaves it
        else:
            agg = raw
        out.update(sub)
        out.update(agg)
        out["ec"] = ec
        out["score"] = agg["epdms"]
        if setup.return_internals and "prev_states" in props:
            out["prev_states"] = props["prev_states"]
    if setup.return_internals:
        out.update(
            states=props["states"],
            ego_areas=m["ego_areas"],
            progress_raw=m["progress_raw"],
            reference_progress_raw=reference["raw"][scene_index],
            collision_time_idx=m["collision_time_idx"],
            ttc_time_idx=m["ttc_time_idx"],
        )
    return out


# --------------------------------------------------------------------------------------------------
# a group of rows in spans: what the scorer's calling thread, its threads and its worker processes run
def spans(total: int, *, chunk_size: int, workers: int = 1) -> list[tuple[int, int]]:
    """``[lo, hi)`` row spans of near-equal size, at most ``chunk_size`` rows each, and a multiple of
    ``workers`` spans when every worker gets at least `MIN_ROWS_PER_WORKER` rows.

    Example:
        >>> spans(10, chunk_size=4)
        [(0, 3), (3, 6), (6, 10)]
    """
    count = math.ceil(total / chunk_size)
    if workers > 1 and total >= workers * MIN_ROWS_PER_WORKER:
        count = workers * math.ceil(count / workers)
    edges = [total * j // count for j in range(count + 1)]
    return [(lo, hi) for lo, hi in itertools.pairwise(edges) if hi > lo]


def score_spans(
    rows: Rows, per: dict, extra: Tensor, extra_index: Tensor, setup: Setup, *, chunk_size: int,
    workers: int = 1,
) -> tuple[dict, dict]:
    """Score the per-scene rows ``extra [E, 41, 3]`` then the proposals, in spans of at most ``chunk_size``
    rows (in ``workers`` threads when there are enough rows).

    Returns the concatenated span results: ``every`` covers all ``E + N`` rows (``E`` per-scene rows
    first), ``props`` only the ``N`` proposal rows.
    """
    total = extra.shape[0] + rows.poses.shape[0]
    cut = spans(total, chunk_size=chunk_size, workers=workers)

    def run(span: tuple[int, int]) -> tuple[dict, dict]:
        return score_span(span, rows, per, extra, extra_index, setup)

    if workers > 1 and len(cut) > 1:
        with ThreadPoolExecutor(max_workers=min(workers, len(cut))) as pool:
            pieces = list(pool.map(run, cut))
    else:
        pieces = [run(span) for span in cut]
    every = {k: cat([p[0][k] for p in pieces]) for k in pieces[0][0]}
    props = {k: cat([p[1][k] for p in pieces if k in p[1]]) for k in pieces[-1][1]}
    return every, props


def score_scenes(
    scenes: Scene, flat: Tensor, prev_flat: Tensor | None, per_scene: int, interval_s: float,
    prev_interval_s: float, setup: Setup, *, chunk_size: int, workers: int = 1,
) -> dict:
    """Prepare, simulate and score ``b`` scenes with ``per_scene`` proposals each (rows scene-major); the
    per-scene rows (reference, human) are scored in the same spans as the proposals.

    Shapes:
        flat [b * per_scene, P, 3], prev_flat [b * per_scene, P', 3] or None -> columns [b * per_scene]
    """
    # one context for every span of this call: strip summaries only where the spans look
    per = prepare_scenes(scenes, setup, summarise=False)
    b = scenes.batch_size[0]
    scene_index = torch.arange(b, device=flat.device).repeat_interleave(per_scene)
    rows = Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
    extra, extra_index = extra_rows(per)
    every, props = score_spans(rows, per, extra, extra_index, setup, chunk_size=chunk_size, workers=workers)
    E = extra.shape[0]
    reference = reference_terms({k: v[:E] for k, v in every.items()}, b, setup)
    rest = {k: v[E:] for k, v in every.items()}
    return finish_rows(rest, props, per, reference, scene_index, setup)


def prepare_and_score_reference(scenes: Scene, setup: Setup, *, chunk_size: int) -> tuple[dict, dict]:
    """``(per, reference)`` of ``scenes [B]``: the prepared per-scene data and what proposals read of
    their per-scene rows (`reference_terms`), for `score_prepared`."""
    check_route(scenes)
    per = prepare_scenes(scenes, setup)
    extra, extra_index = extra_rows(per)
    every, _ = score_spans(Rows.none(extra), per, extra, extra_index, setup, chunk_size=chunk_size)
    reference = reference_terms(every, scenes.batch_size[0], setup)
    del per["extra"]
    return per, reference


def score_prepared(
    per: dict, reference: dict, flat: Tensor, prev_flat: Tensor | None, scene_index: Tensor,
    interval_s: float, prev_interval_s: float, setup: Setup, *, chunk_size: int, workers: int = 1,
) -> dict:
    """Simulate and score proposal rows of prepared scenes (their per-scene rows are already scored).

    Shapes:
        flat [n, P, 3], prev_flat [n, P', 3] or None, scene_index int64 [n] -> columns [n]
    """
    rows = Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
    none = flat.new_zeros(0, M.NUM_STATES, 3)
    every, props = score_spans(
        rows, per, none, scene_index[:0], setup, chunk_size=chunk_size, workers=workers
    )
    return finish_rows(every, props, per, reference, scene_index, setup)
