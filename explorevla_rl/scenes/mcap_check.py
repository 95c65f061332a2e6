"""Checking and salvaging scene logs: a linear scan of every MCAP record, with every CRC checked.

The mcap reader has no recovery mode and never checks the summary or data-section CRCs, so `scan_log`
(`mcap_records.py`) walks the records itself: the magic, each record's length prefix, every chunk
(decompressed, CRC checked), the data-section CRC in ``DataEnd``, the summary CRC in the footer, the closing
magic. `check_log` then
decodes every scene. `salvage_log` writes a new, valid, indexed file from every intact chunk of a damaged
one (a damaged chunk is skipped by its length prefix; a cut file keeps every chunk before the cut).

Example:
    >>> import tempfile, os
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.mcap_io import write_log
    >>> from explorevla_rl.scenes.mcap_check import check_log, salvage_log
    >>> path = os.path.join(tempfile.mkdtemp(), "log.mcap")
    >>> write_log(path, [Scene.blank(token="a"), Scene.blank(token="b")], log_name="log")
    >>> check_log(path)
    []
    >>> os.truncate(path, os.path.getsize(path) // 2)            # cut the file in half
    >>> print(check_log(path)[0].problem)                        # doctest: +ELLIPSIS
    the file was cut short: ...
    >>> report = salvage_log(path, path + ".salvaged")
    >>> report.scenes_kept, check_log(path + ".salvaged")
    (2, [])
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from google.protobuf.message import DecodeError
from mcap.records import Channel, Message, Schema

from explorevla_rl.scenes import mcap_io, mcap_records
from explorevla_rl.scenes.errors import SceneFormatError
from explorevla_rl.scenes.mcap_records import Problem, ScanReport, scan_log
from explorevla_rl.scenes.proto import scene_v1
from explorevla_rl.scenes.scene import FORMAT_VERSION


def check_log(path: str | os.PathLike) -> list[Problem]:
    """Every problem of one log: damaged records (by byte offset), then unreadable scenes; ``[]`` if sound."""
    report = scan_log(path)
    if report.problems:
        return report.problems
    try:
        with mcap_io.LogReader(path) as reader:
            for _ in reader:
                pass
    except SceneFormatError as err:
        return [Problem(str(path), err.offset, err.record or "file", err.problem)]
    return []


# --------------------------------------------------------------------------------------------------
@dataclass
class SalvageReport:
    """What `salvage_log` kept.

    Example:
        >>> import tempfile
        >>> from explorevla_rl.scenes.scene import Scene
        >>> path = Path(tempfile.mkdtemp()) / "log.mcap"
        >>> scenes = [Scene.blank(token=t, image_hw=(256, 448)) for t in "abc"]  # one chunk per scene
        >>> mcap_io.write_log(path, scenes, log_name="log")
        >>> data = bytearray(path.read_bytes())
        >>> data[len(data) // 8] ^= 0xFF  # damage one byte of the first chunk
        >>> _ = path.write_bytes(data)
        >>> report = salvage_log(path, path.with_name("salvaged.mcap"))
        >>> report.chunks_kept, report.chunks_total, report.scenes_kept, report.scenes_expected
        (3, 4, 2, 3)
        >>> report.problems[0].record, check_log(report.out)
        ('chunk 0', [])
    """

    source: str
    out: str
    chunks_total: int
    chunks_kept: int
    messages_kept: int
    scenes_kept: int
    scenes_expected: int | None
    problems: list[Problem]


def _known_channels() -> tuple[dict[int, Schema], dict[int, Channel]]:
    """Schemas and channels exactly as `mcap_io.register_layout` numbers them (for files that lost them)."""
    schemas, channels = {}, {}
    for i, (topic, name, data) in enumerate(mcap_io.channel_layout(), start=1):
        schemas[i] = Schema(id=i, name=name, encoding="protobuf", data=data)
        channels[i] = Channel(id=i, topic=topic, message_encoding="protobuf", schema_id=i, metadata={})
    return schemas, channels


def salvage_log(path: str | os.PathLike, out: str | os.PathLike) -> SalvageReport:
    """Copy every message of every intact chunk of ``path`` into a new valid scene log ``out`` (atomic).

    The new file's scene index lists the scenes whose training messages all survived. A ``format_version``
    or ``num_scenes`` that the damage made unreadable becomes `FORMAT_VERSION` / ``None``, with a `Problem`
    in the report; a log of a newer format version (metadata intact) raises `SceneFormatError`.
    """
    report = scan_log(path, collect=True)
    problems = list(report.problems)
    info = report.metadata.get(mcap_io.LOG_METADATA, {})
    version = _metadata_int(report, info, "format_version", problems)
    if version is not None and version < 1:
        _metadata_problem(report, problems, f"format_version {version} is not a format version (>= 1)")
        version = None
    elif version is not None and version > FORMAT_VERSION and _metadata_damaged(report):
        _metadata_problem(
            report,
            problems,
            f"format_version {info['format_version']!r} is newer than this library's, but every chunk is "
            "intact and the data-section CRC fails: a damaged digit",
        )
        version = None
    version = FORMAT_VERSION if version is None else version
    if version > FORMAT_VERSION:
        raise SceneFormatError(
            str(path),
            f"file {path} was written with format version {version}, this library reads <= {FORMAT_VERSION}",
            record="metadata",
            hint="upgrade explorevla-rl",
        )
    scenes_expected = _metadata_int(report, info, "num_scenes", problems)
    schemas, channels = _layout_first(report)
    topic_of = {cid: c.topic for cid, c in channels.items()}
    by_time: dict[int, dict[str, Message]] = {}
    for message in report.messages:
        by_time.setdefault(message.log_time, {})[topic_of.get(message.channel_id, "")] = message
    tokens, times = [], []
    for t in sorted(by_time):
        found = by_time[t]
        if mcap_io.STATE_TOPIC in found and mcap_io.SENSORS_TOPIC in found:
            try:
                token = scene_v1.SceneState.FromString(found[mcap_io.STATE_TOPIC].data).token
            except DecodeError as err:  # only a message outside any chunk can be damaged and still parse
                problems.append(Problem(report.file, None, f"message at log time {t}", f"unreadable ({err})"))
                continue
            tokens.append(token)
            times.append(t)

    def fill(stream) -> None:
        writer = mcap_io.open_writer(stream)
        new_schema = {
            sid: writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            for sid, s in sorted(schemas.items())
        }
        new_channel = {
            cid: writer.register_channel(
                topic=c.topic,
                message_encoding=c.message_encoding,
                schema_id=new_schema.get(c.schema_id, 0),
                metadata=c.metadata,
            )
            for cid, c in sorted(channels.items())
        }
        log_info = {
            "format_version": str(version),
            "log_name": info.get("log_name", Path(path).stem),
            "num_scenes": str(len(tokens)),
            "library": mcap_io.LIBRARY,
        }
        writer.add_metadata(mcap_io.LOG_METADATA, log_info)
        writer.add_metadata(
            mcap_io.SCENES_METADATA, {"tokens": json.dumps(tokens), "log_time_ns": json.dumps(times)}
        )
        for name, values in report.metadata.items():
            if name not in (mcap_io.LOG_METADATA, mcap_io.SCENES_METADATA):
                writer.add_metadata(name, values)
        for m in report.messages:
            if m.channel_id in new_channel:
                writer.add_message(
                    new_channel[m.channel_id],
                    log_time=m.log_time,
                    data=m.data,
                    publish_time=m.publish_time,
                    sequence=m.sequence,
                )
        writer.finish()

    mcap_records.atomic_write(Path(out), fill)
    return SalvageReport(
        source=str(path),
        out=str(out),
        chunks_total=report.chunks_total,
        chunks_kept=report.chunks_ok,
        messages_kept=len(report.messages),
        scenes_kept=len(tokens),
        scenes_expected=scenes_expected,
        problems=problems,
    )


def _metadata_damaged(report: ScanReport) -> bool:
    """Whether a record outside the chunks changed: the data-section CRC fails while every chunk is intact."""
    return report.data_crc_ok is False and report.chunks_ok == report.chunks_total


def _metadata_problem(report: ScanReport, problems: list[Problem], problem: str) -> None:
    problems.append(Problem(report.file, None, f"{mcap_io.LOG_METADATA} metadata", problem))


def _metadata_int(report: ScanReport, info: dict[str, str], key: str, problems: list[Problem]) -> int | None:
    """``int(info[key])``, or ``None`` (with a `Problem`) when it is missing or not an integer."""
    if key not in info:
        return None
    try:
        return int(info[key])
    except ValueError:
        _metadata_problem(report, problems, f"{key} {info[key]!r} is not an integer (a damaged record)")
        return None


def _layout_first(report: ScanReport) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """The schemas and channels to write: intact records over `_known_channels`, one channel per layout topic.

    ``report`` holds only records from intact chunks and a summary whose CRC matched; a layout topic that
    still appears under a second id (a record outside the chunks that parsed from damaged bytes) keeps the id
    `mcap_io.register_layout` gives it, which is the id its messages carry.
    """
    known_schemas, known_channels = _known_channels()
    schemas = dict(known_schemas) | report.schemas
    channels = dict(known_channels) | report.channels
    layout = {c.topic: cid for cid, c in known_channels.items()}
    for cid, channel in list(channels.items()):
        if channel.topic in layout and cid != layout[channel.topic] and layout[channel.topic] in channels:
            del channels[cid]
    return schemas, channels
