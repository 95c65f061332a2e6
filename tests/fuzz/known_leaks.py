"""Contract breaks the fuzzers found that are not fixed yet, each matched by where it is raised.

The property tests fail on any leak not listed here, so a new kind of leak is never hidden; each entry has
a reproducer in ``test_known_leaks.py`` marked ``xfail(strict=True)``: when the owner fixes the bug the
reproducer passes, the strict xfail fails, and the entry (and the marker) must be deleted.

Example:
    >>> known_leak(None) is None  # the reader kept its contract
    True
    >>> known_leak("undocumented exception: KeyError: 'x' -- raised at somewhere_new.py:1") is None
    True
"""

from __future__ import annotations

import re

#: name -> (pattern on `Outcome.leak`, what is wrong and the fix that would remove it)
KNOWN_LEAKS: dict[str, tuple[str, str]] = {
    "gzip-errors": (
        r"undocumented exception: (BadGzipFile|EOFError|error|OSError): .*last project frame "
        r"explorevla_rl/scenes/reference\.py:\d+ \(load_cases",
        "load_cases (reference.py) lets gzip.BadGzipFile, EOFError (cut .gz) and zlib.error escape from "
        "iterating the file; fix: catch (OSError, EOFError, zlib.error) around the loop and raise ValueError "
        "naming the file and the line reached",
    ),
    "non-utf8": (
        r"^message names no file: 'utf-8' codec can't decode",
        "load_cases (reference.py) lets UnicodeDecodeError (a ValueError) escape without the file or line; "
        "fix: catch UnicodeDecodeError in the loop and raise ValueError(f'{path}, line {n}: not UTF-8 ...')",
    ),
    "case-structure": (
        r"(undocumented exception: (KeyError|TypeError|IndexError|AttributeError|OverflowError|RuntimeError)"
        r"|message names neither the case nor the key).*explorevla_rl/scenes/(reference|scene)\.py",
        "case_to_scene (reference.py) indexes nested keys directly: a missing key, a value of the wrong type "
        "or a ragged list raises KeyError / TypeError / IndexError, or torch's ValueError naming no key "
        "(_f64); fix: name the key in _f64(value, key) and turn KeyError/TypeError/IndexError into "
        "ValueError f'case {case_id!r}: key {key!r} ...'",
    ),
}


def known_leak(leak: str | None) -> str | None:
    """The name of the known bug ``leak`` (an `Outcome.leak` text) matches, else ``None``."""
    if leak is None:
        return None
    for name, (pattern, _) in KNOWN_LEAKS.items():
        if re.search(pattern, leak, re.DOTALL):
            return name
    return None


def assert_no_new_leak(outcome) -> None:
    """Fail on a leak that is not a `KNOWN_LEAKS` entry (a known one has its strict-xfail reproducer)."""
    if outcome.leak is not None and known_leak(outcome.leak) is None:
        raise AssertionError(f"{outcome.target}: {outcome.leak}")
