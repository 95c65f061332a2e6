"""Entropy -> exploration bonus in [0, 1] with global bounds (not per-group min-max).

``b = clip((H - H_low) / max(H_high - H_low, eps), 0, 1)``. In ``"fixed"`` mode the bounds come from a
calibration set: ``H_low`` = the ``low_percentile`` of the entropies of expert trajectories, ``H_high`` =
the ``high_percentile`` of the entropies of perturbed trajectories (or both from one pool). In
``"running"`` mode every call while ``training`` is True moves the bounds towards the batch percentiles
(exponential moving average with ``momentum``; the first batch sets them). Per-group min-max is not
offered as a default: it puts an exact 0 and 1 in every group, so it cannot give the paper's scale.
``signal`` names what the bounds were calibrated on: ``"entropy"`` (`token_entropy`, the default) or
``"entropy_gain"`` (`entropy_gain`: the entropy above that of the model's own plan for the scene).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.normalizer import EntropyNormalizer
    >>> norm = EntropyNormalizer()
    >>> norm.calibrate(torch.tensor([1.0, 1.1, 0.9]), torch.tensor([2.0, 3.0, 2.5]))
    >>> 0.9 < norm.low < 1.0 and 2.9 < norm.high < 3.0
    True
    >>> norm(torch.tensor([0.0, 2.0, 10.0])).tolist()[::2]
    [0.0, 1.0]
"""

from __future__ import annotations

import warnings
from typing import Any

import torch

__all__ = ["EntropyNormalizer"]

_MODES = ("fixed", "running")


class EntropyNormalizer:
    """Global-bound min-max normalizer of token entropy (``state_dict`` goes into the checkpoint).

    Example:
        >>> import torch
        >>> n = EntropyNormalizer(mode="running", momentum=0.5)
        >>> _ = n(torch.tensor([1.0, 2.0, 3.0]))
        >>> n.calibrated
        True
    """

    def __init__(
        self,
        *,
        mode: str = "fixed",
        low_percentile: float = 5.0,
        high_percentile: float = 95.0,
        momentum: float = 0.99,
        eps: float = 1e-6,
        signal: str = "entropy",
    ) -> None:
        if mode not in _MODES:
            raise ValueError(f"EntropyNormalizer mode must be one of {_MODES}, got {mode!r}")
        if not 0.0 <= low_percentile < high_percentile <= 100.0:
            raise ValueError(
                "EntropyNormalizer needs 0 <= low_percentile < high_percentile <= 100, got "
                f"{low_percentile}, {high_percentile}"
            )
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"EntropyNormalizer momentum must be in [0, 1), got {momentum}")
        self.mode, self.momentum, self.eps, self.signal = mode, momentum, eps, signal
        self.low_percentile, self.high_percentile = low_percentile, high_percentile
        self.low: float | None = None
        self.high: float | None = None
        self.count = 0
        self.training = True

    @property
    def calibrated(self) -> bool:
        return self.low is not None and self.high is not None

    def _percentile(self, x: torch.Tensor, q: float) -> float:
        flat = x.detach().double().flatten()
        flat = flat[torch.isfinite(flat)]
        if flat.numel() == 0:
            raise ValueError("EntropyNormalizer got no finite entropies to calibrate on")
        return float(torch.quantile(flat, q / 100.0))

    def calibrate(
        self, entropies: torch.Tensor, perturbed: torch.Tensor | None = None, *, strict: bool = True
    ) -> None:
        """Fix the bounds: low from ``entropies`` (expert), high from ``perturbed`` (or the same pool).

        A high bound below the low one (a model that is not more uncertain about perturbed trajectories)
        raises, or with ``strict=False`` warns and collapses the range to the low bound (every bonus 0 or 1).
        """
        high_pool = entropies if perturbed is None else perturbed
        low, high = (
            self._percentile(entropies, self.low_percentile),
            self._percentile(high_pool, self.high_percentile),
        )
        if high < low:
            message = (
                f"calibration gave high bound {high:.4g} below low bound {low:.4g}: the perturbed "
                "entropies should exceed the expert ones; check the world model checkpoint"
            )
            if strict:
                raise ValueError(message)
            warnings.warn(message, stacklevel=2)
            high = low
        self.low, self.high = low, high
        self.count = int(entropies.numel() + (0 if perturbed is None else perturbed.numel()))

    def update(self, entropy: torch.Tensor) -> None:
        """Running mode: move the bounds towards this batch's percentiles."""
        low, high = (
            self._percentile(entropy, self.low_percentile),
            self._percentile(entropy, self.high_percentile),
        )
        if not self.calibrated:
            self.low, self.high = low, high
        else:
            m = self.momentum
            self.low = m * self.low + (1 - m) * low
            self.high = m * self.high + (1 - m) * high
        self.count += int(entropy.numel())

    def __call__(self, entropy: torch.Tensor) -> torch.Tensor:
        """Shapes: entropy [...] -> bonus [...] in [0, 1] (same dtype and device)."""
        if self.mode == "running" and self.training:
            self.update(entropy)
        if not self.calibrated:
            raise RuntimeError(
                "EntropyNormalizer is not calibrated: call calibrate(expert, perturbed) or load a "
                "checkpoint that stores the bounds (or use mode='running')"
            )
        span = max(self.high - self.low, self.eps)
        return ((entropy - self.low) / span).clamp(0.0, 1.0)

    def state_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "low_percentile": self.low_percentile,
            "high_percentile": self.high_percentile,
            "momentum": self.momentum,
            "eps": self.eps,
            "low": self.low,
            "high": self.high,
            "count": self.count,
            "signal": self.signal,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        missing = {"mode", "low", "high"} - set(state)
        if missing:
            raise KeyError(f"EntropyNormalizer state is missing {sorted(missing)}")
        if state["mode"] not in _MODES:
            raise ValueError(f"EntropyNormalizer state has unknown mode {state['mode']!r}")
        self.mode = state["mode"]
        self.low_percentile = float(state.get("low_percentile", self.low_percentile))
        self.high_percentile = float(state.get("high_percentile", self.high_percentile))
        self.momentum = float(state.get("momentum", self.momentum))
        self.eps = float(state.get("eps", self.eps))
        self.low = None if state["low"] is None else float(state["low"])
        self.high = None if state["high"] is None else float(state["high"])
        self.count = int(state.get("count", 0))
        self.signal = str(state.get("signal", "entropy"))

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> EntropyNormalizer:
        norm = cls()
        norm.load_state_dict(state)
        return norm

    def __repr__(self) -> str:
        return (
            f"EntropyNormalizer(mode={self.mode!r}, signal={self.signal!r}, low={self.low}, high={self.high})"
        )
