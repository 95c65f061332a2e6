"""The light schedule keeps the logged 5 s and cycles on with all-red gaps."""

import numpy as np
import pytest

from explorevla_rl.sim.lights import GREEN_S, LIGHT_KINDS, extend_schedule


def _logged(kind: str, switch: int = 25) -> np.ndarray:
    k = np.arange(51)
    if kind == "green":
        g0 = np.zeros(51, dtype=bool)
        return np.stack([g0, ~g0])
    if kind == "red":
        g0 = np.ones(51, dtype=bool)
        return np.stack([g0, ~g0])
    if kind == "red_to_green":
        return np.stack([k < switch, k >= switch - 10])
    return np.stack([k >= switch, k < switch + 10])


@pytest.mark.parametrize("kind", LIGHT_KINDS)
def test_schedule_keeps_the_log_and_never_shows_two_greens(kind):
    logged = _logged(kind)
    red = extend_schedule(kind, logged, num_frames=301, rng=np.random.default_rng(3))
    assert red.shape == (2, 301)
    np.testing.assert_array_equal(red[:, :51], logged)
    assert not (~red[0] & ~red[1]).any()  # never both groups green
    green = np.where(~red[0], 0, np.where(~red[1], 1, -1))  # which group is green, -1 all red
    changes = np.nonzero(np.diff(green))[0] + 1
    phases = np.split(green, changes)
    for before, gap, after in zip(phases, phases[1:], phases[2:]):
        if gap[0] == -1 and before[0] != -1:
            assert len(gap) == 10 and after[0] == 1 - before[0]  # 1 s of all red, then the other group
    inner = [p for p in phases[1:-1] if p[0] >= 0 and len(p)]
    for p in inner[1:]:  # whole cycle phases last as long as their group's green
        low, high = GREEN_S[int(p[0])]
        assert round(low / 0.1) <= len(p) <= round(high / 0.1)


def test_schedule_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown light kind 'amber'"):
        extend_schedule("amber", _logged("green"), num_frames=100, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"logged_red must be \[2, 51\]"):
        extend_schedule("green", np.zeros((2, 40), dtype=bool), num_frames=100, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="does not reproduce the logged light states"):
        extend_schedule("green", _logged("red"), num_frames=100, rng=np.random.default_rng(0))
