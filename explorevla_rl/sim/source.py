"""Where scenarios come from: a synthetic dataset split (each scene rebuilt on first use), or a list.

Example:
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.source import ScenarioSet
    >>> scenarios = ScenarioSet([build_scenario(seed=1, road_type="curve", duration_s=1.0)])
    >>> len(scenarios), scenarios[0].road_type, scenarios.duration_s
    (1, 'curve', 1.0)
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from explorevla_rl.sim.builder import build_scenario
from explorevla_rl.sim.scenario import Scenario

__all__ = ["ScenarioSet"]


class ScenarioSet:
    """Closed-loop scenarios by index: those of a synthetic dataset split (`scenes generate`), built the
    first time they are asked for and kept, or given ones.

    Args:
        source: a dataset directory or a sequence of `Scenario` s.
        split: the dataset's split (``None``: all of them, in the dataset's order).
        duration_s: the episode length the scenarios are built for (given scenarios must have it).
        max_scenarios: keep only the first so many.

    Indices are those of the dataset split (the ``scene_index`` of `envs.SceneReplayEnv` on the same split).

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> sc = build_scenario(seed=2, road_type="merge", duration_s=2.0)
        >>> ScenarioSet([sc], duration_s=2.0).tokens[0][:4]
        '998b'
    """

    def __init__(
        self,
        source: str | os.PathLike | Sequence[Scenario],
        *,
        split: str | None = None,
        duration_s: float | None = None,
        max_scenarios: int | None = None,
    ) -> None:
        self._built: dict[int, Scenario] = {}
        if isinstance(source, str | os.PathLike):
            from explorevla_rl.scenes.synthetic.generate import plans_of_dataset

            self.path: Path | None = Path(source)
            self.plans = plans_of_dataset(self.path, split)
            self.duration_s = 15.0 if duration_s is None else float(duration_s)
        else:
            scenarios = list(source)
            if not scenarios:
                raise ValueError("ScenarioSet needs at least one scenario")
            durations = {sc.duration_s for sc in scenarios}
            if len(durations) != 1 or (duration_s is not None and durations != {float(duration_s)}):
                raise ValueError(
                    f"the scenarios last {sorted(durations)} s, expected one duration "
                    f"{duration_s if duration_s is not None else ''}; build them alike"
                )
            self.path = None
            self.plans = None
            self.duration_s = durations.pop()
            self._built = dict(enumerate(scenarios))
        self.split = split
        n = len(self.plans) if self.plans is not None else len(self._built)
        self._size = n if max_scenarios is None else min(n, int(max_scenarios))
        if self._size < 1:
            raise ValueError(f"no scenarios (max_scenarios={max_scenarios})")

    def __len__(self) -> int:
        return self._size

    @property
    def tokens(self) -> list[str]:
        if self.plans is not None:
            return [p.token for p in self.plans[: self._size]]
        return [self._built[i].token for i in range(self._size)]

    def __getitem__(self, index: int) -> Scenario:
        i = int(index)
        if not 0 <= i < self._size:
            raise IndexError(f"scenario index {i} out of range for {self._size} scenarios")
        if i not in self._built:
            p = self.plans[i]
            self._built[i] = build_scenario(
                seed=p.seed,
                road_type=p.road_type,
                duration_s=self.duration_s,
                split=p.split,
                log_name=p.log_name,
                timestamp_us=p.timestamp_us,
                token=p.token,
                index=i,
            )
        return self._built[i]

    def batch(self, indices: Sequence[int]) -> list[Scenario]:
        return [self[i] for i in indices]
