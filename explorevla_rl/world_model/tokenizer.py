"""Image tokenizer: a small convolutional encoder/decoder around vector-quantize-pytorch's `LFQ`.

Two tokenizers of the same shape: one for RGB (uint8 -> [-1, 1]) and one for depth (metric depth,
clipped and log-normalized to [-1, 1], one channel), each with its own ``2^bits`` codebook. The frame is
rearranged into ``space_to_depth`` x ``space_to_depth`` pixel blocks (``PixelUnshuffle``), then each
further factor 2 of ``downsample`` is one stride-2 stage; the latent has ``log2 K`` channels, quantized
by LFQ to ``{-1, 1}^bits`` (index MSB-first), flattened row-major over the token grid. The decoder
mirrors it (nearest-neighbour upsampling, ``PixelShuffle`` at the end).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.world_model.tokenizer import ImageTokenizer
    >>> tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)).eval()
    >>> codes = tok.encode_rgb(torch.zeros(2, 3, 16, 32, dtype=torch.uint8))
    >>> codes.shape, codes.dtype, int(codes.max()) < 16
    (torch.Size([2, 8]), torch.int64, True)
    >>> tok.decode_rgb(codes).shape, tok.decode_depth(tok.encode_depth(torch.ones(2, 16, 32))).shape
    (torch.Size([2, 3, 16, 32]), torch.Size([2, 16, 32]))
"""

from __future__ import annotations

import torch
from torch import nn
from vector_quantize_pytorch import LFQ

from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.config import ALLOCATION_CHUNK_BYTES, TokenizerConfig

__all__ = ["ChannelNorm", "FrameTokenizer", "ImageTokenizer"]


def _groups(channels: int) -> int:
    return 8 if channels % 8 == 0 else 1


def _block(c_in: int, c_out: int) -> nn.Sequential:
    """The ``"conv"`` architecture's block: 3 x 3 convolution, GroupNorm, SiLU."""
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.GroupNorm(_groups(c_out), c_out), nn.SiLU())


class ChannelNorm(nn.Module):
    """Layer normalization over the channels of each pixel (no statistics across pixels).

    GroupNorm normalizes by statistics of the whole image, so the code of a patch would depend on
    everything else in the frame (pixel-identical patches of sky get different codes in different frames;
    measured in benchmarks/results/world_model.md). Normalizing each pixel on its own keeps a patch's code
    a function of its neighbourhood only.

    Shapes:
        x [N, C, H, W] -> [N, C, H, W]

    Example:
        >>> import torch
        >>> y = ChannelNorm(4)(torch.randn(2, 4, 3, 5) * 7 + 3)
        >>> bool(y.mean(1).abs().max() < 1e-5), bool(((y.var(1, unbiased=False) - 1).abs() < 1e-3).all())
        (True, True)
    """

    def __init__(self, channels: int, *, eps: float = 1e-5) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(1, channels, 1, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1, 1))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # [N, C, H, W] -> [N, H, W, C]: layer_norm's fused kernel over the last dimension (a view for a
        # channels-last x, as encode and decode run; a reduction over dim 1 of NCHW memory is far slower)
        y = nn.functional.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), self.weight.view(-1),
                                     self.bias.view(-1), self.eps)
        return y.permute(0, 3, 1, 2)  # [N, C, H, W], channels-last in memory


class _Residual(nn.Module):
    """``x + conv(silu(norm(conv(silu(norm(x))))))`` with 3 x 3 convolutions and `ChannelNorm` (the
    ``"residual"`` block)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm1, self.conv1 = ChannelNorm(channels), nn.Conv2d(channels, channels, 3, padding=1)
        self.norm2, self.conv2 = ChannelNorm(channels), nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv1(nn.functional.silu(self.norm1(x)))
        return x + self.conv2(nn.functional.silu(self.norm2(h)))


def _coders(config: TokenizerConfig, in_channels: int) -> tuple[nn.Sequential, nn.Sequential]:
    """Encoder ``[N, C, H, W] -> [N, bits, h, w]`` and decoder back, for ``config.architecture``."""
    chans = [min(config.base_channels * 2**i, config.max_channels) for i in range(config.num_stages + 1)]
    bits, s2d = config.codebook_bits, config.space_to_depth
    if config.architecture == "conv":
        block: type[nn.Module] | None = None
        same = lambda c: _block(c, c)  # noqa: E731
    else:
        block = _Residual
        same = block
    enc: list[nn.Module] = [nn.PixelUnshuffle(s2d)] if s2d > 1 else []
    enc += [nn.Conv2d(in_channels * s2d * s2d, chans[0], 3, padding=1)]
    for i in range(config.num_stages):
        enc += [same(chans[i]), nn.Conv2d(chans[i], chans[i + 1], 4, stride=2, padding=1)]
    enc += [same(chans[-1])]
    if block is not None:
        enc += [ChannelNorm(chans[-1]), nn.SiLU()]
    enc += [nn.Conv2d(chans[-1], bits, 1)]
    dec: list[nn.Module] = [nn.Conv2d(bits, chans[-1], 3, padding=1), same(chans[-1])]
    for i in reversed(range(config.num_stages)):
        dec += [
            nn.Upsample(scale_factor=2, mode="nearest"),
            nn.Conv2d(chans[i + 1], chans[i], 3, padding=1),
            same(chans[i]),
        ]
    if block is not None:
        dec += [ChannelNorm(chans[0]), nn.SiLU()]
    dec += [nn.Conv2d(chans[0], in_channels * s2d * s2d, 3, padding=1)]
    dec += [nn.PixelShuffle(s2d)] if s2d > 1 else []
    return nn.Sequential(*enc), nn.Sequential(*dec)


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` [N, C, H, W] with the channels innermost in memory (same values): the coders' convolutions and
    `ChannelNorm` run about twice as fast on it on CPU (`benchmarks/bench_world_model.py`)."""
    return x.contiguous(memory_format=torch.channels_last)


class FrameTokenizer(nn.Module):
    """Encoder -> LFQ -> decoder for images with ``in_channels`` channels in [-1, 1].

    Shapes:
        encode: x [N, C, H, W] -> indices int64 [N, M] (M = H/ds * W/ds)
        decode: indices [N, M] -> x_hat [N, C, H, W]

    Example:
        >>> import torch
        >>> from explorevla_rl.world_model.config import TokenizerConfig
        >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
        >>> ft = FrameTokenizer(tiny, in_channels=1)
        >>> recon, indices, aux = ft(torch.zeros(1, 1, 16, 16))
        >>> recon.shape, indices.shape
        (torch.Size([1, 1, 16, 16]), torch.Size([1, 4]))
    """

    def __init__(self, config: TokenizerConfig, *, in_channels: int) -> None:
        super().__init__()
        self.config = config
        self.encoder, self.decoder = _coders(config, in_channels)
        self.quantizer = LFQ(
            dim=config.codebook_bits,
            codebook_size=config.codebook_size,
            entropy_loss_weight=config.entropy_loss_weight,
            commitment_loss_weight=config.commitment_loss_weight,
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstruction [N, C, H, W], indices [N, M] and the LFQ auxiliary loss (0 in eval mode).

        The training pass keeps the caller's memory layout (NCHW): a tokenizer trained from a seed then
        rounds as it always did, so the main job's stage 1 stays the one its results were measured on.
        `encode` and `decode` run channels-last; their codes equal this pass's (`bench_world_model.py`).
        """
        z = self.encoder(x)  # [N, bits, h, w]
        quantized, indices, aux = self.quantizer(z)
        return self.decoder(quantized).contiguous(), indices.flatten(1), aux

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Codes of frames, `frames_per_chunk` at a time (each frame's codes depend on it alone)."""
        parts = [self.quantizer(self.encoder(_channels_last(part)))[1].flatten(1)
                 for part in x.split(self.frames_per_chunk)]
        return torch.cat(parts)  # [N, h*w]

    def decode(self, indices: torch.Tensor) -> torch.Tensor:
        h, w = self.config.tokens_hw
        if indices.shape[-1] != h * w:
            raise ValueError(
                f"decode expects {h * w} indices per frame ({h} x {w} grid), got {indices.shape[-1]}"
            )
        codes = self.quantizer.indices_to_codes(indices.reshape(-1, h, w))  # [N, bits, h, w]
        parts = [self.decoder(_channels_last(part)) for part in codes.split(self.frames_per_chunk)]
        return torch.cat(parts).contiguous()  # [N, C, H, W]

    @property
    def frames_per_chunk(self) -> int:
        """Frames that `encode` and `decode` run at once: as many as keep the largest activation (the
        full-resolution stage, ``base_channels`` at ``image_hw / space_to_depth``) within
        `explorevla_rl.world_model.config.ALLOCATION_CHUNK_BYTES`."""
        c = self.config
        h, w = (side // c.space_to_depth for side in c.image_hw)
        return max(1, ALLOCATION_CHUNK_BYTES // (c.base_channels * h * w * 4))  # float32 [base, h, w]


class ImageTokenizer(nn.Module):
    """The RGB and depth tokenizers of the world model (frozen inside `UnifiedModel`).

    Shapes:
        encode_rgb: uint8 [N, 3, H, W] -> int64 [N, M];  decode_rgb: [N, M] -> float [N, 3, H, W] in [0, 1]
        encode_depth: float depth_m [N, H, W] -> int64 [N, M];  decode_depth: [N, M] -> depth_m [N, H, W]

    Example:
        >>> import torch
        >>> from explorevla_rl.world_model.config import TokenizerConfig
        >>> tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16))
        >>> tok.encode_depth(torch.full((1, 16, 16), 5.0)).shape
        torch.Size([1, 4])
    """

    def __init__(self, config: TokenizerConfig) -> None:
        super().__init__()
        self.config = config
        self.rgb = FrameTokenizer(config, in_channels=3)
        self.depth = FrameTokenizer(config, in_channels=1)

    # ---- normalization -------------------------------------------------------------------------
    def rgb_to_unit(self, image: torch.Tensor) -> torch.Tensor:
        self._check_hw(image, "rgb image")
        return image.float() / 127.5 - 1.0  # [N, 3, H, W] in [-1, 1]

    def depth_to_unit(self, depth_m: torch.Tensor) -> torch.Tensor:
        self._check_hw(depth_m, "depth map")
        c = self.config
        return WF.log_normalize_depth(depth_m, depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m)[:, None]

    def _check_hw(self, x: torch.Tensor, what: str) -> None:
        if tuple(x.shape[-2:]) != self.config.image_hw:
            raise ValueError(
                f"{what} has size {tuple(x.shape[-2:])}, the tokenizer was built for "
                f"{self.config.image_hw} (TokenizerConfig.image_hw)"
            )

    # ---- codes ---------------------------------------------------------------------------------
    def encode_rgb(self, image: torch.Tensor) -> torch.Tensor:
        return self.rgb.encode(self.rgb_to_unit(image))

    def decode_rgb(self, indices: torch.Tensor) -> torch.Tensor:
        return ((self.rgb.decode(indices) + 1.0) * 0.5).clamp(0.0, 1.0)

    def encode_depth(self, depth_m: torch.Tensor) -> torch.Tensor:
        return self.depth.encode(self.depth_to_unit(depth_m))

    def decode_depth(self, indices: torch.Tensor) -> torch.Tensor:
        c = self.config
        unit = self.depth.decode(indices)[:, 0]
        return WF.log_unnormalize_depth(unit, depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m)

    def loss(self, image: torch.Tensor, depth_m: torch.Tensor) -> dict[str, torch.Tensor]:
        """Training loss: ``l1_weight`` x L1 + ``mse_weight`` x squared error of both modalities (in [-1, 1]
        units; each pixel weighted by ``1 + edge_weight * edges`` when ``edge_weight`` > 0) plus the LFQ
        auxiliary losses. The logged ``l1_*`` and ``mse_*`` are the unweighted means.

        Shapes:
            image uint8 [N, 3, H, W], depth_m [N, H, W] -> dict of scalars (``loss`` is the total)
        """
        c = self.config
        x_rgb, x_depth = self.rgb_to_unit(image), self.depth_to_unit(depth_m)
        rec_rgb, _, aux_rgb = self.rgb(x_rgb)
        rec_depth, _, aux_depth = self.depth(x_depth)
        err_rgb, err_depth = rec_rgb - x_rgb, rec_depth - x_depth
        l1_rgb, l1_depth = err_rgb.abs().mean(), err_depth.abs().mean()
        mse_rgb, mse_depth = err_rgb.square().mean(), err_depth.square().mean()
        if c.edge_weight > 0:  # the loss weighs each pixel by 1 + w * edges of the true frame
            w_rgb = 1.0 + c.edge_weight * WF.edge_map(x_rgb)  # [N, 1, H, W]
            w_depth = 1.0 + c.edge_weight * WF.edge_map(x_depth)
            l1 = (w_rgb * err_rgb.abs()).mean() + (w_depth * err_depth.abs()).mean()
            mse = (w_rgb * err_rgb.square()).mean() + (w_depth * err_depth.square()).mean()
            rec = c.l1_weight * l1 + c.mse_weight * mse
        else:
            rec = c.l1_weight * (l1_rgb + l1_depth) + c.mse_weight * (mse_rgb + mse_depth)
        total = rec + aux_rgb + aux_depth
        return {
            "loss": total,
            "l1_rgb": l1_rgb.detach(),
            "l1_depth": l1_depth.detach(),
            "mse_rgb": mse_rgb.detach(),
            "mse_depth": mse_depth.detach(),
            "lfq_aux": (aux_rgb + aux_depth).detach(),
        }
