"""The one check of every number a user sets: configs, command-line flags and losses refuse NaN, inf,
non-numbers and out-of-range values by name.

A NaN passes every ``x < 0`` test (each comparison with NaN is false), so a range check written as a
refusal of the bad side lets it through; `check_number` states the good side and requires finiteness.

Example:
    >>> from explorevla_rl.validation import check_number, finite_float
    >>> check_number("kl_coef", 0.01, ge=0.0)
    0.01
    >>> check_number("kl_coef", float("nan"), ge=0.0)
    Traceback (most recent call last):
    ...
    ValueError: kl_coef must be >= 0.0 (a finite number), got nan
    >>> check_number("clip_epsilon", 1.5, gt=0.0, lt=1.0, hint="the paper uses 0.1")
    Traceback (most recent call last):
    ...
    ValueError: clip_epsilon must be in (0.0, 1.0) (a finite number), got 1.5; the paper uses 0.1
    >>> finite_float("1e-3"), check_number("min_log_std", None, ge=-20.0, optional=True) is None
    (0.001, True)
"""

from __future__ import annotations

import argparse
import json
import math
import numbers

from explorevla_rl import defaults

__all__ = ["check_number", "finite_float", "range_text"]


def range_text(
    *, ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None
) -> str:
    """The allowed range in words: ``"be >= 0"``, ``"be > 0"``, ``"be in (0, 1]"``, ``"be finite"``.

    Example:
        >>> range_text(ge=0.0, lt=1.0), range_text(gt=0), range_text()
        ('be in [0.0, 1.0)', 'be > 0', 'be finite')
    """
    low = (f"[{ge}" if ge is not None else f"({gt}") if ge is not None or gt is not None else None
    high = (f"{le}]" if le is not None else f"{lt})") if le is not None or lt is not None else None
    if low is not None and high is not None:
        return f"be in {low}, {high}"
    if ge is not None:
        return f"be >= {ge}"
    if gt is not None:
        return f"be > {gt}"
    if le is not None:
        return f"be <= {le}"
    if lt is not None:
        return f"be < {lt}"
    return "be finite"


def check_number(
    name: str,
    value: object,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    optional: bool = False,
    hint: str | None = None,
) -> float | None:
    """``value`` as a float when it is a finite real number in the range (``None`` too with ``optional``).

    Args:
        name: what the value is, as the user set it (``"kl_coef"``, ``"Stage1Config.lr"``).
        ge, gt, le, lt: the bounds (``>=``, ``>``, ``<=``, ``<``); none given: any finite number.
        optional: ``None`` is allowed (and returned).
        hint: appended to the message (e.g. the usual value).

    Raises:
        ValueError: ``value`` is not a real number (a bool, a string), is NaN or infinite, or is out of
            range; the message names ``name``, the range and the value.
    """
    if value is None and optional:
        return None
    rule = range_text(ge=ge, gt=gt, le=le, lt=lt)
    tail = f"; {hint}" if hint else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number that can {rule}, got {value!r}{tail}")
    number = float(value)
    inside = (
        math.isfinite(number)
        and (ge is None or number >= ge)
        and (gt is None or number > gt)
        and (le is None or number <= le)
        and (lt is None or number < lt)
    )
    if not inside:
        raise ValueError(f"{name} must {rule} (a finite number), got {value!r}{tail}")
    return number


def finite_float(text: str) -> float:
    """An ``argparse`` ``type=`` for float flags: a finite number, else the usual argparse error (exit 2).

    Example:
        >>> parser = argparse.ArgumentParser(prog="x", exit_on_error=False)
        >>> _ = parser.add_argument("--kl-coef", type=finite_float)
        >>> parser.parse_args(["--kl-coef", "0.5"]).kl_coef
        0.5
        >>> parser.parse_args(["--kl-coef", "nan"])
        Traceback (most recent call last):
        ...
        argparse.ArgumentError: argument --kl-coef: 'nan' is not a finite number
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def json_object(text: str) -> dict:
    """An ``argparse`` ``type=`` for dict flags: a JSON object, else the usual argparse error (exit 2).

    Example:
        >>> parser = argparse.ArgumentParser(prog="x", exit_on_error=False)
        >>> _ = parser.add_argument("--noise-settings", type=json_object)
        >>> parser.parse_args(["--noise-settings", '{"speed_std_mps": [0.5]}']).noise_settings
        {'speed_std_mps': [0.5]}
        >>> parser.parse_args(["--noise-settings", "speed=0.5"])
        Traceback (most recent call last):
        ...
        argparse.ArgumentError: argument --noise-settings: 'speed=0.5' is not a JSON object like {"std": 0.5}
    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f'{text!r} is not a JSON object like {{"std": 0.5}}')
    return value


def check_clip_epsilon(name: str, value: object, *, optional: bool = False) -> float | None:
    """A PPO-style clip range (``clip_epsilon``, ``clip_epsilon_high``): ``0 < value < 1``. The one rule
    for the config, the command line and `explorevla_rl.losses.GRPOLoss`.

    Example:
        >>> check_clip_epsilon("clip_epsilon", 0.2)
        0.2
        >>> check_clip_epsilon("clip_epsilon", 0.0)
        Traceback (most recent call last):
        ...
        ValueError: clip_epsilon must be in (0, 1) (a finite number), got 0.0; the paper uses 0.1
    """
    return check_number(name, value, gt=0, lt=1, optional=optional,
                        hint=f"the paper uses {defaults.CLIP_EPSILON}")
