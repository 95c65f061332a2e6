"""Angle wrapping, the two conventions the library uses, each in one place (torch tensors and NumPy arrays).

- `wrap_angle`: ``atan2(sin a, cos a)``, in ``(-pi, pi]``. NAVSIM's ``normalize_angle``; what the
  planners, the policies' noise models, the simulators and the synthetic world use.
- `principal_value`: ``(a + pi) mod 2 pi - pi``, in ``[-pi, pi)``. nuPlan's ``principal_value``; what the
  scorer's trajectory interpolation and the dataset converters use, where parity with the devkits'
  numbers needs that exact formula.

The two agree everywhere but at an odd multiple of ``pi`` (``pi`` against ``-pi``) and to round-off.
The scorer's simulation loop keeps two cheaper variants of them (`scoring.simulation`).

Example:
    >>> import math, numpy as np, torch
    >>> from explorevla_rl.angles import principal_value, wrap_angle
    >>> wrap_angle(torch.tensor([math.pi, 3 * math.pi / 2], dtype=torch.float64))
    tensor([ 3.1416, -1.5708], dtype=torch.float64)
    >>> principal_value(np.array([math.pi, 3 * math.pi / 2])).round(4).tolist()
    [-3.1416, -1.5708]
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch

__all__ = ["principal_value", "wrap_angle"]

_TWO_PI = 2.0 * math.pi

Angles = TypeVar("Angles", torch.Tensor, np.ndarray)


def wrap_angle(angle_rad: Angles) -> Angles:
    """``atan2(sin a, cos a)``: angles in ``(-pi, pi]``. Shapes: any -> same (a tensor stays a tensor)."""
    if isinstance(angle_rad, torch.Tensor):
        return torch.atan2(torch.sin(angle_rad), torch.cos(angle_rad))
    return np.arctan2(np.sin(angle_rad), np.cos(angle_rad))


def principal_value(angle_rad: Angles) -> Angles:
    """``(a + pi) mod 2 pi - pi``: angles in ``[-pi, pi)`` (nuPlan's ``principal_value``).

    Shapes: any -> same (a tensor stays a tensor).
    """
    if isinstance(angle_rad, torch.Tensor):
        return torch.remainder(angle_rad + math.pi, _TWO_PI) - math.pi
    return (np.asarray(angle_rad) + math.pi) % _TWO_PI - math.pi
