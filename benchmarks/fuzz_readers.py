"""Fuzz the scene-log, reference-case and checkpoint readers with many hypothesis examples; print outcomes.

Runs the oracles of ``tests/fuzz/harness.py`` (the default test suite runs the same ones with few examples)
on ``--examples`` damaged inputs per target, never stopping at a failure: every outcome is counted, and every
contract break ("leak": an undocumented exception, a message that names no file, changed data returned) is
grouped by where it was raised, with the first input that showed it.

    python benchmarks/fuzz_readers.py --examples 2000
    python benchmarks/fuzz_readers.py --examples 200 --targets load_cases,case_to_scene --seed 3
    python benchmarks/fuzz_readers.py --examples 2000 --memory-gib 1 \
        --targets score_cases_bytes,score_cases_edits,grpo_checkpoint,stage1_checkpoint,trainer_state

The address space is capped at what the process maps after start-up plus ``--memory-gib``: an input that
makes a reader try a larger allocation shows as a leak (``MemoryError`` or an allocator error anywhere in
the exception chain), not as a killed process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the tests' own import root (as pytest sets it)
sys.path.insert(0, str(REPO))

import torch  # noqa: E402
from fuzz import harness  # noqa: E402
from fuzz.known_leaks import known_leak  # noqa: E402
from fuzz.mutations import case_edit, damaged, mcap_boundaries  # noqa: E402
from hypothesis import HealthCheck, Phase, given, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

TARGETS = ("read_log", "log_reader", "scenes_check", "dataset", "load_cases", "case_to_scene",
           "score_cases_bytes", "score_cases_edits", "grpo_checkpoint", "stage1_checkpoint", "trainer_state")
#: checkpoint targets -> the loader of `checkpoint_harness.LOADERS` they run
CHECKPOINT_TARGETS = {
    "grpo_checkpoint": "grpo", "stage1_checkpoint": "stage1", "trainer_state": "trainer_state"
}


class Tally:
    """Outcome counts of one target, and each distinct leak with its count and first input."""

    def __init__(self) -> None:
        self.labels: Counter[str] = Counter()
        self.leaks: dict[tuple[str, str], list] = {}
        self.examples = 0

    def add(self, outcome: harness.Outcome, described_input: str) -> None:
        self.examples += 1
        self.labels[outcome.label] += 1
        if outcome.leak is not None:
            where = outcome.leak.split(" -- ", 1)[1] if " -- " in outcome.leak else ""
            entry = self.leaks.setdefault((outcome.label, where), [0, described_input, outcome.leak])
            entry[0] += 1


def _mcap_runner(name: str, work: Path, seeds: dict, dataset: tuple[Path, list] | None, tally: Tally):
    boundaries = {key: mcap_boundaries(s.data) for key, s in seeds.items()}
    target = work / "damaged.mcap"

    @given(st.data())
    def run(data):
        key = "one_chunk" if name == "dataset" else data.draw(st.sampled_from(sorted(seeds)))
        bytes_, text = data.draw(damaged(seeds[key].data, boundaries[key]))
        described = f"{key}.mcap ({len(seeds[key].data)} bytes): {text}"
        if name == "dataset":
            root, originals = dataset
            (root / "logs" / "log_a.mcap").write_bytes(bytes_)
            tally.add(harness.fuzz_dataset(root, originals), described)
            return
        target.write_bytes(bytes_)
        if name == "read_log":
            outcome = harness.fuzz_read_log(target, seeds[key].scenes)
        elif name == "log_reader":
            outcome = harness.fuzz_log_reader(target, seeds[key].scenes)
        else:
            outcome = harness.fuzz_scenes_check(target, seeds[key].scenes, work, intact=seeds[key].data)
        tally.add(outcome, described)

    return run


def _reference_runner(name: str, work: Path, case: dict, tally: Tally):
    intact = {
        suffix: harness.write_cases(work / f"intact{suffix}", [case, case])
        for suffix in (".jsonl", ".jsonl.gz")
    }
    boundaries = {suffix: [0, len(data) // 2, max(len(data) - 8, 0)] for suffix, data in intact.items()}

    @given(st.data())
    def run(data):
        if name == "load_cases":
            suffix = data.draw(st.sampled_from(sorted(intact)))
            bytes_, text = data.draw(damaged(intact[suffix], boundaries[suffix]))
            path = work / f"damaged{suffix}"
            path.write_bytes(bytes_)
            tally.add(
                harness.fuzz_reference_file(path), f"2 cases{suffix} ({len(intact[suffix])} bytes): {text}"
            )
            return
        keys, op, value, text = data.draw(case_edit(case))
        path = work / "edited.jsonl"
        harness.write_cases(path, [harness.mutate_case(case, keys, op, value)])
        tally.add(harness.fuzz_reference_file(path, keys=[k for k in keys if isinstance(k, str)]), text)

    return run


def _scoring_runner(name: str, work: Path, case: dict, tally: Tally):
    """What ``score-cases`` reads (`harness.fuzz_scoring_file`): a full case (3 proposals, every output),
    damaged as bytes (``.jsonl`` / ``.jsonl.gz``) or edited as JSON."""
    intact = {
        suffix: harness.write_cases(work / f"scoring{suffix}", [case]) for suffix in (".jsonl", ".jsonl.gz")
    }
    boundaries = {suffix: [0, len(data) // 2, max(len(data) - 8, 0)] for suffix, data in intact.items()}

    @given(st.data())
    def run(data):
        if name == "score_cases_bytes":
            suffix = data.draw(st.sampled_from(sorted(intact)))
            bytes_, text = data.draw(damaged(intact[suffix], boundaries[suffix]))
            path = work / f"scoring_damaged{suffix}"
            path.write_bytes(bytes_)
            described = f"1 case{suffix} ({len(intact[suffix])} bytes): {text}"
            tally.add(harness.fuzz_scoring_file(path), described)
            return
        keys, op, value, text = data.draw(case_edit(case))
        path = work / "scoring_edited.jsonl"
        harness.write_cases(path, [harness.mutate_case(case, keys, op, value)])
        tally.add(harness.fuzz_scoring_file(path, keys=[k for k in keys if isinstance(k, str)]), text)

    return run


def _checkpoint_runner(name: str, seeds, tally: Tally):
    """A checkpoint loader on one damaged file of its checkpoint: bytes damaged (flips, cuts, inserts ...)
    or, for a JSON file, the JSON edited (a key deleted, a wrong type, NaN, 10**9 ...)."""
    from fuzz import checkpoint_harness

    loader = CHECKPOINT_TARGETS[name]
    files = checkpoint_harness.LOADERS[loader][0]

    @given(st.data())
    def run(data):
        file = data.draw(st.sampled_from(files))
        intact = seeds.data[file]
        if file.endswith(("_config", "_json")) and data.draw(st.booleans()):
            value = json.loads(intact)
            keys, op, new, text = data.draw(case_edit(value))
            seeds.files[file].write_text(json.dumps(harness.mutate_case(value, keys, op, new)))
        else:
            bytes_, text = data.draw(damaged(intact, [0, 8, len(intact) // 2, max(len(intact) - 8, 0)]))
            seeds.files[file].write_bytes(bytes_)
        try:
            tally.add(checkpoint_harness.fuzz_checkpoint(loader, seeds, file),
                      f"{seeds.files[file].name} of {file} ({len(intact)} bytes): {text}")
        finally:
            seeds.restore()

    return run


def _limit_memory(extra_gib: float) -> None:
    """Cap the address space at what is mapped now plus ``extra_gib`` (a runaway allocation: MemoryError)."""
    with open("/proc/self/status") as fh:
        vm_kib = next(int(line.split()[1]) for line in fh if line.startswith("VmSize:"))
    limit = vm_kib * 1024 + int(extra_gib * (1 << 30))
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000, help="hypothesis examples per target")
    parser.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated subset of {TARGETS}")
    parser.add_argument("--seed", type=int, default=0, help="hypothesis seed (same seed, same inputs)")
    parser.add_argument("--memory-gib", type=float, default=3.0, help="address space allowed beyond start-up")
    args = parser.parse_args(argv)
    names = [n for n in args.targets.split(",") if n]
    unknown = sorted(set(names) - set(TARGETS))
    if unknown:
        parser.error(f"unknown targets {unknown}; choose from {TARGETS}")
    torch.set_num_threads(1)
    _limit_memory(args.memory_gib)
    fuzz = settings(
        max_examples=args.examples,
        deadline=None,
        database=None,
        phases=[Phase.generate],  # count outcomes; no shrinking (nothing raises)
        suppress_health_check=list(HealthCheck),
    )
    print(
        f"# fuzz_readers: {args.examples} examples per target, seed {args.seed}, "
        f"{platform.machine()} {os.cpu_count()} CPU(s), python {platform.python_version()}"
    )
    total_leaks = 0
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        seeds = harness.mcap_seeds(work)
        dataset = harness.dataset_seed(work)
        case = harness.reference_case()
        scoring = harness.scoring_case()
        checkpoints = None
        if set(names) & set(CHECKPOINT_TARGETS):
            from fuzz import checkpoint_harness

            checkpoints = checkpoint_harness.checkpoint_seeds(work / "checkpoints")
        for name in names:
            tally = Tally()
            if name in ("load_cases", "case_to_scene"):
                run = _reference_runner(name, work, case, tally)
            elif name.startswith("score_cases"):
                run = _scoring_runner(name, work, scoring, tally)
            elif name in CHECKPOINT_TARGETS:
                run = _checkpoint_runner(name, checkpoints, tally)
            else:
                run = _mcap_runner(name, work, seeds, dataset, tally)
            start = time.perf_counter()
            seed(args.seed)(fuzz(run))()
            seconds = time.perf_counter() - start
            print(f"\n## {name}: {tally.examples} inputs in {seconds:.1f} s")
            for label, count in tally.labels.most_common():
                print(f"  {count:6d}  {label}")
            for (_label, _), (count, described, text) in sorted(
                tally.leaks.items(), key=lambda kv: -kv[1][0]
            ):
                total_leaks += count
                bug = known_leak(text) or "NEW (not in tests/fuzz/known_leaks.py)"
                print(f"  LEAK x{count} [{bug}]: {text}\n      first input: {described}")
    print(f"\n# {total_leaks} contract break(s) in total")
    return 1 if total_leaks else 0


if __name__ == "__main__":
    sys.exit(main())
