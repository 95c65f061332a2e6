import argparse
import re
import warnings

import pytest
import torch

from explorevla_rl.scenes import (
    LogReader,
    SceneDataset,
    SceneFormatError,
    mcap_io,
    read_log,
    write_dataset,
    write_log,
)
from explorevla_rl.scenes.mcap_check import check_log, salvage_log, scan_log

from .io_factories import assert_scenes_equal, random_scene


@pytest.fixture(scope="module")
def big_log(tmp_path_factory):
    """A log of several ~1 MiB chunks (random images do not compress)."""
    path = tmp_path_factory.mktemp("logs") / "big.mcap"
    scenes = [random_scene(i, image_hw=(64, 112)) for i in range(16)]
    write_log(path, scenes, log_name="log_a")
    with LogReader(path) as reader:
        chunks = [
            (c.chunk_start_offset, c.chunk_length, c.message_start_time, c.message_end_time)
            for c in reader.chunk_indexes
        ]
    assert len(chunks) >= 3
    return path, scenes, chunks


def _copy(tmp_path, path, data, name="damaged.mcap"):
    out = tmp_path / name
    out.write_bytes(data)
    return out


def test_truncated_file_is_refused_with_offset_and_hint(tmp_path, big_log):
    path, _, chunks = big_log
    data = path.read_bytes()
    cut = chunks[1][0] + chunks[1][1] // 2  # in the middle of the second chunk
    damaged = _copy(tmp_path, path, data[:cut])
    offset = chunks[1][0]
    message = rf"damaged.mcap: the file ends before its footer.*\(chunk record, byte offset {offset}"
    with pytest.raises(SceneFormatError, match=message + r".*--salvage") as info:
        LogReader(damaged)
    assert info.value.offset == chunks[1][0]
    first = check_log(damaged)[0]
    assert first.offset == chunks[1][0] and "cut short" in first.problem


@pytest.mark.parametrize("keep", [0, 5, 30])
def test_files_cut_very_short_say_so(tmp_path, big_log, keep):
    damaged = _copy(tmp_path, big_log[0], big_log[0].read_bytes()[:keep])
    with pytest.raises(SceneFormatError, match=r"damaged.mcap: (not an MCAP file|the file ends before)"):
        read_log(damaged)
    assert check_log(damaged)


def test_flipped_byte_in_a_chunk_is_caught_by_its_crc(tmp_path, big_log):
    path, scenes, chunks = big_log
    data = bytearray(path.read_bytes())
    start, length, t0, t1 = chunks[1]
    data[start + length // 2] ^= 0x40
    damaged = _copy(tmp_path, path, bytes(data))
    victim = next(s for s, t in zip(scenes, mcap_io.log_times_ns(scenes)) if t0 <= t <= t1)
    with LogReader(damaged) as reader:  # the summary is intact: opening works, reading that chunk fails
        with pytest.raises(SceneFormatError, match=rf"chunk 1 is damaged.*byte offset {start}.*--salvage"):
            reader.read(victim.token)
        assert_scenes_equal(scenes[0], reader.read(scenes[0].token))  # other chunks still read
    assert check_log(damaged)[0].offset == start
    with pytest.raises(SceneFormatError, match="chunk 1 is damaged"):
        read_log(damaged)


def test_flipped_byte_in_the_summary_and_in_metadata(tmp_path, big_log):
    path = big_log[0]
    data = bytearray(path.read_bytes())
    with LogReader(path) as reader:
        metadata_at = reader.metadata_indexes[0].offset
    summary = bytearray(data)
    summary[-60] ^= 0x01  # inside the summary section, before the footer
    with pytest.raises(SceneFormatError, match=r"summary CRC mismatch.*summary, byte offset \d+"):
        LogReader(_copy(tmp_path, path, bytes(summary), "summary.mcap"))
    meta = bytearray(data)
    meta[metadata_at + 20] ^= 0x01  # a byte of the log metadata record (outside any chunk)
    problems = check_log(_copy(tmp_path, path, bytes(meta), "meta.mcap"))
    assert problems and "data-section CRC mismatch" in problems[0].problem


def test_bad_magic_and_empty_file(tmp_path, big_log):
    data = bytearray(big_log[0].read_bytes())
    data[0] = 0
    with pytest.raises(SceneFormatError, match=r"not an MCAP file.*byte offset 0"):
        LogReader(_copy(tmp_path, big_log[0], bytes(data)))
    empty = _copy(tmp_path, big_log[0], b"", "empty.mcap")
    assert "empty" in check_log(empty)[0].problem
    with pytest.raises(SceneFormatError, match=r"empty\.mcap"):
        LogReader(empty)


def test_missing_channel(tmp_path):
    path = tmp_path / "nosensors.mcap"
    with open(path, "wb") as stream:
        writer = mcap_io.open_writer(stream)
        channels = {}
        for topic, name, data in mcap_io.channel_layout():
            if topic != mcap_io.SENSORS_TOPIC:
                sid = writer.register_schema(name=name, encoding="protobuf", data=data)
                channels[topic] = writer.register_channel(
                    topic=topic, message_encoding="protobuf", schema_id=sid
                )
        writer.add_metadata(mcap_io.LOG_METADATA, {"format_version": "1", "log_name": "x", "num_scenes": "1"})
        writer.add_metadata(mcap_io.SCENES_METADATA, {"tokens": '["a"]', "log_time_ns": "[0]"})
        state, _ = mcap_io.encode_scene(random_scene(0, token="a"))
        writer.add_message(channels[mcap_io.STATE_TOPIC], log_time=0, data=state, publish_time=0)
        writer.finish()
    with pytest.raises(SceneFormatError, match=r"missing channel '/explorevla/sensors'.*regenerate"):
        LogReader(path)


def test_newer_format_version_is_refused_by_name(tmp_path, monkeypatch):
    path = tmp_path / "future.mcap"
    monkeypatch.setattr(mcap_io, "FORMAT_VERSION", 2)
    write_log(path, [random_scene(0)], log_name="log_a")
    monkeypatch.undo()
    expected = re.escape(f"file {path} was written with format version 2, this library reads <= 1")
    with pytest.raises(SceneFormatError, match=expected + r".*upgrade explorevla-rl"):
        LogReader(path)


def test_inconsistent_scene_in_a_file_names_the_scene(tmp_path, monkeypatch):
    bad = random_scene(0, token="bad")
    bad.light_red = bad.light_red[:1]  # 1 light-state row for 2 lights
    monkeypatch.setattr(mcap_io, "check_scene", lambda scene, file: None)  # a writer without validation
    write_log(tmp_path / "bad.mcap", [random_scene(1), bad], log_name="log_a")
    monkeypatch.undo()
    with LogReader(tmp_path / "bad.mcap") as reader:
        reader.read("tok_1")
        with pytest.raises(
            SceneFormatError,
            match=r"bad.mcap: scene unreadable.*'light_\w+' has \d entries.*"
            r"scene 'bad'",
        ):
            reader.read("bad")


def test_salvage_keeps_every_complete_chunk(tmp_path, big_log):
    path, scenes, chunks = big_log
    data = path.read_bytes()
    times = mcap_io.log_times_ns(scenes)
    cut = chunks[2][0] + 100  # the first two chunks are complete
    # a scene survives when all its messages lie in complete chunks (a scene can span two chunks)
    complete = [c for c in chunks if c[0] + c[1] <= cut]
    last_complete_time = max(c[3] for c in complete)
    expected = [s for s, t in zip(scenes, times) if t < last_complete_time]
    report = salvage_log(_copy(tmp_path, path, data[:cut]), tmp_path / "salvaged.mcap")
    assert (report.chunks_total, report.chunks_kept) == (2, 2)
    assert check_log(tmp_path / "salvaged.mcap") == []
    back = read_log(tmp_path / "salvaged.mcap")
    assert len(back) >= len(expected) > 0 and report.scenes_kept == len(back)
    for a, b in zip(scenes, back):
        assert_scenes_equal(a, b)

    flipped = bytearray(data)
    start, length, _, _ = chunks[1]
    flipped[start + length // 2] ^= 0x01
    report = salvage_log(_copy(tmp_path, path, bytes(flipped), "flip.mcap"), tmp_path / "flip_salvaged.mcap")
    assert (report.chunks_total, report.chunks_kept) == (len(chunks), len(chunks) - 1)
    survivors = {s.token for s in read_log(tmp_path / "flip_salvaged.mcap")}
    with LogReader(path) as reader:  # scenes with a training message in the damaged chunk are lost
        training = {reader._state_id, reader._sensors_id}
        lost_times = {t for t, found in reader._chunk(1).items() if training & set(found)}
    lost = {s.token for s, t in zip(scenes, times) if t in lost_times}
    assert survivors == {s.token for s in scenes} - lost and lost


def test_scan_of_a_sound_file_reports_nothing(big_log):
    report = scan_log(big_log[0])
    assert report.problems == [] and report.chunks_total == report.chunks_ok == len(big_log[2])


def test_dataset_skips_bad_files_with_a_warning(tmp_path):
    scenes = [random_scene(i, log_name=f"log_{i % 3}") for i in range(6)]
    root = write_dataset(tmp_path / "ds", {"train": scenes})
    log = root / "logs" / "log_1.mcap"
    log.write_bytes(log.read_bytes()[:-50])
    with pytest.warns(UserWarning, match=r"skipped 1 damaged or missing file\(s\) holding 2 scene\(s\)"):
        ds = SceneDataset(root, skip_bad_files=True)
    assert ds.tokens == ["tok_0", "tok_2", "tok_3", "tok_5"] and ds.skipped_files == ["logs/log_1.mcap"]
    assert torch.equal(ds.batch([1]).agent_pose[0, :3], scenes[2].agent_pose)
    ds = SceneDataset(root, cache=False)
    with pytest.raises(SceneFormatError, match=r"log_1.mcap: the file ends before its footer"):
        ds["tok_1"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(SceneDataset(root, split="train", skip_bad_files=False, cache=False)) == 6


def test_salvage_without_the_chunk_holding_the_channel_records(tmp_path, big_log):
    """Chunk 0 (it holds the channel records) damaged and the summary cut off: the known layout fills in."""
    path, scenes, chunks = big_log
    data = bytearray(path.read_bytes()[: chunks[2][0] + 10])
    data[chunks[0][0] + chunks[0][1] // 2] ^= 0x08
    report = salvage_log(_copy(tmp_path, path, bytes(data)), tmp_path / "out.mcap")
    assert (report.chunks_total, report.chunks_kept) == (2, 1)
    back = read_log(tmp_path / "out.mcap")
    assert back and report.scenes_kept == len(back)
    by_token = {s.token: s for s in scenes}
    for scene in back:
        assert_scenes_equal(by_token[scene.token], scene)


def test_scene_format_error_survives_pickling():  # raised inside DataLoader workers
    import pickle

    err = SceneFormatError("a.mcap", "chunk CRC mismatch", offset=12, record="chunk 0", hint="salvage it")
    back = pickle.loads(pickle.dumps(err))
    assert (back.file, back.offset, back.record, back.hint, str(back)) == (
        "a.mcap",
        12,
        "chunk 0",
        "salvage it",
        str(err),
    )


# --------------------------------------------------------------------------------------------------
# regressions from fuzzing: damage outside the chunks (metadata records, the summary section)
@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    """Three tiny scenes in one chunk: ``(path, bytes, scenes, metadata record offsets)``."""
    path = tmp_path_factory.mktemp("small") / "small.mcap"
    scenes = [
        random_scene(i, num_agents=2, num_polygons=2, num_vertices=3, image_hw=(2, 3)) for i in range(3)
    ]
    write_log(path, scenes, log_name="log_a")
    with LogReader(path) as reader:
        offsets = [index.offset for index in reader.metadata_indexes]
    return path, path.read_bytes(), scenes, offsets


def _damage(tmp_path, data: bytes, edits: dict[int, int], name="damaged.mcap"):
    data = bytearray(data)
    for at, value in edits.items():
        data[at] = value
    return _copy(tmp_path, None, bytes(data), name)


@pytest.mark.parametrize(
    "which, field_at, value, cause",
    [
        (1, 1, 0x00, "EndOfFile"),  # low byte of the record length: the fields run past it
        (0, 9 + 4, 0xFF, "UnicodeDecodeError"),  # first byte of the metadata name
    ],
)
def test_damaged_metadata_record_names_file_record_and_offset(
    tmp_path, small_log, which, field_at, value, cause
):
    _, data, _, offsets = small_log
    damaged = _damage(tmp_path, data, {offsets[which] + field_at: value})
    message = (
        rf"damaged\.mcap: metadata record unreadable \({cause}.*\(metadata, byte offset {offsets[which]}\)"
    )
    with pytest.raises(SceneFormatError, match=message + r".*--salvage") as info:
        read_log(damaged)
    assert info.value.offset == offsets[which] and info.value.record == "metadata"
    with pytest.raises(SceneFormatError, match=message):
        LogReader(damaged)


def test_a_token_changed_in_the_scene_index_is_a_format_error(tmp_path, small_log):
    path, data, _, offsets = small_log
    at = data.index(b'"tok_1"', offsets[1])  # in the tokens JSON list of the scenes metadata record
    damaged = _damage(tmp_path, data, {at + 5: ord("x")})  # "tok_1" -> "tok_x"
    with LogReader(damaged) as reader:
        assert reader.tokens == ["tok_0", "tok_x", "tok_2"]
        with pytest.raises(
            SceneFormatError, match=r"damaged\.mcap: no scene 'tok_1' in the scene index.*data-"
        ):
            reader.read("tok_1")
        with pytest.raises(SceneFormatError, match=r"the message at the time of scene 'tok_x' holds 'tok_1'"):
            reader.read("tok_x")
    unknown = r"small\.mcap: no scene 'nope' in this log; pass one of its 3 tokens"
    with LogReader(path) as reader, pytest.raises(KeyError, match=unknown):  # intact: a plain unknown token
        reader.read("nope")


def test_inconsistent_scene_index_is_refused_on_opening(tmp_path, small_log):
    _, data, _, _ = small_log
    at = (
        data.index(b"num_scenes", small_log[3][0]) + len(b"num_scenes") + 4
    )  # its value "3", after a u32 length
    with pytest.raises(
        SceneFormatError, match=r"scene index in the metadata is damaged: .*'4' scenes.*lists 3"
    ):
        LogReader(_damage(tmp_path, data, {at: ord("4")}))


def test_salvage_ignores_channel_records_of_a_damaged_summary(tmp_path, small_log):
    _, data, scenes, _ = small_log
    topic = data.rindex(b"/explorevla/scene")  # its Channel record in the summary section
    damaged = _damage(tmp_path, data, {topic - 7: data[topic - 7] ^ 0x01})  # high byte of the channel id
    report = scan_log(damaged, collect=True)
    assert "summary CRC mismatch" in report.problems[0].problem
    assert sorted(c.topic for c in report.channels.values()).count("/explorevla/scene") == 1
    salvage_log(damaged, tmp_path / "salvaged.mcap")
    assert check_log(tmp_path / "salvaged.mcap") == []
    for a, b in zip(scenes, read_log(tmp_path / "salvaged.mcap"), strict=True):
        assert_scenes_equal(a, b)


def test_salvage_of_an_intact_summary_still_uses_its_channels(tmp_path, small_log):
    """The only chunk (it holds the channel records) damaged: the CRC-checked summary supplies them."""
    path, data, _, _ = small_log
    with LogReader(path) as reader:
        chunk = reader.chunk_indexes[0]
    damaged = _damage(tmp_path, data, {chunk.chunk_start_offset + chunk.chunk_length // 2: 0})
    report = scan_log(damaged, collect=True)
    assert {c.topic for c in report.channels.values()} >= {mcap_io.STATE_TOPIC, mcap_io.SENSORS_TOPIC}
    assert salvage_log(damaged, tmp_path / "salvaged.mcap").scenes_kept == 0
    assert check_log(tmp_path / "salvaged.mcap") == [] and read_log(tmp_path / "salvaged.mcap") == []


@pytest.mark.parametrize(
    "key, value, problem",
    [
        ("format_version", "d", "is not an integer"),  # once a bare ValueError traceback
        ("num_scenes", "x", "is not an integer"),
        ("format_version", "7", "is newer than this library's, but every chunk is intact"),
    ],
)
def test_salvage_survives_a_damaged_metadata_number(tmp_path, small_log, key, value, problem):
    from explorevla_rl.scenes.commands import register

    _, data, scenes, offsets = small_log
    at = data.index(key.encode(), offsets[0]) + len(key) + 4  # the value's first digit, after a u32 length
    damaged = _damage(tmp_path, data, {at: ord(value)})
    report = salvage_log(damaged, tmp_path / "salvaged.mcap")
    assert any(p.problem.startswith(f"{key} {value!r} {problem}") for p in report.problems)
    assert report.scenes_kept == 3 and report.scenes_expected == (3 if key == "format_version" else None)
    with LogReader(tmp_path / "salvaged.mcap") as reader:
        assert reader.format_version == 1 and reader.tokens == [s.token for s in scenes]
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["scenes", "check", str(damaged), "--salvage", str(tmp_path / "cli.mcap")])
    assert args.func(args) == 1 and check_log(tmp_path / "cli.mcap") == []


def test_scenes_check_cannot_salvage_a_newer_format_and_says_so(tmp_path, monkeypatch, capsys):
    from explorevla_rl.scenes.commands import register

    monkeypatch.setattr(mcap_io, "FORMAT_VERSION", 2)
    write_log(tmp_path / "future.mcap", [random_scene(0)], log_name="log_a")
    monkeypatch.undo()
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(
        ["scenes", "check", str(tmp_path / "future.mcap"), "--salvage", str(tmp_path / "o")]
    )
    assert args.func(args) == 1
    err = capsys.readouterr().err
    assert "error: cannot salvage" in err and "format version 2" in err and "upgrade explorevla-rl" in err
