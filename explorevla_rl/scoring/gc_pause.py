"""`gc_paused`: Python's cyclic garbage collector (gc) off while a scorer call runs, then as it was.

A scorer call makes tens of thousands of short-lived tensors and no reference cycles. Those allocations
would set collections off, and a full one walks the caller's whole heap: hundreds of thousands of objects
once torch is imported, a large fraction of a 4,096-row call (benchmarks/results/design_notes.md).
Reference counting still frees every
tensor at once; `timeit` pauses the collector for the same reason. Holds nest and may come from several
threads: the collector is switched back on when the last one ends, and only if it was on before the first.

Example:
    >>> import gc
    >>> from explorevla_rl.scoring.gc_pause import gc_paused
    >>> was = gc.isenabled()
    >>> with gc_paused():
    ...     gc.isenabled()
    False
    >>> gc.isenabled() == was
    True
"""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Iterator

__all__ = ["gc_paused"]

_lock = threading.Lock()
_holds = 0  # holds in progress, in any thread
_was_enabled = False  # whether the collector was on when the first of them began


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector for the ``with`` block (see the module docstring)."""
    global _holds, _was_enabled
    with _lock:
        if _holds == 0:
            _was_enabled = gc.isenabled()
            gc.disable()
        _holds += 1
    try:
        yield
    finally:
        with _lock:
            _holds -= 1
            if _holds == 0 and _was_enabled:
                gc.enable()
