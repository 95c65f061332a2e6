"""Typed reads of a parity case's nested keys: every failure is a `CaseFormatError` naming the key path.

`Fields` reads one value at a key path (``("agents", 0, "poses")``) as the type, shape and range the case
schema gives it (a finite number, an int64, a name of an enum, ``[N, C]`` rows of finite numbers, 0/1 flags),
or raises `CaseFormatError` saying what it holds and what it must hold. `explorevla_rl.scenes.parity_cases`
reads cases through it.

Example:
    >>> from explorevla_rl.scenes.parity_fields import CaseFormatError, Fields
    >>> fields = Fields("c1")
    >>> fields.rows({"poses": [[0.0, 1.0, 0.5]]}, ("poses",), "x, y, heading").tolist()
    [[0.0, 1.0, 0.5]]
    >>> try:
    ...     fields.rows({"poses": [[0.0, 1.0]]}, ("poses",), "x, y, heading")
    ... except CaseFormatError as err:
    ...     print(err)
    case 'c1': key poses must be a list of [x, y, heading] rows, row 0 has 2 values
"""

from __future__ import annotations

import math

import torch

__all__ = ["INT64_MAX", "CaseFormatError", "Fields", "KeyPath"]

_F64 = torch.float64


class CaseFormatError(ValueError):
    """A parity case with a nested key missing, or holding a value of the wrong type, shape or range.

    Attributes:
        case_id: the case's ``case_id`` (``"?"`` when it has none).
        key: the key path, e.g. ``"map.centerline"``, ``"agents[0].class"``.
        problem: what is wrong with it and what it must hold.
        where: the file and line it was read from (``load_cases``), or ``None``.

    Example:
        >>> err = CaseFormatError("public_0007", "map.centerline",
        ...                       "must be a list of [x, y, heading] rows, row 0 has 2 values")
        >>> isinstance(err, ValueError), err.key
        (True, 'map.centerline')
        >>> print(err)
        case 'public_0007': key map.centerline must be a list of [x, y, heading] rows, row 0 has 2 values
    """

    def __init__(self, case_id: str, key: str, problem: str, where: str | None = None) -> None:
        self.case_id = case_id
        self.key = key
        self.problem = problem
        self.where = where
        super().__init__(f"{where + ': ' if where else ''}case {case_id!r}: key {key} {problem}")

    def __reduce__(self):  # keep the fields through pickling (DataLoader workers)
        return (CaseFormatError, (self.case_id, self.key, self.problem, self.where))


KeyPath = tuple[str | int, ...]
INT64_MAX = 2**63 - 1


def _key(path: KeyPath) -> str:
    """``("agents", 0, "class")`` -> ``"agents[0].class"``."""
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def _describe(value) -> str:
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return f"a list of {len(value)} item{'' if len(value) == 1 else 's'}"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


def _is_float(value) -> bool:
    """A JSON number that fits a float64 (``True`` / ``False`` are not numbers here)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    return not isinstance(value, int) or abs(value) < 2**1023


class Fields:
    """Typed reads of one case's nested keys; each failure is a `CaseFormatError` naming the key path.

    Every reader takes the parent (a dict, or a list for an item) and the full key path of the value.

    Example:
        >>> fields = Fields("public_0001")
        >>> ego = {"vx": 3.5, "time_us": 10_000_000}
        >>> fields.number(ego, ("ego", "vx")), fields.integer(ego, ("ego", "time_us"))
        (3.5, 10000000)
        >>> try:
        ...     fields.number({"vx": "fast"}, ("ego", "vx"))
        ... except CaseFormatError as err:
        ...     print(err.key, "|", err.problem)
        ego.vx | must be a number, got str 'fast'
    """

    def __init__(self, case_id: str) -> None:
        self.case_id = case_id

    def error(self, path: KeyPath, problem: str) -> CaseFormatError:
        return CaseFormatError(self.case_id, _key(path), problem)

    def get(self, parent: dict | list, path: KeyPath):
        if isinstance(parent, dict) and path[-1] not in parent:
            raise self.error(path, "is missing")
        return parent[path[-1]]

    def mapping(self, parent: dict | list, path: KeyPath) -> dict:
        value = self.get(parent, path)
        if not isinstance(value, dict):
            raise self.error(path, f"must be a JSON object, got {_describe(value)}")
        return value

    def items(self, parent: dict | list, path: KeyPath) -> list:
        value = self.get(parent, path)
        if not isinstance(value, list):
            raise self.error(path, f"must be a list, got {_describe(value)}")
        return value

    def number(self, parent: dict | list, path: KeyPath, *, unit: str = "") -> float:
        value = self.get(parent, path)
        if not _is_float(value):
            raise self.error(path, f"must be a number{unit}, got {_describe(value)}")
        if not math.isfinite(value):
            raise self.error(path, f"must be a finite number{unit}, got {value}")
        return float(value)

    def output(self, parent: dict | list, path: KeyPath) -> float:
        """An official output number: finite, NaN or null (none: NaN), not a string or a list."""
        value = self.get(parent, path)
        if value is None:
            return math.nan
        if not _is_float(value):
            raise self.error(path, f"must be a number or null, got {_describe(value)}")
        return float(value)

    def integer(self, parent: dict | list, path: KeyPath, *, unit: str = "") -> int:
        value = self.get(parent, path)
        if isinstance(value, bool) or not isinstance(value, int) or abs(value) > INT64_MAX:
            raise self.error(path, f"must be an int64 integer{unit}, got {_describe(value)}")
        return value

    def name(self, parent: dict | list, path: KeyPath, enum) -> int:
        value = self.get(parent, path)
        if not isinstance(value, str) or value not in enum.__members__:
            raise self.error(path, f"must be one of {list(enum.__members__)}, got {_describe(value)}")
        return int(enum[value])

    def rows(
        self, parent: dict | list, path: KeyPath, columns: str, *, count: int | None = None
    ) -> torch.Tensor:
        """A list of rows of finite numbers, float64 ``[N, C]``; ``columns`` names a row's C values
        (``"x, y, heading"``), ``count`` is the number N of rows expected (any when ``None``)."""
        value = self.get(parent, path)
        width = len(columns.split(","))
        what = f"must be a list of [{columns}] rows" + ("" if count is None else f" ({count} of them)")
        if not isinstance(value, list):
            raise self.error(path, f"{what}, got {_describe(value)}")
        if count is not None and len(value) != count:
            raise self.error(path, f"{what}, got {len(value)} rows")
        try:
            out = torch.tensor(value, dtype=_F64)
        except (TypeError, ValueError, RuntimeError, OverflowError) as err:
            raise self.error(path, f"{what}, {_first_bad_row(value, width) or err}") from err
        if not value:
            return out.reshape(0, width)
        if out.ndim != 2 or out.shape[1] != width:
            raise self.error(
                path, f"{what}, {_first_bad_row(value, width) or f'got shape {list(out.shape)}'}"
            )
        finite = torch.isfinite(out).all(dim=1)  # [N]
        if not bool(finite.all()):
            row = int((~finite).nonzero()[0])
            raise self.error(path, f"{what} of finite numbers, row {row} is {value[row]}")
        return out

    def flags(
        self,
        parent: dict | list,
        path: KeyPath,
        count: int,
        when: str = "10 Hz, 0..5 s",
        *,
        booleans: bool = False,
    ) -> torch.Tensor:
        """A list of ``count`` 0/1 flags (or ``true``/``false`` with ``booleans``), bool ``[count]``."""
        value = self.get(parent, path)
        what = f"must be a list of {count} flags (0/1, {when})"
        if not isinstance(value, list) or len(value) != count:
            raise self.error(path, f"{what}, got {_describe(value)}")

        def flag(v) -> bool:
            return (_is_float(v) or (booleans and isinstance(v, bool))) and v in (0, 1)

        bad = next((i for i, v in enumerate(value) if not flag(v)), None)
        if bad is not None:
            raise self.error(path, f"{what}, item {bad} is {_describe(value[bad])}")
        return torch.tensor(value, dtype=torch.bool)


def _first_bad_row(value: list, width: int) -> str | None:
    """Why ``value`` is not a list of rows of ``width`` numbers (``None`` when no row breaks the rule)."""
    for i, row in enumerate(value):
        if not isinstance(row, list):
            return f"row {i} is {_describe(row)}"
        if len(row) != width:
            return f"row {i} has {len(row)} values"
        for j, v in enumerate(row):
            if not _is_float(v):
                return f"row {i} value {j} is {_describe(v)}"
    return None
