"""The training loops' default evaluation of a policy (``eval_fn`` when the caller passes none)."""

from __future__ import annotations

from typing import Any

from explorevla_rl.training.config import GRPOConfig

__all__ = ["evaluate_on_split"]


def evaluate_on_split(actor: Any, config: GRPOConfig) -> dict[str, Any]:
    """The default evaluation: `explorevla_rl.eval.evaluate` on ``config.eval_split`` of ``config.scenes``."""
    from explorevla_rl.eval.evaluate import evaluate

    return evaluate(actor, config.scenes, split=config.eval_split, version=config.pdm_version,
                    max_scenes=config.eval_max_scenes)
