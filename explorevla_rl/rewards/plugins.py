"""Load reward terms by name: a dotted import path or an installed plug-in's entry point.

A plug-in is a package that declares, in its ``pyproject.toml``::

    [project.entry-points."explorevla_rl.rewards"]
    lane_centering = "my_package.terms:LaneCentering"

and is then loaded with ``load_reward_term("lane_centering")`` (``examples/reward_plugin/`` is one).

Names are listed and checked without importing torch or any term (`available_reward_terms`,
`check_reward_name`, `parse_term_spec`), so that the command line can offer them at once.

Example:
    >>> from explorevla_rl.rewards.plugins import load_reward_term, parse_term_spec
    >>> load_reward_term("explorevla_rl.rewards.pdm:PDMReward", version="v1").name
    'pdms'
    >>> load_reward_term("no_such_term")
    Traceback (most recent call last):
    ...
    LookupError: no reward term named 'no_such_term': ...
    >>> parse_term_spec("lane_centering:0.1"), parse_term_spec("my_pkg.terms:Comfort")
    (('lane_centering', 0.1), ('my_pkg.terms:Comfort', 1.0))
"""

from __future__ import annotations

import importlib
import importlib.metadata
import math
from typing import Any

ENTRY_POINT_GROUP = "explorevla_rl.rewards"

#: short names of the built-in terms
BUILTIN_TERMS = {
    "pdm": "explorevla_rl.rewards.pdm:PDMReward",
    "exploration_bonus": "explorevla_rl.rewards.bonus:ExplorationBonus",
    "safety_gated": "explorevla_rl.rewards.gate:SafetyGatedReward",
}


def available_reward_terms() -> dict[str, str]:
    """Every name `load_reward_term` accepts without a dotted path: built-ins and installed plug-ins."""
    names = dict(BUILTIN_TERMS)
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        names.setdefault(ep.name, ep.value)
    return names


def is_dotted_path(spec: str) -> bool:
    """Whether ``spec`` reads as an import path (``"pkg.mod:Name"`` or ``"pkg.mod.Name"``), not a name."""
    return ":" in spec or "." in spec


def check_reward_name(spec: str, *, extra: dict[str, str] | None = None, what: str = "reward term") -> None:
    """Refuse a name that is neither a known term (``extra``, built-ins, plug-ins) nor an import path.

    Nothing is imported: an import path is only checked when the term is loaded. The error lists every
    known name.
    """
    if spec in (extra or {}) or spec in BUILTIN_TERMS or is_dotted_path(spec):
        return  # without listing the installed plug-ins (a scan of every installed package)
    known = {**(extra or {}), **available_reward_terms()}
    if spec not in known:
        raise LookupError(_unknown(spec, known, what))


def _unknown(spec: str, known: dict[str, str], what: str = "reward term") -> str:
    return (f"no {what} named {spec!r}: known names are {sorted(known)} (built-ins and entry points of group "
            f"{ENTRY_POINT_GROUP!r}); or pass an import path 'package.module:Name'")


def parse_term_spec(spec: str) -> tuple[str, float]:
    """``"NAME[:WEIGHT]"`` -> ``(NAME, WEIGHT)`` (weight 1 when absent); NAME may be an import path.

    A trailing ``:<number>`` is the weight, so ``"pkg.mod:Name"`` keeps its colon and ``"pkg.mod:Name:0.5"``
    has weight 0.5. The weight must be finite.
    """
    name, sep, tail = spec.rpartition(":")
    if sep:
        try:
            weight = float(tail)
        except ValueError:
            return spec, 1.0
        if not name:
            raise ValueError(f"reward term {spec!r} has a weight but no name; write NAME:WEIGHT, e.g. "
                             "lane_centering:0.1")
        if not math.isfinite(weight):
            raise ValueError(f"reward term {spec!r}: the weight {tail!r} must be a finite number")
        return name, weight
    return spec, 1.0


def _import_object(path: str) -> Any:
    if ":" in path:
        module_name, _, attr = path.partition(":")
    else:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise ValueError(f"reward term path {path!r} must look like 'package.module:Name' or "
                         "'package.module.Name'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        raise ImportError(f"cannot import module {module_name!r} for reward term {path!r}: {err}. Is the "
                          "package installed (pip install ...)?") from err
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ImportError(f"module {module_name!r} has no attribute {attr!r} (reward term {path!r})")
        obj = getattr(obj, part)
    return obj


def _resolve(spec: str) -> Any:
    if spec in BUILTIN_TERMS:
        return _import_object(BUILTIN_TERMS[spec])
    matches = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if ep.name == spec]
    if matches:
        return matches[0].load()
    if is_dotted_path(spec):
        return _import_object(spec)
    raise LookupError(_unknown(spec, available_reward_terms()))


def load_reward_term(spec: str, **kwargs: Any) -> Any:
    """Build the reward term ``spec`` names, passing ``kwargs`` to its class or factory.

    ``spec`` is a built-in short name (`BUILTIN_TERMS`), an entry-point name of group
    ``explorevla_rl.rewards``, or an import path ``"pkg.mod:Name"`` / ``"pkg.mod.Name"``. The object
    found may be a class or factory (called with ``kwargs``) or a ready term (a callable with a
    ``name``; then ``kwargs`` must be empty).
    """
    from explorevla_rl.rewards.base import term_name  # torch: kept out of the CLI's parser

    obj = _resolve(spec)
    if isinstance(obj, type) or not hasattr(obj, "name"):
        if not callable(obj):
            raise TypeError(f"reward term {spec!r} resolved to {obj!r}, which is neither a class, a factory "
                            "nor a callable term")
        term = obj(**kwargs)
    else:
        if kwargs:
            raise TypeError(f"reward term {spec!r} is a ready term instance; it takes no arguments, got "
                            f"{sorted(kwargs)}")
        term = obj
    if not callable(term):
        raise TypeError(f"reward term {spec!r} built {term!r}, which is not callable as term(td, scenes)")
    term_name(term)
    return term
