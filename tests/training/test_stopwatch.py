import pytest

from explorevla_rl.training import stopwatch as stopwatch_module
from explorevla_rl.training.stopwatch import Stopwatch


@pytest.fixture
def clock(monkeypatch):
    """A fake ``perf_counter`` that moves only when told (no wall time in the test)."""
    now = [100.0]
    monkeypatch.setattr(stopwatch_module.time, "perf_counter", lambda: now[0])
    return now


def test_phases_accumulate_per_name_until_reset(clock):
    watch = Stopwatch()
    with watch.phase("collect"):
        clock[0] += 2.0
    with watch.phase("update"):
        clock[0] += 0.5
        with watch.phase("comm"):  # inside "update": counted in both
            clock[0] += 0.25
    with watch.phase("collect"):
        clock[0] += 1.0
    watch.add("sample", 0.75)
    assert (watch.seconds("collect"), watch.seconds("update"), watch.seconds("comm")) == (3.0, 0.75, 0.25)
    assert watch.seconds("sample") == 0.75 and watch.seconds("eval") == 0.0
    watch.reset()
    assert [watch.seconds(n) for n in ("collect", "update", "comm", "sample")] == [0.0] * 4


def test_a_phase_that_raises_is_still_counted(clock):
    watch = Stopwatch()
    with pytest.raises(RuntimeError, match="boom"), watch.phase("collect"):
        clock[0] += 1.5
        raise RuntimeError("boom")
    assert watch.seconds("collect") == 1.5
