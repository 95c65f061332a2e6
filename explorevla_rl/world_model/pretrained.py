"""Tokenizer weights shipped with the package, for the synthetic world's 64 x 112 frames.

Training the fine tokenizer (`TokenizerConfig.fine`: 8 x 8 patches, 8 x 14 tokens, K = 1024) to where it
keeps the lane markings and the agents takes about 4,000 steps, 20 minutes or more on one CPU core,
longer than a whole stage 1. The package therefore ships those weights (`PRETRAINED_TOKENIZERS`), and
stage 1 starts from them when its model uses that tokenizer and no other is given
(``Stage1Config.pretrained_tokenizer``; ``train-stage1 --train-tokenizer`` or the main job's
``--train-tokenizer`` train one instead). `REPRODUCE` is the training that made them, as commands (the
weights were trained through the Python API with the same data, settings and seed; the two paths gave
bit-identical weights over 30 steps on the same CPU; float rounding differs across CPUs). The measured
quality is in ``benchmarks/results/world_model.md``.

Example:
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.world_model.pretrained import pretrained_tokenizer_dir
    >>> pretrained_tokenizer_dir(TokenizerConfig.fine()).name
    'fine_tokenizer'
    >>> pretrained_tokenizer_dir(TokenizerConfig()) is None  # the default tokenizer trains in seconds
    True
"""

from __future__ import annotations

from pathlib import Path

from explorevla_rl.world_model.config import TokenizerConfig

__all__ = ["PRETRAINED_TOKENIZERS", "REPRODUCE", "pretrained_tokenizer_dir"]

_WEIGHTS = Path(__file__).resolve().parent / "weights"

#: tokenizer preset -> the shipped checkpoint directory (a `save_tokenizer` output)
PRETRAINED_TOKENIZERS: dict[str, Path] = {"fine": _WEIGHTS / "fine_tokenizer"}

#: the commands that made each shipped checkpoint (a dataset of other seeds than the main job's)
REPRODUCE: dict[str, str] = {
    "fine": (
        "explorevla-rl scenes generate --out runs/tokds --num-scenes 1000 --seed 101 --test-fraction 0.1 && "
        "explorevla-rl train-tokenizer --scenes runs/tokds --out runs/fine_tokenizer --tokenizer-preset fine "
        "--steps 4000 --batch-size 8 --counterfactuals 1 --seed 0"
    ),
}


def pretrained_tokenizer_dir(config: TokenizerConfig) -> Path | None:
    """The shipped checkpoint whose tokenizer config equals ``config``, or None when none ships."""
    for name, path in PRETRAINED_TOKENIZERS.items():
        if TokenizerConfig.preset(name) == config:
            return path
    return None
