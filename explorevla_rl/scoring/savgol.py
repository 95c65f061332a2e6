"""Savitzky-Golay filters as cached matrices (``mode='interp'``), applied with one matmul.

``scipy.signal.savgol_filter(x, window, polyorder, deriv, delta, mode='interp')`` is linear in ``x``
for a fixed length ``n``, so it equals ``M @ x`` with ``M = savgol_filter(eye(n), ..., axis=0)``. The
matrix is built by SciPy itself once per ``(n, window, polyorder, deriv, delta)`` and cached per device
and dtype; this keeps SciPy's exact conventions, including the half-sample lead of even windows
(window 8) in the interior and the polynomial fits over the first and last window at the edges.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from scipy.signal import savgol_filter
from torch import Tensor

__all__ = ["savgol", "savgol_bank", "savgol_matrix", "time_step_s"]


@functools.lru_cache(maxsize=128)
def _savgol_matrix_np(n: int, window: int, polyorder: int, deriv: int, delta: float) -> np.ndarray:
    window = min(window, n)
    if polyorder >= window:
        raise ValueError(
            f"Savitzky-Golay needs polyorder < window, got polyorder={polyorder}, window={window} (n={n})"
        )
    eye = np.eye(n, dtype=np.float64)
    return savgol_filter(eye, window, polyorder, deriv=deriv, delta=delta, axis=0, mode="interp")


@functools.lru_cache(maxsize=512)
def savgol_matrix(
    n: int,
    window: int,
    polyorder: int,
    deriv: int = 0,
    delta: float = 1.0,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """The ``[n, n]`` matrix ``M`` with ``savgol_filter(x, min(window, n), ...) == M @ x`` (cached).

    Example:
        >>> m = savgol_matrix(9, 8, 2)  # even window: interior values lead by half a sample
        >>> ramp = torch.arange(9, dtype=torch.float64)
        >>> (m @ ramp).tolist()
        [0.0, 1.0, 2.0, 3.0, 4.5, 5.0, 6.0, 7.0, 8.0]
    """
    matrix = _savgol_matrix_np(int(n), int(window), int(polyorder), int(deriv), float(delta))
    return torch.from_numpy(matrix.copy()).to(device=device, dtype=dtype)


def savgol(x: Tensor, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> Tensor:
    """Filter ``x`` along its last axis; ``window`` is clipped to the length as NAVSIM does.

    Shapes:
        x ``[..., n]``; returns ``[..., n]``.

    Example:
        >>> t = torch.arange(41, dtype=torch.float64) * 0.1
        >>> slope = savgol(3.0 * t + 1.0, 5, 2, deriv=1, delta=0.1)
        >>> torch.allclose(slope, torch.full_like(t, 3.0))
        True
    """
    matrix = savgol_matrix(x.shape[-1], window, polyorder, deriv, delta, device=x.device, dtype=x.dtype)
    return x @ matrix.T


@functools.lru_cache(maxsize=256)
def _bank_matrix(
    n: int, specs: tuple[tuple[int, int, int], ...], delta: float, device: torch.device, dtype: torch.dtype
) -> Tensor:
    mats = [_savgol_matrix_np(n, w, p, d, delta).T for w, p, d in specs]  # each [n, n], x @ M.T
    return torch.from_numpy(np.concatenate(mats, axis=1)).to(device=device, dtype=dtype)  # [n, k * n]


def savgol_bank(x: Tensor, specs: tuple[tuple[int, int, int], ...], delta: float = 1.0) -> Tensor:
    """Several Savitzky-Golay filters ``(window, polyorder, deriv)`` of one signal in one matmul.

    Shapes:
        x ``[..., n]``; returns ``[..., k, n]`` for ``k = len(specs)``.

    Example:
        >>> x = torch.arange(41, dtype=torch.float64) ** 2 * 0.01
        >>> out = savgol_bank(x, ((5, 2, 0), (5, 2, 1)), delta=0.1)
        >>> out.shape, torch.allclose(out[1], savgol(x, 5, 2, deriv=1, delta=0.1))
        (torch.Size([2, 41]), True)
    """
    n = x.shape[-1]
    matrix = _bank_matrix(n, tuple(specs), float(delta), x.device, x.dtype)
    return (x @ matrix).unflatten(-1, (len(specs), n))


@functools.lru_cache(maxsize=64)
def time_step_s(n: int, interval_s: float = 0.1) -> float:
    """``mean(diff(arange(n) * interval_s))``: the ``delta`` NAVSIM passes to its derivative filters.

    Example:
        >>> time_step_s(41)
        0.1
    """
    return float(np.diff(np.arange(0, n).astype(np.float64) * interval_s).mean())
