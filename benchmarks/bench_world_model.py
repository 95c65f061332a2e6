"""World-model speed: the exploration bonus with a shared prefix vs. independent forwards; a stage-1 step.

Run: ``OMP_NUM_THREADS=2 PYTHONPATH=. python benchmarks/bench_world_model.py [--threads 2] [--repeats 3]``

1. token entropy for B = 8 scenes x G = 8 candidates:
   (a) `token_entropy` (prefix [text | ego | frames] computed once per scene, G suffixes over it);
   (b) 64 independent full-sequence forwards (one per candidate, batch 1);
   (c) one batched full-sequence forward of all 64 rows (no sharing);
   the ratios b/a and c/a are printed (all three give the same numbers; checked here).
2. one stage-1 training step (batch 16, SFT: image + trajectory loss), with the top operators by self
   CPU time (what dominates);
3. what the warped current frame costs the bonus (``ModelConfig.future_warp_camera``): `token_entropy`
   of the main job's tiny transformer with the fine tokenizer, without and with the warp, and the warp
   and its tokenization alone (`UnifiedModel.warp_codes`), for the same B x G candidates.
4. the tokenizer's encoder on 128 frames (what the bonus of a warping model encodes a step: B x G warped
   frames), for the default and the fine preset: the library's path (channels-last memory, `ChannelNorm`
   through ``layer_norm``, frames in chunks of `FrameTokenizer.frames_per_chunk`) against the same
   weights run in NCHW memory with the norm written as a mean and a variance over dim 1 (the
   implementation before 2026-12-24); the share of codes that agree.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from explorevla_rl.training.stage1 import stage1_loss
from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.data import TokenizedScenes
from explorevla_rl.world_model.entropy import token_entropy
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.tokenizer import ChannelNorm, ImageTokenizer
from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    cfg = ModelConfig()
    model = UnifiedModel(cfg).to(device).eval()
    B, G, M, K = 8, 8, cfg.tokenizer.tokens_per_frame, cfg.tokenizer.codebook_size
    h, w = cfg.tokenizer.image_hw
    image = torch.randint(0, 256, (B, cfg.num_frames, 3, h, w), dtype=torch.uint8, device=device)
    state = torch.randn(B, cfg.state_dim, device=device)
    command = torch.randint(0, 4, (B,), device=device)
    traj = torch.randn(B, G, cfg.num_poses, 3, device=device)
    print(
        f"model: d={cfg.dim}, layers={cfg.num_layers}, sequence {model.layout.length} "
        f"(prefix {model.prefix_layout.length}, suffix {model.layout.length - model.prefix_layout.length}), "
        f"M={M}, K={K}, threads={args.threads}, device={device}"
    )

    with torch.no_grad():
        rows_state, rows_cmd = state.repeat_interleave(G, 0), command.repeat_interleave(G, 0)
        rows_traj = traj.flatten(0, 1)

        def shared():
            return token_entropy(model, image, state, command, traj)

        def full_entropy(rgb, depth):
            return torch.cat([WF.categorical_entropy(rgb), WF.categorical_entropy(depth)], -1).mean(-1)

        def independent():
            out = []
            for r in range(B * G):
                frames = model.frame_codes(image[r // G : r // G + 1])
                rgb, depth = model.full_sequence_logits(
                    frames, rows_state[r : r + 1], rows_cmd[r : r + 1], rows_traj[r : r + 1]
                )
                out.append(full_entropy(rgb, depth))
            return torch.cat(out).view(B, G)

        def batched_full():
            rgb, depth = model.full_sequence_logits(
                model.frame_codes(image).repeat_interleave(G, 0), rows_state, rows_cmd, rows_traj
            )
            return full_entropy(rgb, depth).view(B, G)

        a, b, c = shared(), independent(), batched_full()
        if not (torch.allclose(a, b, atol=1e-4) and torch.allclose(a, c, atol=1e-4)):
            raise RuntimeError("the three entropy paths disagree")
        t_shared = _time(shared, args.repeats)
        t_indep = _time(independent, args.repeats)
        t_batched = _time(batched_full, args.repeats)
        t_tok = _time(lambda: model.frame_codes(image), args.repeats)
    print(
        f"bonus B={B} x G={G}: shared prefix {t_shared * 1e3:.1f} ms | 64 independent forwards "
        f"{t_indep * 1e3:.1f} ms (x{t_indep / t_shared:.2f}) | one batched full forward "
        f"{t_batched * 1e3:.1f} ms (x{t_batched / t_shared:.2f}) "
        f"| tokenizing the 16 frames {t_tok * 1e3:.1f} ms"
    )

    model.train()
    R = 16
    batch = TokenizedScenes(
        frame_codes=torch.randint(0, K, (R, cfg.num_frames, M), device=device),
        future_rgb=torch.randint(0, K, (R, M), device=device),
        future_depth=torch.randint(0, K, (R, M), device=device),
        state=torch.randn(R, cfg.state_dim, device=device),
        command=torch.randint(0, 4, (R,), device=device),
        expert=torch.randn(R, cfg.num_poses, 3, device=device),
        current_image=torch.randint(0, 256, (R, 3, h, w), dtype=torch.uint8, device=device),
    )
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step():
        out = stage1_loss(model, batch, train_trajectory=True, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    t_step = _time(step, args.repeats)
    print(f"stage-1 step (batch {R}, SFT): {t_step * 1e3:.1f} ms")
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        step()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=8))
    _warp_cost(args, device, B, G)
    _encoder_layout(args, device)


def _warp_cost(args: argparse.Namespace, device: torch.device, B: int, G: int) -> None:
    """Section 3: the bonus of the fine-tokenizer tiny model without and with the warp."""
    fine = TokenizerConfig.fine()
    plain = UnifiedModel(ModelConfig(tokenizer=fine, dim=64, num_layers=2, num_heads=4)).to(device).eval()
    warping = UnifiedModel(ModelConfig(tokenizer=fine, dim=64, num_layers=2, num_heads=4,
                                       future_warp_camera=SYNTHETIC_CAMERA)).to(device).eval()
    h, w = fine.image_hw
    image = torch.randint(0, 256, (B, plain.config.num_frames, 3, h, w), dtype=torch.uint8, device=device)
    state = torch.randn(B, plain.config.state_dim, device=device)
    command = torch.randint(0, 4, (B,), device=device)
    spread = torch.tensor([8.0, 1.0, 0.1], device=device)  # x m, y m, heading rad
    traj = torch.randn(B, G, plain.config.num_poses, 3, device=device) * spread
    with torch.no_grad():
        t_plain = _time(lambda: token_entropy(plain, image, state, command, traj), args.repeats)
        t_warp = _time(lambda: token_entropy(warping, image, state, command, traj), args.repeats)
        t_codes = _time(lambda: warping.warp_codes(image[:, -1], traj), args.repeats)
    print(
        f"bonus B={B} x G={G}, fine tokenizer (M={fine.tokens_per_frame}, K={fine.codebook_size}), d=64, "
        f"2 layers: without the warp {t_plain * 1e3:.1f} ms | with it {t_warp * 1e3:.1f} ms "
        f"(x{t_warp / t_plain:.2f}) | the warp and its tokenization alone {t_codes * 1e3:.1f} ms "
        f"({t_codes / (B * G) * 1e3:.2f} ms a candidate)"
    )


def _nchw_forward(module: torch.nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``module`` (an encoder, its blocks) run in NCHW memory, `ChannelNorm` as a mean and a variance over
    dim 1: the reference path of section 4."""
    x = x.contiguous()
    if isinstance(module, ChannelNorm):
        mean, var = x.mean(1, keepdim=True), x.var(1, keepdim=True, unbiased=False)
        return (x - mean) * torch.rsqrt(var + module.eps) * module.weight + module.bias
    if isinstance(module, torch.nn.Sequential):
        for child in module:
            x = _nchw_forward(child, x)
        return x
    if hasattr(module, "norm1"):  # the residual block: x + conv2(silu(norm2(conv1(silu(norm1(x))))))
        silu = torch.nn.functional.silu
        h = module.conv1(silu(_nchw_forward(module.norm1, x)).contiguous())
        return x + module.conv2(silu(_nchw_forward(module.norm2, h)).contiguous()).contiguous()
    return module(x).contiguous()


def _encoder_layout(args: argparse.Namespace, device: torch.device) -> None:
    """Section 4: the encoder's memory layout and norm, side by side on the same weights."""
    for preset in ("default", "fine"):
        _encoder_row(ImageTokenizer(TokenizerConfig.preset(preset)).to(device).eval(), preset, args, device)


@torch.no_grad()
def _encoder_row(tokenizer: ImageTokenizer, preset: str, args: argparse.Namespace,
                 device: torch.device) -> None:
    h, w = tokenizer.config.image_hw
    frames = torch.randint(0, 256, (128, 3, h, w), dtype=torch.uint8, device=device)

    def reference() -> torch.Tensor:
        z = _nchw_forward(tokenizer.rgb.encoder, tokenizer.rgb_to_unit(frames))  # [N, bits, h, w]
        return tokenizer.rgb.quantizer(z)[1].flatten(1)  # [N, M]

    agree = float((reference() == tokenizer.encode_rgb(frames)).double().mean())
    t_ref = _time(reference, args.repeats)
    t_lib = _time(lambda: tokenizer.encode_rgb(frames), args.repeats)
    print(
        f"encoder, {preset} tokenizer ({tokenizer.config.architecture}), 128 frames of {h} x {w}: "
        f"NCHW, mean/var norm {t_ref * 1e3:.1f} ms | channels-last, layer_norm {t_lib * 1e3:.1f} ms "
        f"(x{t_ref / t_lib:.2f} faster) | codes that agree {100 * agree:.3f} %"
    )


if __name__ == "__main__":
    main()
