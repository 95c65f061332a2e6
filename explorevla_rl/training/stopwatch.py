"""`Stopwatch`: wall time accumulated per named phase of a training step (collect, update, comm, ...)."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Iterator

__all__ = ["Stopwatch"]


class Stopwatch:
    """Seconds per named phase, accumulated over every ``with watch.phase(name):`` block until `reset`.

    A phase timed inside another counts in both (the loop's collectives, ``"comm"``, run inside its
    ``"update"``). Nothing is synchronised: on CUDA a phase ends when its Python code returns.

    Example:
        >>> watch = Stopwatch()
        >>> with watch.phase("collect"):
        ...     _ = sorted(range(1000), reverse=True)
        >>> watch.add("comm", 0.25); watch.add("comm", 0.5)
        >>> watch.seconds("comm"), watch.seconds("collect") > 0, watch.seconds("eval")
        (0.75, True, 0.0)
        >>> watch.reset(); watch.seconds("comm"), watch.seconds("collect")
        (0.0, 0.0)
    """

    def __init__(self) -> None:
        self._seconds: defaultdict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Add the wall time spent inside the block to phase ``name`` (also when the block raises)."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self._seconds[name] += time.perf_counter() - start

    def add(self, name: str, seconds: float) -> None:
        """Add ``seconds`` measured elsewhere (e.g. by a forward hook) to phase ``name``."""
        self._seconds[name] += float(seconds)

    def seconds(self, name: str) -> float:
        """The seconds of phase ``name`` since the last `reset` (0.0 for a phase never timed)."""
        return self._seconds.get(name, 0.0)

    def reset(self) -> None:
        """Forget every phase (the loop calls this at the start of each step)."""
        self._seconds.clear()
