"""PDM scorer throughput: proposals per second for B x G in {1, 8, 64, 512, 4096}, v1 and v2, on CPU.

Scenes are the public parity cases (8 x 0.5 s proposals), repeated to reach B scenes with G = 8
proposals each (G = 1 for a single proposal). The ratio column compares with the official NAVSIM
pipeline's time per proposal on the same machine class (one official ``pdm_score`` call per proposal,
``official_timing.md`` of the parity set). A profile of the largest batch shows where the time goes.

Every setting ``TxW`` (T torch intra-op threads, W scorer worker threads, ``PDMScorer(num_workers=W)``;
``TxWp``: W worker processes, ``parallel="processes"``) is timed in two modes: ``plain`` calls pass the
scenes, so each call builds their metric context and scores their reference rows; ``prepared`` calls
pass `PreparedScenes` made once by ``PDMScorer.prepare`` (what NAVSIM's metric cache holds; the official
timing, too, excludes building it), whose preparation time is reported beside. ``prepared + 1 row`` calls
score one more row per scene on prepared scenes (its logged human trajectory, the same 8 x 0.5 s sampling,
standing in for the PDM-Closed reference) and count only the G proposals: the official pairwise call, too,
starts from cached scene objects and simulates and scores the reference with every proposal (so it scores
two rows per proposal; this mode, 1 + 1/G). For each version and size
the settings and modes take turns, call by call, so a change in the machine's load hits them alike. The
markdown goes to stdout (and to ``--out`` when given).

    python benchmarks/bench_pdm.py [--sizes 1 8 64 512 4096] [--repeats 3] [--settings 1x1 1x2 1x2p]
        [--out FILE]
"""

from __future__ import annotations

import argparse
import cProfile
import datetime
import os
import platform
import pstats
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from explorevla_rl.scenes.parity_cases import case_proposals, case_to_scene, load_cases  # noqa: E402
from explorevla_rl.scenes.scene import stack_scenes  # noqa: E402
from explorevla_rl.scoring.scorer import PDMScorer  # noqa: E402

ASSET = os.path.join(ROOT, "tests", "assets", "pdm_cases_public.jsonl.gz")

# Official NAVSIM pipeline, seconds per proposal, pairwise protocol (one `pdm_score` call per proposal),
# Intel Xeon, 2 logical CPUs, single process, Python 3.11.7.
# Source: official_timing.md of the PDM parity set (table "pairwise s/proposal"):
OFFICIAL_S_PER_PROPOSAL = {
    "v1": 0.0211,  # v1, N = 1 (0.0236 at N = 8, 0.0215 at N = 64)
    "v2": 0.0285,  # v2, N = 1 (0.0314 at N = 8, 0.0321 at N = 64; about 32 ms)
}
# stages reported by the profile (function name -> label)
STAGES = {
    "resample_to_states": "trajectory resampling",
    "simulate": "LQR + bicycle simulation",
    "build_context": "per-scene context",
    "ego_areas": "ego areas (point in polygon)",
    "ego_contacts": "ego-agent contacts (NC, and TTC's unmoved boxes)",
    "no_at_fault_collision": "NC (at-fault rules)",
    "time_to_collision": "TTC (moved-box contacts)",
    "traffic_light_compliance": "TLC (box vs red polygons)",
    "lane_keeping_far": "LK (distance to centerline)",
    "progress_raw": "progress (projection)",
    "center_steps": "box centres and steps (EP / DDC inputs)",
    "comfort_v1": "comfort v1",
    "history_comfort": "history comfort (v2)",
    "history_states": "history states (v2)",
}


def build_inputs(size: int):
    cases = list(load_cases(ASSET))
    group = next(g for g in case_proposals(cases) if (g.num_poses, g.interval_s) == (8, 0.5))
    scenes = [case_to_scene(cases[i]) for i in group.case_index]
    G = 1 if size == 1 else 8
    B = size // G
    rows = [i % len(scenes) for i in range(B)]
    batch = stack_scenes([scenes[i] for i in rows])
    poses = group.poses[rows][:, :G]  # [B, G, 8, 3]
    return batch, poses


#: how the scenes reach a call (see the module docstring): plain scenes, prepared scenes, and prepared scenes
#: with one more row per scene scored in the call, as the official pairwise call scores its reference
MODES = ("plain", "prepared", "prepared + 1 row")

#: the yardstick: a fixed float64 elementwise workload (torch, one thread), timed alone and in two processes
YARDSTICK_ROUNDS = 2000


def cpu_model() -> str:
    """The CPU's model name and clock (Linux ``/proc/cpuinfo``), else what `platform` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            fields = (line.partition(":") for line in fh)
            info = {key.strip(): value.strip() for key, _, value in fields if value}
    except OSError:
        return platform.processor() or platform.machine()
    model = info.get("model name", platform.machine())
    return f"{model} at {float(info['cpu MHz']):,.0f} MHz" if "cpu MHz" in info else model


def _yardstick_run(queue=None) -> float:
    torch.set_num_threads(1)
    x = torch.linspace(0.0, 1.0, 100_000, dtype=torch.float64)
    start = time.perf_counter()
    for _ in range(YARDSTICK_ROUNDS):
        x.mul(x).add_(x)
    seconds = time.perf_counter() - start
    if queue is not None:
        queue.put(seconds)
    return seconds


def yardstick() -> tuple[float, float]:
    """Seconds of the fixed workload alone, and the mean of two copies run at once in two processes (how
    much a second core adds on this machine: two cores give equal numbers; a shared core, about twice)."""
    import multiprocessing

    alone = min(_yardstick_run() for _ in range(3))
    context = multiprocessing.get_context("spawn" if sys.platform == "win32" else "fork")
    queue = context.Queue()
    other = context.Process(target=_yardstick_run, args=(queue,))
    other.start()
    mine = _yardstick_run()
    theirs = queue.get()
    other.join()
    return alone, (mine + theirs) / 2


def parse_setting(text: str) -> tuple[int, int, str]:
    """``"TxW"`` -> (torch threads, scorer worker threads, "threads"); ``"TxWp"``: worker processes."""
    body = text.lower()
    parallel = "processes" if body.endswith("p") else "threads"
    try:
        threads, workers = (int(part) for part in body.rstrip("p").split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            "a setting is TxW (torch threads x scorer worker threads, e.g. 1x2) or TxWp (W worker "
            f"processes, e.g. 1x2p); got {text!r}"
        ) from None
    if threads < 1 or workers < 1:
        raise argparse.ArgumentTypeError(f"threads and workers must be >= 1, got {text!r}")
    return threads, workers, parallel


def setting_name(setting: tuple[int, int, str]) -> str:
    threads, workers, parallel = setting
    return f"{threads} x {workers}" + (" processes" if parallel == "processes" and workers > 1 else "")


def time_settings(version, settings, scenes, poses, repeats: int) -> tuple[dict, float]:
    """Median wall-clock and process CPU seconds (the worker processes' CPU is not counted: see the
    CPU column's note) of one call per (setting, mode), taking turns; and the seconds of one
    ``prepare``."""
    scorers = {s: PDMScorer(version, num_workers=s[1], parallel=s[2]) for s in settings}
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    prepared = PDMScorer(version).prepare(scenes)
    prepare_s = time.perf_counter() - t0
    # the scene's human trajectory as one more row per scene (the reference row of a pairwise call)
    human = torch.where(scenes.has_expert[:, None, None], scenes.expert_poses, poses[:, 0])  # [B, 8, 3]
    plus_one = torch.cat([poses, human[:, None].to(poses.dtype)], 1)  # [B, G + 1, 8, 3]
    inputs = {
        "plain": (scenes, poses),
        "prepared": (prepared, poses),
        "prepared + 1 row": (prepared, plus_one),
    }
    keys = [(s, m) for s in settings for m in MODES]
    for setting, mode in keys:  # warm-up (allocator, caches, thread pools, worker processes)
        torch.set_num_threads(setting[0])
        scorers[setting](*inputs[mode])
    wall = {k: [] for k in keys}
    cpu = {k: [] for k in keys}
    for _ in range(repeats):
        for setting, mode in keys:
            torch.set_num_threads(setting[0])
            w0, c0 = time.perf_counter(), time.process_time()
            scorers[setting](*inputs[mode])
            wall[(setting, mode)].append(time.perf_counter() - w0)
            cpu[(setting, mode)].append(time.process_time() - c0)
    for scorer in scorers.values():
        scorer.close()
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in keys}, prepare_s


def profile(scorer, scenes, poses) -> list[tuple[str, float]]:
    scorer(scenes, poses)  # warm-up
    prof = cProfile.Profile(time.process_time)
    start = time.process_time()
    prof.enable()
    scorer(scenes, poses)
    prof.disable()
    total = time.process_time() - start
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    out = [("total", total)]
    for name, label in STAGES.items():
        cum = sum(v[3] for k, v in stats.items() if k[2] == name and "explorevla_rl" in k[0])
        if cum > 0:
            out.append((label, cum))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 8, 64, 512, 4096])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--settings",
        type=parse_setting,
        nargs="+",
        default=[(1, 1, "threads"), (1, 2, "threads"), (1, 2, "processes")],
        help="TxW: T torch threads, W scorer worker threads; TxWp: W worker processes "
        "(default: 1x1 1x2 1x2p)",
    )
    parser.add_argument("--out", default=None, help="also write the markdown to this file")
    args = parser.parse_args()
    settings = list(dict.fromkeys(args.settings))
    lines = [
        "| version | B x G | threads x workers | scenes | wall s / call | proposals / s | x official "
        "| CPU s / call (this process) | prepare s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    stick_alone_s, stick_pair_s = yardstick()
    load_before = os.getloadavg()
    results = {}
    for version in ("v1", "v2"):
        for size in args.sizes:
            scenes, poses = build_inputs(size)
            n = poses.shape[0] * poses.shape[1]
            official = OFFICIAL_S_PER_PROPOSAL[version]
            timed, prepare_s = time_settings(version, settings, scenes, poses, args.repeats)
            for (setting, mode), (wall, cpu) in timed.items():
                rate = n / wall
                results[(version, size, setting, mode)] = rate
                prep = f"{prepare_s:.4f}" if mode != "plain" else ""
                line = (
                    f"| {version} | {size} | {setting_name(setting)} | {mode} | {wall:.4f} | {rate:,.0f} | "
                    f"{official * rate:,.0f} | {cpu:.4f} | {prep} |"
                )
                lines.append(line)
                print(line, flush=True)
    load_mid = os.getloadavg()
    big = max(args.sizes)
    scenes, poses = build_inputs(big)
    torch.set_num_threads(1)
    prof_lines = []
    for version in ("v1", "v2"):
        scorer = PDMScorer(version)
        for mode, given in (("plain", scenes), ("prepared", scorer.prepare(scenes))):
            prof_lines.append(
                f"\nProfile, {version}, {mode}, B x G = {big}, 1 thread (cProfile cumulative CPU seconds; "
                "the rest is the scorer's own glue and the small metrics):\n"
            )
            prof_lines.append("| stage | seconds | share |")
            prof_lines.append("|---|---|---|")
            rows = profile(scorer, given, poses)
            total = rows[0][1]
            for label, sec in rows:
                prof_lines.append(f"| {label} | {sec:.3f} | {100 * sec / total:.0f}% |")
            rest = total - sum(sec for _, sec in rows[1:])  # the stages do not call each other
            prof_lines.append(f"| rest | {rest:.3f} | {100 * rest / total:.0f}% |")
    print("\n".join(prof_lines))
    load = os.getloadavg()
    best = {
        (version, mode): max(
            (rate, setting_name(setting))
            for (v, size, setting, m), rate in results.items()
            if v == version and size == 4096 and m == mode
        )
        for version in ("v1", "v2")
        for mode in MODES
        if any(v == version and size == 4096 and m == mode for v, size, _, m in results)
    }
    header = [
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- machine: {cpu_model()}, {os.cpu_count()} logical CPUs, no GPU, shared with other jobs:",
        f"  load average {load_before[0]:.1f} before the table, {load_mid[0]:.1f} after it, "
        f"{load[0]:.1f} after the profile; yardstick (a fixed one-thread torch workload):",
        f"  {stick_alone_s:.3f} s alone, {stick_pair_s:.3f} s each with two processes at once",
        f"- command: `python benchmarks/bench_pdm.py --repeats {args.repeats} --settings "
        + " ".join(f"{t}x{w}" + ("p" if p == "processes" else "") for t, w, p in settings)
        + "`",
        f"- torch {torch.__version__}, float64, {platform.python_version()}; inputs: public parity cases",
        "  (8 x 0.5 s proposals), G = 8 (G = 1 at B x G = 1); v2 raw (no human filter, no EC),",
        "  as in the official timing; threads x workers = torch intra-op threads x `PDMScorer(num_workers=)`",
        "  (threads, or worker processes with `parallel=\"processes\"`); scenes: `plain` = a Scene batch per",
        "  call (context and reference rows built in the call), `prepared` = `PDMScorer.prepare` once",
        "  (prepare s: its one-thread time for the whole batch, not in the call's time), `prepared + 1 row`",
        "  = prepared scenes with one more row per scene scored in the call (the human trajectory standing",
        "  in for the reference that every official pairwise call scores; only the G proposals counted);",
        "  the CPU column counts this process only (not the worker processes)",
        "- official: NAVSIM pairwise protocol, 21.1 ms / proposal (v1), 28.5 ms (v2, N = 1;",
        "  32.1 ms at N = 64), official_timing.md of the parity set (Intel Xeon, 2 logical CPUs)",
        "",
    ]
    targets = [
        "",
        "Targets at B x G = 4096: v1 >= 20,000 proposals/s, v2 >= 14,000; best measured (wall): "
        + ", ".join(f"{v} {mode} {rate:,.0f} ({setting})" for (v, mode), (rate, setting) in best.items())
        + ".",
    ]
    text = "\n".join(header + lines + targets + prof_lines) + "\n"
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            fh.write(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
