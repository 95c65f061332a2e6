"""Traffic-light phase schedules beyond a logged scene's 5 s: the two phase groups cycle on.

A synthetic intersection has two phase groups (0: the ego's east-west connectors, 1: north-south). A
logged scene fixes their red states for 51 frames (`scenes.synthetic.world`: green, red, red then green,
green then red). The closed-loop world continues that pattern as a fixed-time cycle:

    ... -> group 0 green (8-12 s) -> all red (1 s) -> group 1 green (6-10 s) -> all red (1 s) -> ...

The phase running at 5 s goes on for another 0.5-6 s (a green the log shows from its start lasts at
least 8 s in all). Durations are drawn from the generator passed in (the world's own, separate from the
scene's), so a scenario's schedule is fixed by its seed; the first 51 frames are the logged ones.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.sim.lights import extend_schedule
    >>> logged = np.stack([np.zeros(51, dtype=bool), np.ones(51, dtype=bool)])  # the ego's group green
    >>> red = extend_schedule("green", logged, num_frames=201, rng=np.random.default_rng(0))
    >>> red.shape, bool((red[:, :51] == logged).all()), bool(red[0].any())  # the ego's group turns red later
    ((2, 201), True, True)
"""

from __future__ import annotations

import numpy as np

from explorevla_rl.schema import CONTEXT_INTERVAL_S, NUM_CONTEXT_FRAMES

__all__ = ["LIGHT_KINDS", "extend_schedule"]

LIGHT_KINDS = ("green", "red", "red_to_green", "green_to_red")
ALL_RED_S = 1.0
GREEN_S = {0: (8.0, 12.0), 1: (6.0, 10.0)}  # per phase group
_CARRY_ON_S = (0.5, 6.0)  # the phase running at the end of the log goes on this much longer


def _frames(seconds: float) -> int:
    return max(1, round(seconds / CONTEXT_INTERVAL_S))


def _first(mask: np.ndarray) -> int:
    hits = np.nonzero(mask)[0]
    if len(hits) == 0:
        raise ValueError("the logged light states have no switch where their kind says there is one")
    return int(hits[0])


def extend_schedule(
    kind: str, logged_red: np.ndarray, *, num_frames: int, rng: np.random.Generator
) -> np.ndarray:
    """The red states ``[2, num_frames]`` of both phase groups: the logged 51 frames, then the cycle.

    Shapes:
        logged_red bool [2, 51] (group 0, group 1) -> bool [2, num_frames]
    """
    if kind not in LIGHT_KINDS:
        raise ValueError(f"unknown light kind {kind!r}; expected one of {LIGHT_KINDS}")
    if logged_red.shape != (2, NUM_CONTEXT_FRAMES):
        raise ValueError(f"logged_red must be [2, {NUM_CONTEXT_FRAMES}], got {tuple(logged_red.shape)}")
    n = NUM_CONTEXT_FRAMES
    carry = _frames(rng.uniform(*_CARRY_ON_S))
    # phases as (group that is green or None for all red, frames); the first ones end where the log says
    if kind == "green":
        phases = [(0, n + carry)]
    elif kind == "red":
        phases = [(1, n + carry)]
    elif kind == "red_to_green":
        switch = _first(~logged_red[0])
        phases = [
            (1, switch - 10),
            (None, 10),
            (0, max(_frames(rng.uniform(*GREEN_S[0])), n - switch + carry)),
        ]
    else:
        switch = _first(logged_red[0])
        phases = [
            (0, switch),
            (None, 10),
            (1, max(_frames(rng.uniform(*GREEN_S[1])), n - switch - 10 + carry)),
        ]
    total = sum(f for _, f in phases)
    group = phases[-1][0]
    while total < num_frames:
        group = 1 - group
        phases += [(None, _frames(ALL_RED_S)), (group, _frames(rng.uniform(*GREEN_S[group])))]
        total += phases[-2][1] + phases[-1][1]
    red = np.ones((2, total), dtype=bool)
    start = 0
    for green, frames in phases:
        if green is not None:
            red[green, start : start + frames] = False
        start += frames
    red = red[:, :num_frames]
    if not (red[:, :n] == logged_red).all():
        raise ValueError(
            f"the {kind!r} schedule does not reproduce the logged light states; the logged "
            "pattern is not one the synthetic world makes"
        )
    return red
