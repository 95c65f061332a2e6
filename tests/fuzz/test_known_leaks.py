"""Reproducers of the leaks in `known_leaks.KNOWN_LEAKS`, one input each, asserting the documented behaviour.

Each is ``xfail(strict=True)`` until its owner fixes the reader: then it passes, the strict xfail fails the
suite, and the marker and the `KNOWN_LEAKS` entry go.
"""

import re

import pytest

from explorevla_rl.scenes.errors import SceneFormatError
from explorevla_rl.scenes.mcap_check import check_log, salvage_log
from explorevla_rl.scenes.mcap_io import LogReader, read_log
from explorevla_rl.scenes.parity_cases import case_to_scene, load_cases

from .harness import mcap_seeds, mutate_case, reference_case, run_scenes_check, write_cases
from .known_leaks import KNOWN_LEAKS, known_leak


def _xfail(name):
    return pytest.mark.xfail(strict=True, reason=f"known leak {name!r}: {KNOWN_LEAKS[name][1]}")


@pytest.fixture(scope="module")
def seed(tmp_path_factory):
    return mcap_seeds(tmp_path_factory.mktemp("known_leaks"))["one_chunk"]


@pytest.fixture(scope="module")
def case():
    return reference_case()


def test_every_known_leak_has_a_reproducer():
    names: set[str] = set()
    assert set(KNOWN_LEAKS) == names
    assert known_leak("message names no file: 'utf-8' codec can't decode byte 0xff") is None


@pytest.mark.parametrize("damage", ["record length cut", "name not UTF-8"])
def test_damaged_metadata_record_raises_scene_format_error(seed, tmp_path, damage):
    with LogReader(seed.path) as reader:
        first, second = reader.metadata_indexes[0].offset, reader.metadata_indexes[1].offset
    data = bytearray(seed.data)
    if damage == "record length cut":
        data[second + 1] = 0  # low byte of the second metadata record's length: mcap's EndOfFile
    else:
        data[first + 9 + 4] = 0xFF  # first byte of the first metadata name: UnicodeDecodeError
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(SceneFormatError, match=r"damaged\.mcap: .*metadata"):
        read_log(path)


def test_salvage_ignores_a_garbled_summary_schema(seed, tmp_path):
    data = bytearray(seed.data)
    with LogReader(seed.path) as reader:
        chunk = reader.chunk_indexes[0]
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0x10  # the only chunk: damaged
    name = b"explorevla_rl.v1.SceneSensors"
    at = bytes(data).rindex(name)  # its Schema record in the summary section (chunks are compressed)
    data[at + 3 : at + len(name)] = bytes(len(name) - 3)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    salvage_log(path, tmp_path / "salvaged.mcap")
    assert check_log(tmp_path / "salvaged.mcap") == []
    assert read_log(tmp_path / "salvaged.mcap") == []


def test_salvage_ignores_a_changed_summary_channel_id(seed, tmp_path):
    data = bytearray(seed.data)
    topic = bytes(data).rindex(b"/explorevla/scene")  # its Channel record in the summary section
    data[topic - 4 - 2 - 1] ^= 0x01  # high byte of the channel id (id u16, schema id u16, topic length u32)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    salvage_log(path, tmp_path / "salvaged.mcap")  # the chunk is intact: every scene survives
    assert [s.token for s in read_log(tmp_path / "salvaged.mcap")] == [s.token for s in seed.scenes]


def test_scenes_check_salvage_survives_a_damaged_format_version(seed, tmp_path):
    data = bytearray(seed.data)
    key = bytes(data).index(b"format_version")  # in the log metadata record, outside any chunk
    data[key + len(b"format_version") + 4] = ord("d")  # its value "1" (after a u32 length) becomes "d"
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    code, text = run_scenes_check(path, tmp_path / "salvaged.mcap")
    assert code == 1 and "DAMAGED" in text
    assert check_log(tmp_path / "salvaged.mcap") == []


@pytest.mark.parametrize("damage", ["cut in half", "deflate stream overwritten", "not gzip"])
def test_damaged_gzip_raises_value_error_naming_the_file(case, tmp_path, damage):
    data = write_cases(tmp_path / "intact.jsonl.gz", [case, case])
    bad = {
        "cut in half": data[: len(data) // 2],  # EOFError
        "deflate stream overwritten": data[:40] + b"\xff" * 30 + data[70:],  # zlib.error
        "not gzip": b"zz" + data[2:],  # gzip.BadGzipFile (an OSError)
    }[damage]
    path = tmp_path / "bad.jsonl.gz"
    path.write_bytes(bad)
    with pytest.raises(ValueError, match=r"bad\.jsonl\.gz"):
        list(load_cases(path))


def test_non_utf8_line_names_file_and_line(case, tmp_path):
    data = write_cases(tmp_path / "intact.jsonl", [case, case])
    second = data.index(b"\n") + 1
    path = tmp_path / "bad.jsonl"
    path.write_bytes(data[: second + 20] + b"\xff" + data[second + 20 :])
    with pytest.raises(ValueError, match=r"bad\.jsonl, line 2"):
        list(load_cases(path))


@pytest.mark.parametrize(
    "keys, op, value, key",
    [
        (["ego", "time_us"], "delete", None, "time_us"),  # KeyError
        (["agents", 0, "class"], "delete", None, "class"),  # KeyError
        (["ego_past", 2], "replace", "x", "ego_past"),  # TypeError: string indices must be integers
        (["agents"], "replace", [None], "agents"),  # TypeError: 'NoneType' object is not subscriptable
        (["map", "centerline", 0], "shorten", None, "centerline"),  # torch's ValueError, names no key
    ],
)
def test_bad_case_structure_raises_value_error_naming_the_key(case, keys, op, value, key):
    edited = mutate_case(case, keys, op, value)
    with pytest.raises(ValueError, match=rf"public_0026.*{re.escape(key)}|{re.escape(key)}.*public_0026"):
        case_to_scene(edited)
