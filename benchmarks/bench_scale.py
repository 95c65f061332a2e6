"""Data-parallel GRPO throughput: scenes per second on 1 and 2 processes, the share in communication,
and a paper-scale estimate (4 x H200, G = 8, Show-o 1.3B) from the measured per-step costs.

1. Runs the real GRPO loop (synthetic scenes, PDMS + gated world-model bonus, the unified model at a
   CPU scale, LoRA) once in one process and once under ``torchrun --nproc_per_node=2`` (gloo), side by
   side in one invocation, and reports scenes per second (steps after the first), the step split into
   collection, update and the loop's explicit collectives (``perf/comm_s``: the row all-gather, the skip
   decisions, the loss-statistics reductions, checkpoint barriers), and, timed separately, the gradient
   all-reduce that DDP runs inside ``backward`` (an ``all_reduce`` of the trainable parameters' size,
   once per minibatch update).
2. Counts the FLOPs of one step of the CPU model (``torch.utils.flop_counter.FlopCounterMode`` over one
   collection and one update) and scales them to the paper's model by parameter count and sequence length
   (documented assumptions below), giving a range of scenes per second on 4 x H200 for a range of model
   FLOP utilisation.

Usage:
    python benchmarks/bench_scale.py [--steps 6] [--scenes-per-step 4] [--out benchmarks/results/scale.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: the paper's backbone: Show-o 1.3B (Phi-1.5 based), 24 layers, hidden 2048
PAPER_PARAMS = 1.3e9
PAPER_IMAGE_HW = (256, 448)
PAPER_PATCH = 16
PAPER_TEXT_LEN = 32  #: command text tokens (assumption; the CPU model uses 4)
PAPER_GPUS = 4
H200_BF16_DENSE_FLOPS = 989e12  #: NVIDIA H200 SXM, bf16 dense tensor-core peak
MFU_RANGE = (0.15, 0.40)  #: model FLOP utilisation assumed for this mixed small-batch workload
#: PDM scorer throughput on one CPU core at B x G = 512 (benchmarks/results/pdm.md, v1 wall)
PDM_PROPOSALS_PER_S_PER_CORE = 3588.0
HOST_CORES_FOR_SCORING = (8, 32)  #: CPU cores of the 4 x H200 host given to PDM scoring (assumption)


def _sequence_length(tokens_per_frame: int, *, frames: int, text_len: int, poses: int = 8) -> int:
    """[command text | ego | frames x M | trajectory slot | future RGB M | future depth M]."""
    return text_len + 1 + frames * tokens_per_frame + poses + 2 * tokens_per_frame


# --------------------------------------------------------------------------------------------------
# worker: one training run (one process or one torchrun rank)
def _config(tmp: Path, out: Path, args: argparse.Namespace):
    from explorevla_rl.training.config import small_cpu

    return small_cpu(scenes=str(tmp / "scenes"), stage1_checkpoint=str(tmp / "stage1"), out_dir=str(out),
                     steps=args.steps, batch_size=8 * args.scenes_per_step, minibatch_size=16, epochs=1,
                     checkpoint_every=0, logger="none", progress=False, device="cpu")


def _prepare(tmp: Path, args: argparse.Namespace) -> None:
    from explorevla_rl.scenes.synthetic.generate import generate_dataset
    from explorevla_rl.world_model.checkpoint import save_checkpoint
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel

    generate_dataset(tmp / "scenes", num_scenes=args.num_scenes, seed=0, test_fraction=0.25,
                     image_hw=(64, 112))
    torch.manual_seed(0)
    config = ModelConfig(tokenizer=TokenizerConfig(image_hw=(64, 112)), dim=args.dim, num_layers=args.layers,
                         num_heads=4)
    save_checkpoint(tmp / "stage1", UnifiedModel(config))


def _step_flops(config) -> dict[str, float]:
    """FLOPs of one collection (policy sampling + reward) and of one minibatch update, one process."""
    from torch.utils.flop_counter import FlopCounterMode
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from explorevla_rl import schema
    from explorevla_rl.training import builders

    model, normalizer = builders.build_model(config, torch.device("cpu"))
    actor = builders.build_actor(model)
    cpu = torch.device("cpu")
    env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), cpu)
    loss = builders.build_loss(config, actor)
    td = env.reset()
    random = set_exploration_type(ExplorationType.RANDOM)
    with FlopCounterMode(display=False) as sample, torch.no_grad(), random:
        td = actor(td)
    with FlopCounterMode(display=False) as reward, torch.no_grad():
        td = env.step(td)
    rows = td
    rows.set(schema.ADVANTAGE_KEY, torch.randn(rows.shape[0]))
    with FlopCounterMode(display=False) as reference, torch.no_grad():
        rows.set(schema.REF_ACTION_LOG_PROB_KEY, loss.reference_log_prob(rows))
    mb = rows[: config.minibatch_size]
    with FlopCounterMode(display=False) as update:
        out = loss(mb)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    updates = config.epochs * (config.batch_size // config.minibatch_size)
    return {"sample": sample.get_total_flops(), "reward": reward.get_total_flops(),
            "reference": reference.get_total_flops(), "update": update.get_total_flops() * updates,
            "params": sum(p.numel() for p in model.parameters()),
            "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
            "seq_len": _sequence_length(model.tokens_per_frame, frames=model.config.num_frames,
                                        text_len=model.config.text_len)}


def _grad_all_reduce_s(numel: int, repeats: int = 20) -> float:
    """Seconds of one all-reduce of ``numel`` float32 values (what DDP reduces per update)."""
    import torch.distributed as dist

    if not (dist.is_initialized() and dist.get_world_size() > 1):
        return 0.0
    flat = torch.zeros(numel)
    dist.barrier()
    t0 = time.perf_counter()
    for _ in range(repeats):
        dist.all_reduce(flat)
    return (time.perf_counter() - t0) / repeats


def worker(args: argparse.Namespace) -> None:
    from explorevla_rl.distributed import distributed_session
    from explorevla_rl.training.grpo import train_grpo

    torch.set_num_threads(1)
    tmp, out = Path(args.tmp), Path(args.worker)
    config = _config(tmp, out, args)
    clocks: list[tuple[float, float]] = []  # (CPU s, wall s) at the first and the last evaluation (rank 0)

    def clock(actor, config) -> dict:
        clocks.append((time.process_time(), time.perf_counter()))
        return {}

    with distributed_session() as dist_info:
        summary = train_grpo(config, eval_fn=clock)
        trainable = sum(p.numel() for p in _trainable_params(config))
        grad_reduce_s = _grad_all_reduce_s(trainable)
    if dist_info.is_main:
        (cpu0, wall0), (cpu1, wall1) = clocks[0], clocks[-1]
        payload = {"history": summary["history"], "world_size": dist_info.world_size,
                   "loop_cpu_s": cpu1 - cpu0, "loop_wall_s": wall1 - wall0,
                   "grad_all_reduce_s": grad_reduce_s,
                   "updates_per_step": config.epochs * (config.batch_size // config.minibatch_size)}
        if dist_info.world_size == 1:
            payload["flops"] = _step_flops(config)
        (out / "bench.json").write_text(json.dumps(payload))


def _trainable_params(config):
    from explorevla_rl.training import builders

    model, _ = builders.build_model(config, torch.device("cpu"))
    return [p for p in model.parameters() if p.requires_grad]


# --------------------------------------------------------------------------------------------------
# driver
def _launch(nproc: int, tmp: Path, args: argparse.Namespace, timeout_s: float) -> dict:
    out = tmp / f"run{nproc}"
    out.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    launcher = ([] if nproc == 1 else
                ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"])
    cmd = [sys.executable, *launcher, __file__, "--worker", str(out), "--tmp", str(tmp),
           "--steps", str(args.steps), "--scenes-per-step", str(args.scenes_per_step), "--dim", str(args.dim),
           "--layers", str(args.layers)]
    proc = subprocess.Popen(cmd, env=env, start_new_session=True)
    try:
        proc.wait(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed with exit code {proc.returncode}")
    return json.loads((out / "bench.json").read_text())


def _per_step(run: dict) -> dict[str, float]:
    steps = run["history"][1:]  # the first step includes warm-up
    keys = ("perf/collect_s", "perf/update_s", "perf/comm_s")
    mean = {k: sum(h[k] for h in steps) / len(steps) for k in keys}
    step_s = mean["perf/collect_s"] + mean["perf/update_s"]
    grad_s = run["grad_all_reduce_s"] * run["updates_per_step"]
    share = (mean["perf/comm_s"] + grad_s) / step_s
    cpu_step_s = run["loop_cpu_s"] / len(run["history"])  # rank 0's CPU time per step, all steps
    return {**mean, "step_s": step_s, "grad_comm_s": grad_s, "comm_share": share, "cpu_step_s": cpu_step_s}


def paper_estimate(flops: dict[str, float], scenes_per_step: int) -> dict[str, float]:
    """Scenes per second on 4 x H200 from the CPU model's counted FLOPs, scaled to Show-o 1.3B."""
    tokens = (PAPER_IMAGE_HW[0] // PAPER_PATCH) * (PAPER_IMAGE_HW[1] // PAPER_PATCH)
    paper_seq = _sequence_length(tokens, frames=2, text_len=PAPER_TEXT_LEN)
    scale = (PAPER_PARAMS / flops["params"]) * (paper_seq / flops["seq_len"])
    per_scene = {k: flops[k] * scale / scenes_per_step for k in ("sample", "reward", "reference", "update")}
    total = sum(per_scene.values())
    gpu_low, gpu_high = (PAPER_GPUS * mfu * H200_BF16_DENSE_FLOPS / total for mfu in MFU_RANGE)
    pdm_low, pdm_high = (cores * PDM_PROPOSALS_PER_S_PER_CORE / 8 for cores in HOST_CORES_FOR_SCORING)
    # the G rows of a group share their observation: one policy forward per scene would do
    shared = per_scene["reward"] + sum(per_scene[k] for k in ("sample", "reference", "update")) / 8
    shared_low, shared_high = (PAPER_GPUS * mfu * H200_BF16_DENSE_FLOPS / shared for mfu in MFU_RANGE)
    return {"scale": scale, "paper_seq": paper_seq, "tflop_per_scene": total / 1e12,
            "shared_scenes_per_s": (min(shared_low, pdm_low), min(shared_high, pdm_high)),
            **{f"tflop_{k}": v / 1e12 for k, v in per_scene.items()},
            "gpu_scenes_per_s": (gpu_low, gpu_high), "pdm_scenes_per_s": (pdm_low, pdm_high),
            "scenes_per_s": (min(gpu_low, pdm_low), min(gpu_high, pdm_high))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--scenes-per-step", type=int, default=4, help="B (G = 8): batch_size = 8 B rows")
    parser.add_argument("--num-scenes", type=int, default=32)
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--timeout-s", type=float, default=900.0)
    parser.add_argument("--out", type=Path, default=None, help="write the markdown results here")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--tmp", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker is not None:
        worker(args)
        return
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        _prepare(tmp, args)
        runs = {n: _launch(n, tmp, args, args.timeout_s) for n in (1, 2)}
    stats = {n: _per_step(run) for n, run in runs.items()}
    flops = runs[1]["flops"]
    estimate = paper_estimate(flops, args.scenes_per_step)
    lines = _report(args, stats, flops, estimate)
    print("\n".join(lines))
    if args.out is not None:
        args.out.write_text("\n".join(lines) + "\n")


def _report(args, stats, flops, estimate) -> list[str]:
    b = args.scenes_per_step
    rate = {n: b / s["step_s"] for n, s in stats.items()}
    command = ("python benchmarks/bench_scale.py " +
               f"--steps {args.steps} --scenes-per-step {b} --dim {args.dim} --layers {args.layers}")
    load = os.getloadavg()[0]
    lines = [
        "# Data-parallel GRPO scaling", "",
        f"- date: {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC",
        f"- machine: 2-core x86_64 CPU, no GPU ({platform.machine()}, torch threads = 1 per process), shared "
        f"with other jobs (load average {load:.1f} at the end)",
        f"- command: `{command}`",
        f"- run: GRPO on synthetic scenes (64 x 112 images), reward PDMS v1 + gated world-model bonus, "
        f"UnifiedModel dim={args.dim} layers={args.layers} ({flops['params'] / 1e6:.2f} M parameters, "
        f"{flops['trainable'] / 1e6:.3f} M trainable), B = {b} scenes x G = 8 per step (over all ranks), "
        f"minibatch 16 rows, 1 epoch; means over steps 2..{args.steps}", "",
        "| processes | scenes / s | ratio | step s | collect s | update s | loop collectives s | "
        "grad all-reduce s (timed apart) | communication share | rank-0 CPU s / step | scenes / CPU s | "
        "ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cpu_rate = {n: b / s["cpu_step_s"] for n, s in stats.items()}
    for n, s in stats.items():
        lines.append(f"| {n} | {rate[n]:.2f} | {rate[n] / rate[1]:.2f} | {s['step_s']:.3f} | "
                     f"{s['perf/collect_s']:.3f} | {s['perf/update_s']:.3f} | {s['perf/comm_s']:.4f} | "
                     f"{s['grad_comm_s']:.4f} | {100 * s['comm_share']:.1f}% | {s['cpu_step_s']:.3f} | "
                     f"{cpu_rate[n]:.2f} | {cpu_rate[n] / cpu_rate[1]:.2f} |")
    lines += ["", "Scenes / CPU s: the step's scenes over rank 0's CPU time per step (all steps, warm-up "
              "included), what an idle core per process would give; on this shared machine the wall-clock "
              "columns depend on the other jobs."]
    low, high = estimate["scenes_per_s"]
    glow, ghigh = estimate["gpu_scenes_per_s"]
    plow, phigh = estimate["pdm_scenes_per_s"]
    lines += [
        "", "## Paper-scale estimate (4 x H200, G = 8, Show-o 1.3B)", "",
        f"- counted FLOPs of one step of the CPU model (B = {b}): sampling {flops['sample'] / 1e9:.2f} "
        f"GFLOP, reward (world-model bonus) {flops['reward'] / 1e9:.2f}, reference "
        f"{flops['reference'] / 1e9:.2f}, updates {flops['update'] / 1e9:.2f}",
        f"- scaled by parameters x sequence length: 1.3e9 / {flops['params']:.3g} x "
        f"{estimate['paper_seq']} / {flops['seq_len']} tokens = x{estimate['scale']:.3g} (per-token FLOPs ~ "
        "2 x parameters; attention's quadratic term, the tokenizer's convolutions and the LoRA overhead "
        "ignored)",
        f"- per scene at paper scale: {estimate['tflop_per_scene']:.1f} TFLOP (sampling "
        f"{estimate['tflop_sample']:.1f}, bonus {estimate['tflop_reward']:.1f}, reference "
        f"{estimate['tflop_reference']:.1f}, update {estimate['tflop_update']:.1f})",
        f"- GPUs: 4 x {H200_BF16_DENSE_FLOPS / 1e12:.0f} TFLOP/s bf16 dense at MFU {MFU_RANGE[0]:.2f}-"
        f"{MFU_RANGE[1]:.2f}: {glow:.1f}-{ghigh:.1f} scenes/s",
        f"- PDM scoring on the host CPU: {PDM_PROPOSALS_PER_S_PER_CORE:.0f} proposals/s per core "
        f"(benchmarks/results/pdm.md, v1 at B x G = 512) x {HOST_CORES_FOR_SCORING[0]}-"
        f"{HOST_CORES_FOR_SCORING[1]} cores / G = 8: {plow:.0f}-{phigh:.0f} scenes/s (off the learner with "
        "collector workers)",
        "- communication: DDP all-reduces only the LoRA adapters and the head (rank 32 on 24 layers x "
        "hidden 2048: ~30 M values, ~0.1 GB fp32 per update, well under a millisecond on NVLink) and the "
        "loop gathers the batch's rows once per step (images 2 x 3 x 256 x 448 uint8 = 0.7 MB per row); "
        "both are small against the compute above, so the estimate assumes no communication loss",
        f"- **estimate: {low:.1f}-{high:.1f} scenes/s ({8 * low:.0f}-{8 * high:.0f} trajectories/s)**, "
        "GPU-bound; a range because MFU and the host's scoring cores are assumptions, not measurements",
        f"- the G = 8 rows of a group share one observation, yet the actor and the loss run the policy once "
        f"per row; one policy forward per scene (sampling, reference and update) would give "
        f"{estimate['shared_scenes_per_s'][0]:.1f}-{estimate['shared_scenes_per_s'][1]:.1f} scenes/s",
    ]
    return lines


if __name__ == "__main__":
    main()
