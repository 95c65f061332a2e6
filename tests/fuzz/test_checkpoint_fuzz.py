"""Fuzzing the checkpoint loaders and what score-cases reads: damaged, truncated and crafted files give the
data or a ``ValueError`` naming the file (or case and key), never run code, never allocate past the limit.

Few examples per test (``benchmarks/fuzz_readers.py`` runs the same oracles at scale).
"""

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .checkpoint_harness import LOADERS, checkpoint_seeds, copy_seeds, fuzz_checkpoint
from .harness import fuzz_scoring_file, mutate_case, scoring_case, write_cases
from .known_leaks import assert_no_new_leak
from .mutations import case_edit, damaged

FUZZ = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[
        HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.function_scoped_fixture
    ],
)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return checkpoint_seeds(tmp_path_factory.mktemp("fuzz_checkpoints"))


def test_the_intact_checkpoints_load_and_the_crafted_one_is_refused(seeds):
    assert fuzz_checkpoint("grpo", seeds, "grpo").label == "returned (the file as written)"
    assert fuzz_checkpoint("stage1", seeds, "stage1_weights").label == "returned (the file as written)"
    assert fuzz_checkpoint("trainer_state", seeds, "trainer_json").label == "returned (the file as written)"
    crafted = fuzz_checkpoint("grpo", seeds, "grpo_crafted")
    assert (crafted.label, crafted.leak) == ("ValueError naming the file", None)
    assert not seeds.marker.exists()


@FUZZ
@pytest.mark.parametrize("target", sorted(LOADERS))
@given(data=st.data())
def test_damaged_checkpoint_files(seeds, target, data):
    name = data.draw(st.sampled_from(LOADERS[target][0]), label="file")
    damage, _ = data.draw(damaged(seeds.data[name]), label="damage")
    try:
        seeds.files[name].write_bytes(damage)
        assert_no_new_leak(fuzz_checkpoint(target, seeds, name))
    finally:
        seeds.restore()


@FUZZ
@given(data=st.data())
def test_crafted_checkpoint_configs(seeds, data):
    """config.json / trainer_state.json edited as JSON (a key deleted, a wrong type, NaN, 10**9, ...)."""
    name = data.draw(st.sampled_from(["stage1_config", "trainer_json"]), label="file")
    value = json.loads(seeds.data[name])
    keys, op, new, _ = data.draw(case_edit(value), label="edit")
    try:
        seeds.files[name].write_text(json.dumps(mutate_case(value, keys, op, new)))
        target = "stage1" if name == "stage1_config" else "trainer_state"
        assert_no_new_leak(fuzz_checkpoint(target, seeds, name))
    finally:
        seeds.restore()


@pytest.fixture(scope="module")
def case():
    return scoring_case()


@FUZZ
@given(data=st.data())
def test_what_score_cases_reads_of_edited_cases(case, tmp_path_factory, data):
    keys, op, value, _ = data.draw(case_edit(case), label="edit")
    path = tmp_path_factory.getbasetemp() / "scoring_edited.jsonl"
    write_cases(path, [mutate_case(case, keys, op, value)])
    assert_no_new_leak(fuzz_scoring_file(path, keys=[k for k in keys if isinstance(k, str)]))


def test_copies_of_the_seeds_are_independent(seeds, tmp_path):
    other = copy_seeds(seeds, tmp_path / "copy")
    other.files["grpo"].write_bytes(b"")
    assert fuzz_checkpoint("grpo", other, "grpo").label == "ValueError naming the file"
    assert fuzz_checkpoint("grpo", seeds, "grpo").label == "returned (the file as written)"
