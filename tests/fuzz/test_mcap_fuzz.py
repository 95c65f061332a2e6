"""Fuzzing the scene-log readers: a damaged log gives its scenes as written or `SceneFormatError` naming it.

A leak listed in `known_leaks` (each with a strict-xfail reproducer in ``test_known_leaks.py``) is let
through; any other fails the test. Few examples per test here (the default suite stays fast, and
``derandomize`` gives the same inputs every run); ``benchmarks/fuzz_readers.py --examples 2000`` runs
the same oracles at scale.
"""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .harness import (
    Outcome,
    compare,
    dataset_seed,
    fuzz_dataset,
    fuzz_log_reader,
    fuzz_read_log,
    fuzz_scenes_check,
    leak,
    mcap_seeds,
    seed_scenes,
)
from .known_leaks import assert_no_new_leak
from .mutations import damaged, mcap_boundaries

FUZZ = settings(
    max_examples=80,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz_mcap")


@pytest.fixture(scope="module")
def seeds(work):
    return mcap_seeds(work)


@pytest.fixture(scope="module")
def dataset(work):
    return dataset_seed(work)


def _draw(data, seeds):
    key = data.draw(st.sampled_from(sorted(seeds)), label="seed file")
    seed = seeds[key]
    return seed, data.draw(damaged(seed.data, mcap_boundaries(seed.data)), label="damage")


def test_seeds_are_sound_and_the_oracles_pass_them(seeds, dataset, work):
    assert seeds["one_chunk"].num_chunks == 1 and seeds["four_chunks"].num_chunks >= 3
    for seed in seeds.values():
        assert fuzz_read_log(seed.path, seed.scenes).label == "read every scene as written"
        assert fuzz_log_reader(seed.path, seed.scenes).label == "read every scene"
        outcome = fuzz_scenes_check(seed.path, seed.scenes, work, intact=seed.data)
        assert outcome.label == "exit 0 (the damage left the bytes as they were)"
    root, _ = dataset
    assert (root / "logs" / "log_a.mcap").read_bytes() == seeds["one_chunk"].data  # damage offsets apply
    assert fuzz_dataset(*dataset).label == "kept the file, read as written"


def test_the_oracles_catch_what_they_look_for(seeds, tmp_path):
    """A changed scene, an undocumented exception and an unnamed file are each reported."""
    scenes = seed_scenes()
    changed = scenes[1].clone()
    changed.agent_pose = changed.agent_pose + 1.0
    assert "differs" in compare([scenes[0], changed, scenes[2]], scenes)
    assert "tokens" in compare(scenes[:2], scenes) and compare(scenes[:2], scenes, subset=True) is None
    try:
        {}["missing"]
    except KeyError as err:
        found = leak("read_log", err)
    assert found.label == "LEAK KeyError" and "test_mcap_fuzz.py" in found.leak
    other = tmp_path / "other.mcap"
    other.write_bytes(seeds["one_chunk"].data)
    assert fuzz_read_log(other, [changed]).label == "LEAK returned changed scenes"
    unnamed = Outcome("read_log", "LEAK SceneFormatError without the file name", "message names no file")
    with pytest.raises(AssertionError, match="read_log: message names no file"):
        assert_no_new_leak(unnamed)
    assert_no_new_leak(Outcome("read_log", "SceneFormatError"))


@FUZZ
@given(st.data())
def test_read_log_on_damaged_logs(seeds, work, data):
    seed, (bytes_, _) = _draw(data, seeds)
    path = work / "damaged.mcap"
    path.write_bytes(bytes_)
    outcome = fuzz_read_log(path, seed.scenes)
    assert_no_new_leak(outcome)


@FUZZ
@given(st.data())
def test_log_reader_read_on_damaged_logs(seeds, work, data):
    seed, (bytes_, _) = _draw(data, seeds)
    path = work / "damaged.mcap"
    path.write_bytes(bytes_)
    outcome = fuzz_log_reader(path, seed.scenes)
    assert_no_new_leak(outcome)


@settings(FUZZ, max_examples=25)
@given(st.data())
def test_scenes_check_exits_1_and_salvage_writes_a_valid_file(seeds, work, data):
    seed, (bytes_, _) = _draw(data, seeds)
    path = work / "damaged.mcap"
    path.write_bytes(bytes_)
    outcome = fuzz_scenes_check(path, seed.scenes, work, intact=seed.data)
    assert_no_new_leak(outcome)  # an exit 0 is only accepted when read_log then reads every scene as written


@settings(FUZZ, max_examples=25)
@given(st.data())
def test_dataset_with_skip_bad_files_reads_what_is_intact(seeds, dataset, data):
    seed = seeds["one_chunk"]  # the dataset's log_a holds the same scenes, written the same way
    root, originals = dataset
    bytes_, _ = data.draw(damaged(seed.data, mcap_boundaries(seed.data)), label="damage")
    (root / "logs" / "log_a.mcap").write_bytes(bytes_)
    outcome = fuzz_dataset(root, originals)
    assert_no_new_leak(outcome)
