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
KNOWN_LEAKS: dict[str, tuple[str, str]] = {}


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
