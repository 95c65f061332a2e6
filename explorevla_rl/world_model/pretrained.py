"""Weights shipped with the package, for the synthetic world's 64 x 112 frames: a tokenizer and an agent
perception.

Training the fine tokenizer (`TokenizerConfig.fine`: 8 x 8 patches, 8 x 14 tokens, K = 1024) to where it
keeps the lane markings and the agents takes about 4,000 steps, 20 minutes or more on one CPU core,
longer than a whole stage 1. The package therefore ships those weights (`PRETRAINED_TOKENIZERS`), and
stage 1 starts from them when its model uses that tokenizer and no other is given
(``Stage1Config.pretrained_tokenizer``; ``train-stage1 --train-tokenizer`` or the main job's
``--train-tokenizer`` train one instead). `REPRODUCE` is the training that made them, as commands (the
weights were trained through the Python API with the same data, settings and seed; the two paths gave
bit-identical weights over 30 steps on the same CPU; float rounding differs across CPUs). The measured
quality is in ``benchmarks/results/world_model.md``.

The agent perception (`AgentPerception` on four frames, `PRETRAINED_PERCEPTION`) reads the closing
speed of the agent ahead only after thousands of labelled scenes (``benchmarks/results/training.md``,
round 7): generating and learning them costs about as much as the rest of the main job, which therefore
starts from these weights when its scenes have their frames (``pretrained_perception_dir``; the main
job's ``--train-perception`` trains one instead). `REPRODUCE` gives its commands too.

Example:
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.world_model.pretrained import pretrained_tokenizer_dir
    >>> pretrained_tokenizer_dir(TokenizerConfig.fine()).name
    'fine_tokenizer'
    >>> pretrained_tokenizer_dir(TokenizerConfig()) is None  # the default tokenizer trains in seconds
    True
    >>> pretrained_perception_dir((64, 112), frames=4).name, pretrained_perception_dir((64, 112), frames=2)
    ('agent_perception', None)
"""

from __future__ import annotations

import json
from pathlib import Path

from explorevla_rl.world_model.config import TokenizerConfig

__all__ = ["PRETRAINED_PERCEPTION", "PRETRAINED_TOKENIZERS", "REPRODUCE", "pretrained_perception_dir",
           "pretrained_tokenizer_dir"]

_WEIGHTS = Path(__file__).resolve().parent / "weights"

#: tokenizer preset -> the shipped checkpoint directory (a `save_tokenizer` output)
PRETRAINED_TOKENIZERS: dict[str, Path] = {"fine": _WEIGHTS / "fine_tokenizer"}

#: the shipped agent perception (a `save_agent_perception` output: four frames of 64 x 112, differences)
PRETRAINED_PERCEPTION: Path = _WEIGHTS / "agent_perception"

#: the commands that made each shipped checkpoint (the tokenizer: a dataset of another seed than the main
#: job's; the perception: the main job's training split with four frames, and 4,000 scenes of seed 101)
REPRODUCE: dict[str, str] = {
    "fine": (
        "explorevla-rl scenes generate --out runs/tokds --num-scenes 1000 --seed 101 --test-fraction 0.1 && "
        "explorevla-rl train-tokenizer --scenes runs/tokds --out runs/fine_tokenizer --tokenizer-preset fine "
        "--steps 4000 --batch-size 8 --counterfactuals 1 --seed 0"
    ),
    "agent_perception": (
        "explorevla-rl scenes generate --out runs/scenes4 --num-scenes 200 --extra-train-scenes 640 "
        "--extra-test-scenes 360 --seed 0 --past-frames 3 && "
        "explorevla-rl scenes generate --out runs/percep4k --num-scenes 4000 --seed 101 --test-fraction 0 "
        "--past-frames 3 && "
        "explorevla-rl train-perception --scenes runs/scenes4 --extra-scenes runs/percep4k "
        "--out runs/agent_perception --inputs differences --epochs 15 --lr 1e-3 --eval-split test"
    ),
}


def pretrained_tokenizer_dir(config: TokenizerConfig) -> Path | None:
    """The shipped checkpoint whose tokenizer config equals ``config``, or None when none ships."""
    for name, path in PRETRAINED_TOKENIZERS.items():
        if TokenizerConfig.preset(name) == config:
            return path
    return None


def pretrained_perception_dir(image_hw: tuple[int, int], *, frames: int) -> Path | None:
    """The shipped agent perception if it reads ``frames`` frames of ``image_hw``, else None."""
    shipped = json.loads((PRETRAINED_PERCEPTION / "config.json").read_text())["perception"]
    if tuple(shipped["image_hw"]) == tuple(image_hw) and shipped["frames"] == frames:
        return PRETRAINED_PERCEPTION
    return None
