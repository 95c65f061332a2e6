"""Soak test: a GRPO run through the CLI, SIGKILLed at 10 random points and resumed each time.

It must end with exactly the trainable parameters of an uninterrupted run, and after every kill the
checkpoint is a complete one (loadable, its step never going back). A torn temporary file is planted
beside the checkpoint after every kill: resuming must never read it.

The log (each kill's delay, the checkpoint step before and after it, the final max |diff|) is printed
and, when ``EXPLOREVLA_SOAK_LOG`` names a file, written there (benchmarks/results/soak.md comes from it).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from explorevla_rl.training.checkpoint import read_training_state
from tests.distributed.launch import REPO, child_env, run_to_end

from .test_workers import make_run

KILLS = 10
STEPS = 30


def grpo_command(scenes: Path, stage1: Path, out_dir: Path, *extra: str) -> list[str]:
    """The tiniest real run on the command line: 2 scenes x G=4, PDMS + gated bonus, a checkpoint per step."""
    flags = (f"--preset small_cpu --group-size 4 --batch-size 8 --minibatch-size 8 --steps {STEPS} "
             "--epochs 2 --lora-rank 2 --lora-alpha 4 --checkpoint-every 1 --logger none --no-progress "
             "--eval-max-scenes 2 --device cpu --safety-delta 0.0 --learning-rate 1e-3").split()
    return [sys.executable, "-m", "explorevla_rl.cli", "grpo", "--scenes", str(scenes), "--stage1-checkpoint",
            str(stage1), "--out-dir", str(out_dir), *flags, *extra]


def checkpoint_step(path: Path) -> int:
    """The step of the checkpoint at ``path`` (0 when there is none); it must load completely."""
    if not path.exists():
        return 0
    return int(read_training_state(path)["position"]["step"])


def wait_for_step(proc: subprocess.Popen, path: Path, past: int, timeout_s: float) -> bool:
    """Poll until the checkpoint at ``path`` is past step ``past``; False when the run ends first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if path.exists():
            try:
                if checkpoint_step(path) > past:
                    return True
            except ValueError:  # replaced while being read: read it again
                pass
        time.sleep(0.05)
    raise AssertionError(f"no checkpoint past step {past} within {timeout_s} s")


@pytest.mark.slow
def test_ten_sigkills_and_resumes_end_with_the_uninterrupted_parameters(tmp_path):
    scenes, stage1 = make_run(tmp_path)
    start = time.monotonic()
    run_to_end(grpo_command(scenes, stage1, tmp_path / "straight"), timeout_s=600)
    straight_s = time.monotonic() - start
    reference = read_training_state(tmp_path / "straight" / "checkpoints" / "last.pt")
    step_s = max(sum(h["perf/collect_s"] + h["perf/update_s"] for h in reference["position"]["history"])
                 / STEPS, 0.05)

    out = tmp_path / "killed"
    ckpt, torn = out / "checkpoints" / "last.pt", out / "checkpoints" / "last.pt.tmp"
    planted = b"PK\x03\x04 half-written"  # what a kill inside torch.save leaves behind
    command = grpo_command(scenes, stage1, out, "--resume")
    rng = random.Random(0)
    rows, before = [], 0
    for kill in range(1, KILLS + 1):
        # the run starts (or resumes), writes its next checkpoint, then dies a random time later:
        # anywhere in the following 1.5 steps, checkpoint writes included
        start = time.monotonic()
        proc = subprocess.Popen(command, env=child_env(), cwd=REPO, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            stepping = wait_for_step(proc, ckpt, before, timeout_s=300)
            delay_s = rng.uniform(0.0, 1.5 * step_s)
            time.sleep(delay_s)
            finished = proc.poll() is not None
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        killed_at_s = time.monotonic() - start
        after = checkpoint_step(ckpt)  # loads: the previous complete checkpoint or the new complete one
        assert after > before or not stepping, f"kill {kill}: the checkpoint went from {before} to {after}"
        torn_left = torn.exists() and torn.read_bytes() != planted
        torn.parent.mkdir(parents=True, exist_ok=True)
        torn.write_bytes(planted)  # a resumed run must never read it
        rows.append((kill, killed_at_s, before, after, torn_left, finished))
        before = after
        if finished:
            break
    run_to_end(command, timeout_s=600)
    resumed = read_training_state(ckpt)
    assert resumed["position"]["step"] == STEPS
    assert [h["step"] for h in resumed["position"]["history"]] == list(range(1, STEPS + 1))
    a, b = reference["trainable"], resumed["trainable"]
    assert a.keys() == b.keys() and a
    max_diff = max(float((a[k] - b[k]).abs().max()) for k in a)
    log = soak_log(rows, straight_s=straight_s, step_s=step_s, max_diff=max_diff)
    print(log)
    if os.environ.get("EXPLOREVLA_SOAK_LOG"):
        Path(os.environ["EXPLOREVLA_SOAK_LOG"]).write_text(log)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert len(rows) == KILLS and not any(row[5] for row in rows)  # every kill hit a running run


def soak_log(rows: list[tuple], *, straight_s: float, step_s: float, max_diff: float) -> str:
    lines = [f"uninterrupted run: {straight_s:.1f} s for {STEPS} steps (start-up included; "
             f"{step_s:.2f} s per step)", "",
             "| kill | killed after (s, start-up included) | resumed from step | checkpoint step after the "
             "kill | torn .tmp left by the kill | run had finished |", "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {d:.1f} | {b} | {a} | {'yes' if s else 'no'} | {'yes' if f else 'no'} |"
              for k, d, b, a, s, f in rows]
    lines += ["", f"final resume to step {STEPS}; max |diff| of the trainable parameters against the "
              f"uninterrupted run: {max_diff:.3g}"]
    return "\n".join(lines) + "\n"
