"""What more tokens per frame cost: the main job's tiny world model with the default and the fine tokenizer.

The default grid (`TokenizerConfig()`): 16 x 16 patches, 4 x 7 tokens per 64 x 112 frame, K = 256
(sequence 125); the fine one (`TokenizerConfig.fine()`): 8 x 8 patches, 8 x 14 tokens, K = 1024
(sequence 461). For each (and the fine grid with 2 attention heads instead of 4) the script times,
interleaved so that the machine's load hits every variant alike:

1. one stage-1 SFT step (batch 16: image + trajectory loss, backward, AdamW);
2. one GRPO bonus call (`token_entropy`, 4 scenes x G = 8 candidates, tokenizer included);
3. encoding one frame with the tokenizer (RGB, batch 64);

and prints the medians and their ratios to the default grid.

Run: ``OMP_NUM_THREADS=1 PYTHONPATH=. python benchmarks/bench_token_grid.py [--repeats 7] [--threads 1]``
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from explorevla_rl.training.stage1 import stage1_loss
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.data import TokenizedScenes
from explorevla_rl.world_model.entropy import token_entropy
from explorevla_rl.world_model.model import UnifiedModel

DEFAULT = TokenizerConfig()
FINE = TokenizerConfig.fine()
VARIANTS = {  # name -> (tokenizer, attention heads); the main job's "tiny" model: d = 64, 2 layers
    "default grid (4 x 7, K 256)": (DEFAULT, 4),
    "fine grid (8 x 14, K 1024)": (FINE, 4),
    "fine grid, 2 heads": (FINE, 2),
}


def _workloads(tok: TokenizerConfig, heads: int):
    torch.manual_seed(0)
    model = UnifiedModel(ModelConfig(tokenizer=tok, dim=64, num_layers=2, num_heads=heads))
    K, M, (h, w) = tok.codebook_size, tok.tokens_per_frame, tok.image_hw
    g = torch.Generator().manual_seed(0)
    R = 16
    batch = TokenizedScenes(
        frame_codes=torch.randint(0, K, (R, 2, M), generator=g),
        future_rgb=torch.randint(0, K, (R, M), generator=g),
        future_depth=torch.randint(0, K, (R, M), generator=g),
        state=torch.randn(R, 8, generator=g),
        command=torch.randint(0, 4, (R,), generator=g),
        expert=torch.randn(R, 8, 3, generator=g),
        current_image=torch.randint(0, 256, (R, 3, h, w), generator=g, dtype=torch.uint8),
    )
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    image = torch.randint(0, 256, (4, 2, 3, h, w), generator=g, dtype=torch.uint8)
    state, command = torch.randn(4, 8, generator=g), torch.randint(0, 4, (4,), generator=g)
    traj = torch.randn(4, 8, 8, 3, generator=g)
    frames = torch.randint(0, 256, (64, 3, h, w), generator=g, dtype=torch.uint8)

    def step() -> None:
        model.train()
        out = stage1_loss(model, batch, train_trajectory=True, generator=torch.Generator().manual_seed(1))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    def bonus() -> None:
        token_entropy(model, image, state, command, traj)

    @torch.no_grad()
    def encode() -> None:
        model.tokenizer.encode_rgb(frames)

    return {"stage-1 SFT step": step, "bonus call (4 x 8)": bonus, "encode 64 frames": encode}, model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loads = {}
    for name, (tok, heads) in VARIANTS.items():
        loads[name], model = _workloads(tok, heads)
        print(f"{name}: sequence {model.layout.length}, {heads} heads")
    times: dict[tuple[str, str], list[float]] = {}
    for repeat in range(args.repeats + 1):  # the first round warms up
        for name, work in loads.items():
            for what, fn in work.items():
                t = time.perf_counter()
                fn()
                if repeat:
                    times.setdefault((name, what), []).append(time.perf_counter() - t)
    base = next(iter(VARIANTS))
    print(f"\nmedians of {args.repeats} interleaved repeats, {args.threads} thread(s)")
    print("| workload | " + " | ".join(VARIANTS) + " |")
    print("|---|" + "---|" * len(VARIANTS))
    for what in next(iter(loads.values())):
        cells = []
        for name in VARIANTS:
            t = statistics.median(times[(name, what)])
            ratio = t / statistics.median(times[(base, what)])
            cells.append(f"{t * 1e3:.0f} ms" + ("" if name == base else f" (x{ratio:.2f})"))
        print(f"| {what} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
