"""``explorevla-rl score-cases FILE``: score NAVSIM parity cases and compare with the official numbers.

Every proposal is scored with v1 (PDMS) and v2 (EPDMS, raw and human-filtered); every sub-score, final
score, simulated state and internal (progress, first collision / TTC step, ego areas, comfort flags) is
compared with the stored official output. Discrete values must match exactly, continuous ones within
``1e-6``. The command prints one table row per metric and exits 1 on any mismatch.

Example:
    >>> import argparse
    >>> from explorevla_rl.scoring.commands import register
    >>> parser = argparse.ArgumentParser(prog="explorevla-rl")
    >>> register(parser.add_subparsers(dest="command"))
    >>> parser.parse_args(["score-cases", "cases.jsonl.gz", "--repeat", "2"]).repeat
    2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from explorevla_rl.scoring.parallel import PARALLEL

if TYPE_CHECKING:
    import torch

    from explorevla_rl.scenes.scene import Scene

# torch, the scorer and the case reader are imported by the functions that use them, so that building the
# command line parser stays light

__all__ = ["MetricRow", "check_cases", "format_table", "register", "score_cases"]

TOLERANCE = 1e-6
#: calls timed per batch by the throughput measurement (their median is reported)
TIMING_ROUNDS = 5
MAX_DEFAULT_WORKERS = 8
#: (label, scorer version, human filter, expected-output prefix)
MODES = (("v1", "v1", False, "v1"), ("v2", "v2", False, "v2/raw"), ("v2_hf", "v2", True, "v2/human_filtered"))
_DISCRETE_V1 = ("nc", "dac", "ddc", "ttc", "comfort")
_CONT_V1 = ("ep", "score")
_DISCRETE_V2 = ("nc", "dac", "ddc", "tlc", "ttc", "lk", "hc", "ec", "multiplicative_metrics_prod")
_CONT_V2 = ("ep", "pdm_score_without_ec", "epdms")


@dataclass
class MetricRow:
    """One line of the comparison table: a compared quantity over every proposal of the cases.

    Example:
        >>> import torch
        >>> row = _row("v1/ep", torch.tensor([0.5, 1.0]), torch.tensor([0.5, 0.9]), exact=False, cases=1)
        >>> row.values, row.mismatches, round(row.max_abs_diff, 6)
        (2, 1, 0.1)
    """

    metric: str
    cases: int
    values: int
    mismatches: int
    max_abs_diff: float


def _score_mode(
    scenes: Sequence[Scene],
    cases: Sequence[dict],
    version: str,
    human_filter: bool,
    *,
    chunk_size: int,
    device: torch.device,
    num_workers: int = 1,
    parallel: str = "threads",
) -> dict[tuple[int, int], dict[str, torch.Tensor]]:
    """Score every proposal of ``cases`` once; returns ``{(case, proposal): {key: value}}``."""
    from explorevla_rl.scenes.parity_cases import case_proposals
    from explorevla_rl.scenes.scene import stack_scenes
    from explorevla_rl.scoring.scorer import PDMScorer

    scorer = PDMScorer(
        version,
        human_filter=human_filter,
        chunk_size=chunk_size,
        num_workers=num_workers,
        parallel=parallel,
        return_internals=True,
    )
    out: dict[tuple[int, int], dict[str, torch.Tensor]] = {}
    for group in case_proposals(cases):
        batch = stack_scenes([scenes[i] for i in group.case_index]).to(device)
        prev = None if group.prev_poses is None or version == "v1" else group.prev_poses.to(device)
        res = scorer(
            batch,
            group.poses.to(device),
            interval_s=group.interval_s,
            prev_proposals=prev,
            prev_interval_s=group.prev_interval_s,
        ).cpu()
        for b, c in enumerate(group.case_index):
            for g in range(group.poses.shape[1]):
                if group.valid[b, g]:
                    out[(c, int(group.proposal_index[b, g]))] = {k: res[k][b, g] for k in res.keys()}  # noqa: SIM118
    scorer.close()
    return out


def _row(metric: str, mine: torch.Tensor, expected: torch.Tensor, *, exact: bool, cases: int) -> MetricRow:
    """Compare per proposal; ``inf`` (none) in ours equals ``NaN`` (null) in the reference."""
    import torch

    mine, expected = mine.to(torch.float64), expected.to(torch.float64)
    none_mine = torch.isinf(mine) | torch.isnan(mine)
    none_exp = torch.isnan(expected)
    diff = (mine - expected).abs()
    diff = torch.where(none_mine & none_exp, torch.zeros_like(diff), diff)
    diff = torch.where(none_mine ^ none_exp, torch.full_like(diff, math.inf), diff)
    per = diff.reshape(diff.shape[0], -1).amax(-1) if diff.ndim > 1 else diff
    bad = per > (0.0 if exact else TOLERANCE)
    return MetricRow(
        metric, cases, int(per.numel()), int(bad.sum()), float(per.max()) if per.numel() else 0.0
    )


def check_cases(
    cases: Sequence[dict],
    *,
    chunk_size: int = 4096,
    device: str | torch.device = "cpu",
    num_workers: int = 1,
    parallel: str = "threads",
) -> list[MetricRow]:
    """Score ``cases`` with every mode and compare every output; one `MetricRow` per compared quantity."""
    import torch

    from explorevla_rl.scenes.parity_cases import case_to_scene, expected_outputs

    device = torch.device(device)
    scenes = [case_to_scene(c) for c in cases]
    expected = [expected_outputs(c) for c in cases]
    keys = [(c, j) for c, case in enumerate(cases) for j in range(len(case["proposals"]))]
    n_cases = len(cases)

    def exp(name: str) -> torch.Tensor:
        return torch.cat([e[name] for e in expected])

    rows: list[MetricRow] = []
    for label, version, human_filter, prefix in MODES:
        res = _score_mode(
            scenes,
            cases,
            version,
            human_filter,
            chunk_size=chunk_size,
            device=device,
            num_workers=num_workers,
            parallel=parallel,
        )

        def mine(name: str, res=res) -> torch.Tensor:
            return torch.stack([res[k][name] for k in keys])

        discrete, continuous = (_DISCRETE_V1, _CONT_V1) if version == "v1" else (_DISCRETE_V2, _CONT_V2)
        for m in discrete:
            rows.append(_row(f"{label}/{m}", mine(m), exp(f"{prefix}/{m}"), exact=True, cases=n_cases))
        for m in continuous:
            rows.append(_row(f"{label}/{m}", mine(m), exp(f"{prefix}/{m}"), exact=False, cases=n_cases))
        if human_filter:
            continue
        ver = version
        rows.append(
            _row(
                f"{label}/progress_raw",
                mine("progress_raw"),
                exp(f"{ver}/progress_raw"),
                exact=False,
                cases=n_cases,
            )
        )
        rows.append(
            _row(
                f"{label}/ref_progress_raw",
                mine("reference_progress_raw"),
                exp(f"{ver}/ref_progress_raw"),
                exact=False,
                cases=n_cases,
            )
        )
        for m in ("collision_time_idx", "ttc_time_idx"):
            rows.append(_row(f"{label}/{m}", mine(m), exp(f"{ver}/{m}"), exact=True, cases=n_cases))
        rows.append(
            _row(f"{label}/sim_states", mine("states"), exp("sim_states"), exact=False, cases=n_cases)
        )
        if version == "v1":
            rows.append(
                _row("v1/ego_areas", mine("ego_areas"), exp("v1/ego_areas"), exact=True, cases=n_cases)
            )
            rows.append(
                _row(
                    "v1/comfort_flags",
                    mine("comfort_flags"),
                    exp("v1/comfort_flags"),
                    exact=True,
                    cases=n_cases,
                )
            )
        else:
            rows.append(
                _row(
                    "v2/prev_sim_states",
                    mine("prev_states"),
                    exp("prev_sim_states"),
                    exact=False,
                    cases=n_cases,
                )
            )
    return rows


def throughput(
    cases: Sequence[dict],
    *,
    repeat: int,
    chunk_size: int = 4096,
    device: str | torch.device = "cpu",
    num_workers: int = 1,
    parallel: str = "threads",
) -> tuple[dict, int]:
    """Score all proposals replicated ``repeat`` times as one batch per sampling; proposals/s per version.

    Each batch is scored from its scenes (``proposals_per_s``: the call builds the scenes' metric context
    and scores their reference rows) and from scenes prepared beforehand by `PDMScorer.prepare`
    (``prepared_proposals_per_s``, as NAVSIM scores from its metric cache; ``prepare_seconds`` is the
    preparation's time, not counted in the other); each time is the median of `TIMING_ROUNDS` calls.
    Returns ``({"v1": {...}, "v2": {...}}, mismatches)`` where mismatches counts replicated scores (either
    way) that differ from the single-copy scores (a batch must give the same numbers as each proposal
    alone).
    """
    import torch

    from explorevla_rl.scenes.parity_cases import case_proposals, case_to_scene
    from explorevla_rl.scenes.scene import stack_scenes
    from explorevla_rl.scoring.scorer import PDMScorer

    device = torch.device(device)
    scenes = [case_to_scene(c) for c in cases]
    groups = case_proposals(cases)
    result, mismatches = {}, 0

    def timed(fn, *args, **kwargs):
        """The value of one call and the median wall time of `TIMING_ROUNDS` calls."""
        seconds = []
        for _ in range(TIMING_ROUNDS):
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            value = fn(*args, **kwargs)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            seconds.append(time.perf_counter() - start)
        return value, statistics.median(seconds)

    for version in ("v1", "v2"):
        scorer = PDMScorer(version, chunk_size=chunk_size, num_workers=num_workers, parallel=parallel)
        total, seconds, prepared_seconds, prepare_seconds = 0, 0.0, 0.0, 0.0
        for group in groups:
            batch = stack_scenes([scenes[i] for i in group.case_index]).to(device)
            poses = group.poses.to(device)
            prev = None if version == "v1" or group.prev_poses is None else group.prev_poses.to(device)
            times = {"interval_s": group.interval_s, "prev_interval_s": group.prev_interval_s}
            single = scorer(batch, poses, prev_proposals=prev, **times)["score"]
            big = poses.repeat(1, repeat, 1, 1)  # [B, G * R, P, 3]
            big_prev = None if prev is None else prev.repeat(1, repeat, 1, 1)
            kw = {**times, "prev_proposals": big_prev}
            out, s = timed(scorer, batch, big, **kw)
            scores, seconds = out["score"], seconds + s
            prepared, s = timed(scorer.prepare, batch)
            prepare_seconds += s
            out, s = timed(scorer, prepared, big, **kw)
            from_prepared, prepared_seconds = out["score"], prepared_seconds + s
            valid = group.valid.to(device).repeat(1, repeat)
            total += int(valid.sum())
            for got in (scores, from_prepared):
                diff = (got - single.repeat(1, repeat)).abs()
                mismatches += int(((diff > TOLERANCE) & valid).sum())
        scorer.close()
        result[version] = {
            "proposals": total,
            "seconds": seconds,
            "proposals_per_s": total / max(seconds, 1e-12),
            "prepared_seconds": prepared_seconds,
            "prepared_proposals_per_s": total / max(prepared_seconds, 1e-12),
            "prepare_seconds": prepare_seconds,
        }
    return result, mismatches


def default_workers() -> int:
    """One scoring worker per CPU core this process may use, at most `MAX_DEFAULT_WORKERS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, MAX_DEFAULT_WORKERS))


def format_table(rows: Sequence[MetricRow]) -> str:
    """The comparison table as text (one line per metric)."""
    width = max(len(r.metric) for r in rows) if rows else 6
    lines = [f"{'metric':<{width}}  {'cases':>5}  {'values':>6}  {'mismatches':>10}  {'max |diff|':>10}"]
    for r in rows:
        lines.append(
            f"{r.metric:<{width}}  {r.cases:>5}  {r.values:>6}  {r.mismatches:>10}  {r.max_abs_diff:>10.3g}"
        )
    return "\n".join(lines)


def score_cases(args: argparse.Namespace) -> int:
    """Entry point of ``score-cases``; returns 0 when every value matches, 1 otherwise."""
    from explorevla_rl.scenes.parity_cases import load_cases

    cases = list(load_cases(args.file))
    if not cases:
        raise ValueError(f"{args.file}: no cases found (expected one JSON object per line)")
    rows = check_cases(
        cases,
        chunk_size=args.chunk_size,
        device=args.device,
        num_workers=args.workers,
        parallel=args.parallel,
    )
    print(format_table(rows))
    mismatches = sum(r.mismatches for r in rows)
    report: dict = {"cases": len(cases), "mismatches": mismatches, "rows": [r.__dict__ for r in rows]}
    if args.repeat:
        speed, speed_mismatches = throughput(
            cases,
            repeat=args.repeat,
            chunk_size=args.chunk_size,
            device=args.device,
            num_workers=args.workers,
            parallel=args.parallel,
        )
        mismatches += speed_mismatches
        report.update(speed)
        report["mismatches"] = mismatches
        report["repeat"] = args.repeat
        for version in ("v1", "v2"):
            s = speed[version]
            print(
                f"{version}: {s['proposals']} proposals in {s['seconds']:.3f} s = {s['proposals_per_s']:.0f} "
                f"proposals/s; from prepared scenes {s['prepared_seconds']:.3f} s = "
                f"{s['prepared_proposals_per_s']:.0f} proposals/s (prepared in {s['prepare_seconds']:.3f} s) "
                f"(x{args.repeat} batch; {speed_mismatches} differ from single scoring)"
            )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=2)
    print(
        f"{len(cases)} cases: {'OK, every value matches' if mismatches == 0 else f'{mismatches} MISMATCHES'}"
    )
    return 0 if mismatches == 0 else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``score-cases`` to the ``explorevla-rl`` command."""
    p = subparsers.add_parser(
        "score-cases",
        help="score NAVSIM parity cases and compare with the official numbers",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("file", help="parity cases, .jsonl or .jsonl.gz (one case per line)")
    p.add_argument(
        "--repeat",
        type=int,
        default=0,
        metavar="R",
        help="also score all proposals replicated R times as one batch and report proposals/s",
    )
    p.add_argument("--json", default=None, metavar="OUT", help="write the comparison and throughput as JSON")
    p.add_argument("--chunk-size", type=int, default=4096, help="proposals scored together (default 4096)")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    p.add_argument(
        "--workers",
        type=int,
        default=default_workers(),
        metavar="N",
        help="processes (or threads) scoring shares of large batches concurrently on CPU (default: one per "
        f"CPU core, at most {MAX_DEFAULT_WORKERS}: {default_workers()} here)",
    )
    p.add_argument(
        "--parallel",
        choices=PARALLEL,
        default="processes",
        help="how --workers run: worker processes (default; scale with the cores) or threads of this process",
    )
    p.set_defaults(func=score_cases)
