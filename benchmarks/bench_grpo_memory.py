"""Peak memory (and time) of a GRPO update with the adapters-off reference against one without KL.

One GRPO update = the loss forward on a batch of B scenes x G sampled trajectories, backward and an
AdamW step on the LoRA adapters and the head copy. Variants, each measured in its own fresh process:

* ``no_kl``: ``GRPOLoss(kl_coef=0)``, no reference forward at all (the floor);
* ``adapters_off``: the reference log-prob computed inside the loss with the adapters disabled (same
  model in memory, one extra no-grad forward);
* ``adapters_off_precomputed``: the reference log-prob computed once before the update with
  ``loss.reference_log_prob`` and read from the batch (what the training loop does over K epochs);
* ``frozen_copy``: a deep copy of the model as ``reference_actor`` (what LoRA lets us avoid).

CPU: peak resident memory (Linux ``VmHWM``, reset through ``/proc/self/clear_refs`` just before the
update, glibc told to return large blocks at once with ``MALLOC_MMAP_THRESHOLD_``), both above the
pre-update resident set and in total for the process. CUDA: ``torch.cuda.max_memory_allocated``.

Usage:
    python benchmarks/bench_grpo_memory.py [--device cpu|cuda] [--scenes 4] [--group 8] [--dim 128]
        [--layers 4] [--repeats 3] [--markdown benchmarks/results/grpo.md]
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

from explorevla_rl import defaults

VARIANTS = ("no_kl", "adapters_off", "adapters_off_precomputed", "frozen_copy")
MIB = 2**20


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status (the CPU measurement needs Linux)")


def _reset_peak() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current VmRSS


def run_child(args: argparse.Namespace) -> dict:
    """Build everything, run one warm-up update, then measure ``args.repeats`` updates; return numbers."""
    import torch
    from tensordict import TensorDict

    from explorevla_rl import schema
    from explorevla_rl.losses import GRPOLoss
    from explorevla_rl.policies import apply_lora, make_trajectory_actor, trainable_parameters
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel

    torch.manual_seed(0)
    device = torch.device(args.device)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=defaults.IMAGE_HW_SMALL), dim=args.dim,
                      num_layers=args.layers, num_heads=max(args.dim // 32, 1))
    model = UnifiedModel(cfg).to(device)
    reference = None
    if args.variant == "frozen_copy":
        reference = make_trajectory_actor(copy.deepcopy(model).requires_grad_(False).eval())
    apply_lora(model, rank=defaults.LORA_RANK, alpha=defaults.LORA_ALPHA)
    model.eval()  # dropout 0 anyway; eval keeps the measurement free of train-mode extras
    actor = make_trajectory_actor(model)
    kl_coef = 0.0 if args.variant == "no_kl" else defaults.KL_COEF
    loss_module = GRPOLoss(actor, kl_coef=kl_coef, reference_actor=reference)
    optimizer = torch.optim.AdamW(trainable_parameters(model), lr=defaults.STAGE2_LR)

    n = args.scenes * args.group
    g = torch.Generator().manual_seed(1)
    obs = TensorDict({
        schema.IMAGE_KEY: torch.randint(0, 256, (n, cfg.num_frames, 3, *defaults.IMAGE_HW_SMALL),
                                        dtype=torch.uint8, generator=g),
        schema.STATE_KEY: torch.randn(n, schema.STATE_DIM, generator=g),
        schema.COMMAND_KEY: torch.randint(0, 4, (n,), generator=g),
    }, batch_size=[n]).to(device)
    with torch.no_grad():
        batch = actor(obs)  # the sampling pass (as in the collector; not measured)
    batch[schema.ADVANTAGE_KEY] = torch.randn(n, generator=g).to(device)

    def update() -> None:
        rows = batch.clone(False)
        if args.variant == "adapters_off_precomputed":
            rows.set(schema.REF_ACTION_LOG_PROB_KEY, loss_module.reference_log_prob(rows))
        out = loss_module(rows)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    update()  # warm-up: AdamW's moment buffers, lazy kernel initialisation
    sync()
    peaks_mib, above_mib, times_s = [], [], []
    for _ in range(args.repeats):
        optimizer.zero_grad(set_to_none=True)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
            before = torch.cuda.memory_allocated(device)
        else:
            _reset_peak()
            before = _rss_kib("VmRSS") * 1024
        t0 = time.perf_counter()
        update()
        sync()
        times_s.append(time.perf_counter() - t0)
        peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else _rss_kib("VmHWM") * 1024
        peaks_mib.append(peak / MIB)
        above_mib.append((peak - before) / MIB)
    params = sum(p.numel() * p.element_size() for p in model.parameters())
    if reference is not None:
        params += sum(p.numel() * p.element_size() for p in reference.parameters())
    return {"variant": args.variant, "peak_mib": statistics.median(peaks_mib),
            "step_peak_mib": statistics.median(above_mib), "step_s": min(times_s),
            "param_mib": params / MIB, "rows": n}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", type=int, default=4, help="scenes per batch B")
    parser.add_argument("--group", type=int, default=8, help="group size G")
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--markdown", type=Path, default=None, help="write the table to this file")
    parser.add_argument("--append", action="store_true", help="append to --markdown instead of replacing it")
    parser.add_argument("--variant", choices=VARIANTS, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.variant is not None:
        print(json.dumps(run_child(args)))
        return 0

    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536",
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    common = ["--device", args.device, "--scenes", str(args.scenes), "--group", str(args.group),
              "--dim", str(args.dim), "--layers", str(args.layers), "--repeats", str(args.repeats)]
    results = {}
    for variant in VARIANTS:
        proc = subprocess.run([sys.executable, __file__, *common, "--variant", variant], env=env,
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(f"variant {variant} failed with exit code {proc.returncode}")
        results[variant] = json.loads(proc.stdout.strip().splitlines()[-1])

    base = results["no_kl"]
    kind = "resident set (VmHWM)" if args.device == "cpu" else "CUDA allocated"
    lines = [f"| variant | peak {kind}, MiB | ratio to no_kl | step peak above pre-step, MiB | ratio | "
             f"parameters held, MiB | step time, s | ratio |",
             "|---|---|---|---|---|---|---|---|"]
    for variant, r in results.items():
        step_ratio = r["step_peak_mib"] / max(base["step_peak_mib"], 1e-9)
        lines.append(f"| {variant} | {r['peak_mib']:.1f} | {r['peak_mib'] / base['peak_mib']:.3f} | "
                     f"{r['step_peak_mib']:.1f} | {step_ratio:.2f} | "
                     f"{r['param_mib']:.1f} | {r['step_s']:.3f} | {r['step_s'] / base['step_s']:.2f} |")
    image_hw = "x".join(map(str, defaults.IMAGE_HW_SMALL))
    header = (f"GRPO update, UnifiedModel dim={args.dim} layers={args.layers}, images {image_hw}, "
              f"B={args.scenes} x G={args.group} = {base['rows']} rows, LoRA rank 32 + head, AdamW, "
              f"device {args.device}; memory: median of {args.repeats} updates after one warm-up, "
              f"time: the fastest of them")
    table = "\n".join(lines)
    print(header)
    print(table)
    if args.markdown is not None:
        command = "python benchmarks/bench_grpo_memory.py " + " ".join(argv or sys.argv[1:])
        machine = (f"{os.cpu_count()}-core {platform.machine()} CPU, no GPU" if args.device == "cpu"
                   else args.device)
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        title = f"UnifiedModel dim={args.dim}, {args.layers} layers, {base['rows']} rows, {args.device}"
        section = (f"## {title}\n\n"
                   f"- setup: {header}\n"
                   f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC\n"
                   f"- machine: {machine}\n- command: `{command.strip()}`\n\n{table}\n")
        if args.append and args.markdown.exists():
            args.markdown.write_text(args.markdown.read_text() + "\n" + section)
        else:
            args.markdown.write_text("# GRPO step memory\n\n" + section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
