"""Fuzzing the reference-case reader: damaged files and edited cases give a Scene or a ValueError that
says where.

A leak listed in `known_leaks` (each with a strict-xfail reproducer in ``test_known_leaks.py``) is let
through; any other fails the test.
"""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from .harness import fuzz_reference_file, mutate_case, reference_case, write_cases
from .known_leaks import assert_no_new_leak
from .mutations import case_edit, damaged

FUZZ = settings(
    max_examples=80,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@pytest.fixture(scope="module")
def case():
    return reference_case()


@pytest.fixture(scope="module")
def files(case, tmp_path_factory):
    work = tmp_path_factory.mktemp("fuzz_reference")
    return work, {
        suffix: write_cases(work / f"intact{suffix}", [case, case]) for suffix in (".jsonl", ".jsonl.gz")
    }


def test_the_intact_case_reads(case, files):
    work, intact = files
    for suffix in intact:
        outcome = fuzz_reference_file(work / f"intact{suffix}")
        assert (outcome.label, outcome.leak) == ("returned a Scene", None)


def test_a_line_that_is_not_json_names_file_and_line(case, tmp_path):
    path = tmp_path / "cut.jsonl"
    text = write_cases(path, [case, case])
    path.write_bytes(text[: len(text) - 100])  # the second line cut short
    outcome = fuzz_reference_file(path)
    assert (outcome.target, outcome.label, outcome.leak) == ("load_cases", "ValueError", None)


def test_edits_that_the_reader_rejects_by_name(case, tmp_path):
    """Documented refusals: a missing top-level key, 3 past states, an on-route light off the map."""
    off_map = mutate_case(case, ["traffic_lights", 0, "lane_connector_id"], "replace", "no-such-lane")
    path = tmp_path / "edited.jsonl"
    for edited, keys, expected in (
        (mutate_case(case, ["map"], "delete"), ["map"], "load_cases"),
        (mutate_case(case, ["ego_past"], "shorten"), ["ego_past"], "case_to_scene"),
        (mutate_case(off_map, ["map", "route_lane_ids"], "replace", ["no-such-lane"]), [], "case_to_scene"),
    ):
        write_cases(path, [edited])
        outcome = fuzz_reference_file(path, keys=keys)
        assert (outcome.target, outcome.label, outcome.leak) == (expected, "ValueError", None), keys


@FUZZ
@given(st.data())
def test_load_cases_on_damaged_files(files, data):
    work, intact = files
    suffix = data.draw(st.sampled_from(sorted(intact)), label="file kind")
    blob = intact[suffix]
    bytes_, _ = data.draw(damaged(blob, [0, len(blob) // 2, max(len(blob) - 8, 0)]), label="damage")
    path = work / f"damaged{suffix}"
    path.write_bytes(bytes_)
    assert_no_new_leak(fuzz_reference_file(path))


@FUZZ
@given(st.data())
def test_case_to_scene_on_edited_cases(case, files, data):
    work, _ = files
    keys, op, value, _ = data.draw(case_edit(case), label="edit")
    path = work / "edited.jsonl"
    write_cases(path, [mutate_case(case, keys, op, value)])
    assert_no_new_leak(fuzz_reference_file(path, keys=[k for k in keys if isinstance(k, str)]))
