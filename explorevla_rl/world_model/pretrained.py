"""Tokenizer weights shipped with the package: the synthetic world's 64 x 112 RGB and depth tokenizer.

A tokenizer that keeps lane markings and distant agents needs thousands of training steps, more than
the main job's CPU budget; stage 1 therefore loads these weights when the model's `TokenizerConfig`
equals theirs (``Stage1Config.retrain_tokenizer`` trains one instead). They were trained on scenes
that no default dataset contains (dataset seed 101) by the command in ``weights/README.md``, which
reproduces them.

Example:
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.world_model.pretrained import shipped_tokenizer_dir
    >>> shipped_tokenizer_dir(TokenizerConfig(image_hw=(16, 32), downsample=8)) is None  # no such weights
    True
"""

from __future__ import annotations

import json
from pathlib import Path

from explorevla_rl.world_model.config import TokenizerConfig

__all__ = ["SYNTHETIC_TOKENIZER_DIR", "shipped_tokenizer_dir"]

#: the shipped tokenizer checkpoint (``config.json`` + ``model.safetensors``, `save_tokenizer`'s layout)
SYNTHETIC_TOKENIZER_DIR = Path(__file__).resolve().parent / "weights" / "synthetic_tokenizer"


def shipped_tokenizer_dir(config: TokenizerConfig) -> Path | None:
    """The shipped tokenizer checkpoint built for exactly ``config``, or None if there is none."""
    path = SYNTHETIC_TOKENIZER_DIR / "config.json"
    if not path.is_file() or not (SYNTHETIC_TOKENIZER_DIR / "model.safetensors").is_file():
        return None
    shipped = TokenizerConfig.from_dict(json.loads(path.read_text())["tokenizer"])
    return SYNTHETIC_TOKENIZER_DIR if shipped == config else None
