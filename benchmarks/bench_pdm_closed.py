"""PDM-Closed against the synthetic generator's own reference, and the planner's throughput.

On synthetic scenes (all 4 road types, ``plan_dataset`` order) the scene's ``reference_poses`` (the
generator's IDM reference) is compared with PDM-Closed's (`with_pdm_closed_reference`, the starting lane's
nominal speed limit from the generator's road), both scored by `PDMScorer`:

* progress of each reference along the centerline (the simulated reference's raw progress, the number
  that normalises every candidate's EP);
* the PDMS of each reference trajectory itself (its first 40 poses at 0.1 s, normalised by itself);
* the expert's EP and PDMS when normalised by each reference.

Throughput: scenes per second of ``PDMClosedPlanner.plan`` on the whole batch and one scene at a time
(same scenes, same run), and where the time goes (profile of one batched call).

    python benchmarks/bench_pdm_closed.py [--num-scenes 200] [--seed 0] [--versions v1] [--out FILE]
"""

from __future__ import annotations

import argparse
import cProfile
import datetime
import os
import platform
import pstats
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from explorevla_rl.planning import PDMClosedPlanner, with_pdm_closed_reference  # noqa: E402
from explorevla_rl.scenes.scene import stack_scenes  # noqa: E402
from explorevla_rl.scenes.synthetic.generate import generate_scenes, plan_dataset  # noqa: E402
from explorevla_rl.scenes.synthetic.world import build_world  # noqa: E402
from explorevla_rl.scoring import PDMScorer  # noqa: E402

# Official NAVSIM v1.1, one `simulate_proposals` + one `score_proposals` call on N + 1 trajectories, seconds
# per scene, Intel Xeon, 2 logical CPUs, single process (official_timing.md of the PDM parity set, table
# "batched s/scene", v1). PDM-Closed's own call scores its 15 proposals (N + 1 = 15).
OFFICIAL_BATCHED_V1_S = {8: 0.0581, 64: 0.2832}


def official_selection_s(num_trajectories: int = 15) -> float:
    """The official scorer's seconds for one batched call on ``num_trajectories`` (linear in N, 8 .. 64)."""
    (n0, t0), (n1, t1) = sorted(OFFICIAL_BATCHED_V1_S.items())
    n = num_trajectories - 1
    return t0 + (t1 - t0) * (n - n0) / (n1 - n0)


STAGES = {
    "build_observation": "planner observation",
    "build_corridor": "corridors",
    "light_obstacles": "red-light candidates",
    "_lead_update": "lead search (even steps)",
    "idm_step": "IDM updates",
    "path_interpolate": "pose updates (interpolation)",
    "score_proposals": "simulate + score the 15 proposals",
}


def build_scenes(num_scenes: int, seed: int):
    plans = plan_dataset(num_scenes=num_scenes, seed=seed, test_fraction=0.0)
    scenes = generate_scenes(plans, image_hw=(8, 14))
    # the starting lane's nominal limit (curves lower the generator's own target speed, not the lane's)
    limits = [
        float(build_world(seed=p.seed, road_type=p.road_type)["road"].speed_limit_mps.max()) for p in plans
    ]
    return plans, stack_scenes(scenes), torch.tensor(limits, dtype=torch.float64)


def compare(scenes, pdm_scenes, version: str) -> dict[str, torch.Tensor]:
    scorer = PDMScorer(version, return_internals=True)
    out = {}
    for name, sc in (("generator", scenes), ("pdm_closed", pdm_scenes)):
        ref = sc.reference_poses[:, None, :40]  # [B, 1, 40, 3] at 0.1 s
        own = scorer(sc, ref, interval_s=0.1)
        expert = scorer(sc, sc.expert_poses[:, None])
        out[f"{name}_progress_m"] = expert["reference_progress_raw"][:, 0]
        out[f"{name}_own_score"] = own["score"][:, 0]
        subs = [k for k in ("nc", "dac", "ddc", "tlc", "ttc", "comfort", "lk") if k in set(own.keys())]
        out[f"{name}_own_failed"] = [
            ",".join(k for k in subs if float(own[k][i, 0]) < 1.0 and (k != "ddc" or version == "v2")) or "-"
            for i in range(own.batch_size[0])
        ]
        out[f"{name}_expert_ep"] = expert["ep"][:, 0]
        out[f"{name}_expert_score"] = expert["score"][:, 0]
        out["expert_progress_m"] = expert["progress_raw"][:, 0]
    return out


def _mean(x: torch.Tensor) -> str:
    return f"{x.double().mean().item():.4f}" if x.numel() else "-"


def comparison_table(plans, res: dict[str, torch.Tensor]) -> str:
    road = [p.road_type for p in plans]
    kinds = [*sorted(set(road), key=road.index), "all"]
    rows = [
        "| road | scenes | progress gen (m) | progress PDM-C (m) | PDM-C < gen - 1 m | PDMS gen ref | "
        "PDMS PDM-C ref | expert EP / gen | expert EP / PDM-C | expert PDMS / gen | expert PDMS / PDM-C |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k in kinds:
        sel = torch.tensor([k == "all" or r == k for r in road])
        g, p = res["generator_progress_m"][sel], res["pdm_closed_progress_m"][sel]
        rows.append(
            f"| {k} | {int(sel.sum())} | {_mean(g)} | {_mean(p)} | {int((p < g - 1.0).sum())} | "
            f"{_mean(res['generator_own_score'][sel])} | {_mean(res['pdm_closed_own_score'][sel])} | "
            f"{_mean(res['generator_expert_ep'][sel])} | {_mean(res['pdm_closed_expert_ep'][sel])} | "
            f"{_mean(res['generator_expert_score'][sel])} | {_mean(res['pdm_closed_expert_score'][sel])} |"
        )
    return "\n".join(rows)


def worst_table(plans, res, pdm_plan, n: int = 8) -> str:
    diff = res["pdm_closed_progress_m"] - res["generator_progress_m"]
    order = torch.argsort(diff.abs(), descending=True)[:n]
    rows = [
        "| scene | road | progress gen (m) | progress PDM-C (m) | chosen proposal | PDMS gen ref | "
        "PDMS PDM-C ref | PDM-C ref fails |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i in order.tolist():
        idx = int(pdm_plan["proposal_index"][i])
        chosen = f"{idx} (path {idx // 5}, {0.2 * (idx % 5 + 1):.1f} x limit)"
        rows.append(
            f"| {i} | {plans[i].road_type} | {res['generator_progress_m'][i]:.2f} | "
            f"{res['pdm_closed_progress_m'][i]:.2f} | {chosen} | {res['generator_own_score'][i]:.3f} | "
            f"{res['pdm_closed_own_score'][i]:.3f} | {res['pdm_closed_own_failed'][i]} |"
        )
    return "\n".join(rows)


def diagnosis(scenes, res) -> str:
    """Which sub-scores the references fail, and how many slower PDM-Closed plans wait at a light that
    is red at t0 and green later (PDM-Closed knows only the t0 status; the generator plans with the log)."""
    lines = []
    for name in ("generator", "pdm_closed"):
        counts: dict[str, int] = {}
        for f in res[f"{name}_own_failed"]:
            counts[f] = counts.get(f, 0) + 1
        shown = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))
        lines.append(f"- {name} reference, scenes by failed sub-scores ('-' = none): {shown}")
    li = scenes.light_polygon_index.clamp(min=0)
    on_route = (
        torch.gather(scenes.polygon_on_route, 1, li) & scenes.light_valid & (scenes.light_polygon_index >= 0)
    )
    red_then_green = (on_route & scenes.light_red[:, :, 0] & ~scenes.light_red[:, :, 40]).any(-1)
    slower = res["pdm_closed_progress_m"] < res["generator_progress_m"] - 1.0
    lines.append(
        f"- PDM-Closed more than 1 m behind the generator: {int(slower.sum())} scenes, of which "
        f"{int((slower & red_then_green).sum())} have an on-route light red at t0 that is green at 4 s "
        f"(all scenes with such a light: {int(red_then_green.sum())})"
    )
    faster = res["pdm_closed_progress_m"] > res["generator_progress_m"] + 1.0
    lines.append(f"- PDM-Closed more than 1 m ahead of the generator: {int(faster.sum())} scenes")
    return "\n".join(lines)


def start_pose_effect(scenes, pdm_plan, res, version: str) -> str:
    """How much the reference's t0 state matters: NAVSIM tracks [on-path t0 pose, plan] while a `Scene`
    reference is tracked from [current ego pose, plan] (the scorer prepends the ego pose)."""
    from explorevla_rl.planning.selection import score_proposals
    from explorevla_rl.scoring.trajectory import relative_to_global

    local = torch.cat([pdm_plan["start_pose"][:, None], pdm_plan["reference_poses"][:, :40]], 1)  # [B, 41, 3]
    navsim_style = relative_to_global(local, scenes.ego_pose[:, -1])[:, None]  # [B, 1, 41, 3] global
    scored = score_proposals(scenes, navsim_style, version=version)
    ours = res["pdm_closed_progress_m"]
    theirs = scored["progress_raw"][:, 0]
    diff = (theirs - ours).abs()
    offset = torch.linalg.vector_norm(pdm_plan["start_pose"][:, :2], dim=-1)
    moved = offset > 1e-6
    zero_ours = res["pdm_closed_own_score"] == 0
    zero_theirs = scored["score"][:, 0] == 0
    mean_offset = offset[moved].mean().item() if bool(moved.any()) else 0.0
    return (
        "- t0 pose of the reference: the on-path t0 pose differs from the ego pose in "
        f"{int(moved.sum())} scenes (mean {mean_offset:.3f} m); tracking [on-path pose, plan] instead of "
        f"[ego pose, plan] changes the reference's progress by {diff.mean().item():.3f} m on average (max "
        f"{diff.max().item():.3f} m) and whether the reference scores 0 in "
        f"{int((zero_ours != zero_theirs).sum())} scenes"
    )


def throughput(scenes, limits, single: int, repeats: int) -> tuple[float, float]:
    planner = PDMClosedPlanner()
    B = scenes.batch_size[0]
    planner.plan(scenes[:2], speed_limit_mps=limits[:2])  # warm-up
    batched = []
    for _ in range(repeats):
        t = time.perf_counter()
        planner.plan(scenes, speed_limit_mps=limits)
        batched.append(time.perf_counter() - t)
    t = time.perf_counter()
    for i in range(single):
        planner.plan(scenes[i : i + 1], speed_limit_mps=limits[i : i + 1])
    one = (time.perf_counter() - t) / single
    return B / min(batched), 1.0 / one


def profile_table(scenes, limits) -> str:
    prof = cProfile.Profile()
    prof.enable()
    PDMClosedPlanner().plan(scenes, speed_limit_mps=limits)
    prof.disable()
    stats = pstats.Stats(prof).stats
    total = max(v[3] for v in stats.values())
    rows = ["| stage | s | share |", "|---|---|---|"]
    for (_, _, fn), v in sorted(stats.items(), key=lambda kv: -kv[1][3]):
        if fn in STAGES:
            rows.append(f"| {STAGES[fn]} (`{fn}`) | {v[3]:.3f} | {v[3] / total:.0%} |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-scenes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--versions", nargs="+", default=["v1"], choices=["v1", "v2"])
    ap.add_argument("--single", type=int, default=20, help="scenes planned one at a time for the ratio")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="also write the report (markdown) here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    plans, scenes, limits = build_scenes(args.num_scenes, args.seed)
    gen_s = time.perf_counter() - t0
    lines = [
        "# PDM-Closed benchmark (`benchmarks/bench_pdm_closed.py`)",
        "",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- machine: 2-core x86_64 CPU, no GPU ({platform.machine()}, torch threads {args.threads}; 1-min "
        f"load average {load0:.1f} at the start)",
        f"- command: `python benchmarks/bench_pdm_closed.py {' '.join(sys.argv[1:])}`".rstrip(),
        f"- scenes: {args.num_scenes} synthetic scenes (seed {args.seed}, all 4 road types; generated in "
        f"{gen_s:.0f} s); speed limit: the generator road's nominal limit",
        "",
    ]
    for version in args.versions:
        t = time.perf_counter()
        pdm_scenes = with_pdm_closed_reference(scenes, speed_limit_mps=limits, version=version)
        plan_s = time.perf_counter() - t
        pdm_plan = PDMClosedPlanner(version=version).plan(scenes, speed_limit_mps=limits)
        res = compare(scenes, pdm_scenes, version)
        lines += [
            f"## Reference comparison, selection and scoring {version} (planning took {plan_s:.1f} s)",
            "",
            comparison_table(plans, res),
            "",
            diagnosis(scenes, res),
            start_pose_effect(scenes, pdm_plan, res, version),
            "",
            "Largest progress differences:",
            "",
            worst_table(plans, res, pdm_plan),
            "",
        ]
    per_s, single_s = throughput(scenes, limits, min(args.single, args.num_scenes), args.repeats)
    lines += [
        "## Throughput (v1 selection)",
        "",
        "| mode | scenes/s | ratio |",
        "|---|---|---|",
        f"| batched ({args.num_scenes} scenes per call) | {per_s:.1f} | {per_s / single_s:.1f}x |",
        f"| one scene per call ({min(args.single, args.num_scenes)} calls) | {single_s:.1f} | 1.0x |",
        f"| official NAVSIM, scoring step alone (15 proposals, one batched call; the unroll not counted) | "
        f"<= {1.0 / official_selection_s():.1f} | {1.0 / (official_selection_s() * single_s):.2f}x |",
        "",
        "The official row is an upper bound for the official planner: "
        f"{official_selection_s() * 1e3:.0f} ms per scene for `simulate_proposals` + `score_proposals` on 15 "
        "trajectories, interpolated between N = 8 and N = 64 of the batched v1 timing in the reference "
        "set's official_timing.md (same machine class), without the Python/shapely IDM unroll, observation "
        "and map work that PDM-Closed also does. Our batched planner is "
        f"{per_s * official_selection_s():.1f}x faster than that scoring step alone.",
        "",
        "Where a batched call spends its time (cProfile, cumulative):",
        "",
        profile_table(scenes, limits),
        "",
        f"- 1-min load average at the end: {os.getloadavg()[0]:.1f}",
    ]
    report = "\n".join(lines) + "\n"
    print(report)
    if args.out:
        with open(args.out, "w") as f:
            f.write(report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
