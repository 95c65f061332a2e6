"""One MCAP file per log: write scenes durably, read them back exactly, one at a time or all.

File layout (format version `FORMAT_VERSION`):
    * metadata ``explorevla_rl/log`` (``format_version``, ``log_name``, ``num_scenes``) and
      ``explorevla_rl/scenes`` (``tokens`` and ``log_time_ns`` as JSON lists, in write order);
    * training channels ``/explorevla/scene`` (``explorevla_rl.v1.SceneState``) and ``/explorevla/sensors``
      (``explorevla_rl.v1.SceneSensors``), see `explorevla_rl.scenes.proto.scene_v1`;
    * viewer channels ``/tf``, ``/agents``, ``/camera/front`` (Foxglove schemas), see `proto.viewer`;
    * zstd chunks of about 1 MiB with CRCs, chunk and message indexes, a summary, a data-section CRC.
Every message of one scene has the same log time: the scene's ``timestamp_us`` in ns, made strictly
increasing within the file (a scene whose timestamp is not later than the previous one's gets the previous
time + 1 ns), so a log time names one scene. Files hold no wall-clock time: the same scenes give the same
bytes. Writes go to a temporary file of their own (``<path>.<pid>-<random>.partial``) and are renamed into
place after ``fsync``: a file at ``path`` is always complete.

Example:
    >>> import tempfile, os, torch
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.mcap_io import write_log, read_log, LogReader
    >>> a = Scene.blank(num_agents=2, token="a", image_hw=(4, 6)); a.timestamp_us = torch.tensor(1_000)
    >>> b = Scene.blank(num_polygons=3, token="b"); b.timestamp_us = torch.tensor(2_000)
    >>> path = os.path.join(tempfile.mkdtemp(), "log.mcap")
    >>> write_log(path, [a, b], log_name="log")
    >>> [s.token for s in read_log(path)]
    ['a', 'b']
    >>> with LogReader(path) as reader:
    ...     reader.tokens, reader.read("b").polygon_xy.shape
    (['a', 'b'], torch.Size([3, 4, 2]))
"""

from __future__ import annotations

import itertools
import json
import os
import struct
import zlib
from collections import OrderedDict
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path

import torch
import zstandard
from google.protobuf.message import DecodeError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, MetadataIndex, Schema
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from explorevla_rl import __version__
from explorevla_rl.scenes.errors import SALVAGE_HINT, SceneFormatError
from explorevla_rl.scenes.mcap_records import (
    DECODE_ERRORS,
    FOOTER_BYTES,
    MAGIC,
    atomic_write,
    chunk_messages,
    read_record,
    scan_log,
)
from explorevla_rl.scenes.proto import scene_v1, viewer
from explorevla_rl.scenes.proto.codec import decode_scene, encode_scene
from explorevla_rl.scenes.scene import FORMAT_VERSION, Scene

CHUNK_SIZE_BYTES = 1 << 20
LOG_METADATA = "explorevla_rl/log"
SCENES_METADATA = "explorevla_rl/scenes"
STATE_TOPIC, SENSORS_TOPIC = "/explorevla/scene", "/explorevla/sensors"
LIBRARY = f"explorevla-rl/{__version__}"
DATA_END_BYTES = 1 + 8 + 4  # opcode, length, data-section CRC


# --------------------------------------------------------------------------------------------------
# layout: the schemas and channels every log has, registered in this order (so their ids are fixed)
def channel_layout() -> list[tuple[str, str, bytes]]:
    """``(topic, schema name, schema data)`` for every channel, in registration order."""
    ours = scene_v1.file_descriptor_set()
    out = [(STATE_TOPIC, scene_v1.SCENE_STATE_NAME, ours), (SENSORS_TOPIC, scene_v1.SCENE_SENSORS_NAME, ours)]
    for topic, cls in viewer.VIEWER_CHANNELS.items():
        fds = build_file_descriptor_set(cls).SerializeToString(deterministic=True)
        out.append((topic, cls.DESCRIPTOR.full_name, fds))
    return out


def register_layout(writer: Writer) -> dict[str, int]:
    """Register the schemas and channels of a scene log on ``writer``; returns topic -> channel id."""
    channels = {}
    for topic, name, data in channel_layout():
        schema_id = writer.register_schema(name=name, encoding="protobuf", data=data)
        channels[topic] = writer.register_channel(
            topic=topic, message_encoding="protobuf", schema_id=schema_id
        )
    return channels


def open_writer(stream) -> Writer:
    """An MCAP writer with the settings of every scene log (zstd 1 MiB chunks, all indexes, all CRCs)."""
    writer = Writer(
        stream,
        chunk_size=CHUNK_SIZE_BYTES,
        compression=CompressionType.ZSTD,
        index_types=IndexType.ALL,
        enable_crcs=True,
        enable_data_crcs=True,
    )
    writer.start(profile="", library=LIBRARY)
    return writer


# --------------------------------------------------------------------------------------------------
# encoding
def check_scene(scene: Scene, file: str | None) -> None:
    """Raise `SceneFormatError` unless ``scene`` is one consistent scene with the dtypes the format stores."""
    if not isinstance(scene, Scene) or scene.batch_dims != 0:
        raise SceneFormatError(
            file,
            f"expected one unbatched Scene, got {type(scene).__name__} {getattr(scene, 'batch_size', '')}",
            hint="index a batch: scenes[i]",
        )
    try:
        scene.validate()
    except ValueError as err:
        raise SceneFormatError(
            file,
            str(err),
            record=f"scene {scene.token!r}",
            hint="fix the scene's arrays so every field of an axis has one size",
        ) from err
    for _, name, dtype in scene_v1.STATE_TENSORS + scene_v1.SENSOR_TENSORS:
        value = getattr(scene, name)
        if not isinstance(value, torch.Tensor) or value.dtype != dtype:
            got = value.dtype if isinstance(value, torch.Tensor) else type(value).__name__
            raise SceneFormatError(
                file,
                f"field {name!r} has dtype {got}, the format stores {dtype}",
                record=f"scene {scene.token!r}",
                hint=f"convert it with .to({dtype})",
            )


# --------------------------------------------------------------------------------------------------
# writing
def log_times_ns(scenes: Sequence[Scene]) -> list[int]:
    """Strictly increasing log times (ns) of ``scenes`` in order, following their ``timestamp_us``."""
    out, previous = [], -1
    for scene in scenes:
        t = max(int(scene.timestamp_us) * 1000, previous + 1, 0)
        out.append(t)
        previous = t
    return out


def write_log(path: str | os.PathLike, scenes: Sequence[Scene], *, log_name: str) -> None:
    """Write ``scenes`` (unbatched, in order) as one MCAP log at ``path``, atomically.

    Raises `SceneFormatError` naming the scene when a scene is inconsistent (``Scene.validate``), has a field
    of the wrong dtype, belongs to another log or repeats a token.
    """
    path = Path(path)
    if isinstance(scenes, Scene):
        scenes = [scenes] if scenes.batch_dims == 0 else [scenes[i] for i in range(scenes.batch_size[0])]
    scenes = list(scenes)
    tokens = []
    for scene in scenes:
        check_scene(scene, str(path))
        if scene.log_name not in ("", log_name):
            raise SceneFormatError(
                str(path),
                f"scene {scene.token!r} belongs to log {scene.log_name!r}, not {log_name!r}",
                hint="write one file per log_name",
            )
        tokens.append(str(scene.token))
    if len(set(tokens)) != len(tokens):
        dup = sorted({t for t in tokens if tokens.count(t) > 1})
        raise SceneFormatError(
            str(path), f"tokens repeat within the log: {dup[:5]}", hint="give every scene its own token"
        )
    times = log_times_ns(scenes)

    def fill(stream) -> None:
        writer = open_writer(stream)
        channels = register_layout(writer)
        writer.add_metadata(
            LOG_METADATA,
            {
                "format_version": str(FORMAT_VERSION),
                "log_name": log_name,
                "num_scenes": str(len(scenes)),
                "library": LIBRARY,
            },
        )
        writer.add_metadata(SCENES_METADATA, {"tokens": json.dumps(tokens), "log_time_ns": json.dumps(times)})
        for sequence, (scene, t) in enumerate(zip(scenes, times)):
            state, sensors = encode_scene(scene)
            writer.add_message(
                channels[STATE_TOPIC], log_time=t, data=state, publish_time=t, sequence=sequence
            )
            writer.add_message(
                channels[SENSORS_TOPIC], log_time=t, data=sensors, publish_time=t, sequence=sequence
            )
            for topic, data in viewer.viewer_messages(scene, log_time_ns=t):
                writer.add_message(channels[topic], log_time=t, data=data, publish_time=t, sequence=sequence)
        writer.finish()

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, fill)


# --------------------------------------------------------------------------------------------------
# reading
def _scene_index_problem(tokens: object, times_ns: object, num_scenes: str | None) -> str | None:
    """What is wrong with a scene index read from the metadata (``None`` when it is consistent)."""
    if not (isinstance(tokens, list) and all(isinstance(t, str) for t in tokens)):
        return f"tokens is not a list of strings: {str(tokens)[:80]}"
    if not (isinstance(times_ns, list) and all(type(t) is int for t in times_ns)):
        return f"log_time_ns is not a list of integers: {str(times_ns)[:80]}"
    if len(tokens) != len(times_ns):
        return f"{len(tokens)} tokens but {len(times_ns)} log times"
    if len(set(tokens)) != len(tokens):
        return "a token appears twice"
    if num_scenes is not None and num_scenes != str(len(tokens)):
        return f"the log metadata says {num_scenes!r} scenes, the index lists {len(tokens)}"
    return None


class LogReader:
    """Random access to the scenes of one log file, CRCs checked.

    Opening reads the footer, checks the summary CRC, reads the summary and the metadata, and refuses a file
    of a newer format version or without the training channels. ``read(token)`` decompresses only the
    chunk(s) holding that scene (the last few decoded chunks are kept). A reader keeps its file open: reuse
    one per file; it reopens the file by itself in a forked worker.

    Example:
        >>> import tempfile, os
        >>> from explorevla_rl.scenes.scene import Scene
        >>> path = os.path.join(tempfile.mkdtemp(), "one.mcap")
        >>> write_log(path, [Scene.blank(token="x")], log_name="one")
        >>> reader = LogReader(path)
        >>> len(reader), reader.log_name, reader.format_version, reader.read("x").token
        (1, 'one', 1, 'x')
        >>> reader.close()
    """

    def __init__(
        self, path: str | os.PathLike, *, validate_crcs: bool = True, cached_chunks: int = 4
    ) -> None:
        self.path = Path(path)
        self.file = str(self.path)
        self.validate_crcs = validate_crcs
        self._cached_chunks = cached_chunks
        self._chunks: OrderedDict[int, dict[int, dict[int, memoryview]]] = OrderedDict()
        self._stream = None
        self._pid = None
        self._zstd: tuple[int, zstandard.ZstdDecompressor] | None = None
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    # ---------------------------------------------------------------------------------------------
    def _handle(self):
        if self._stream is None or self._pid != os.getpid():
            self._stream = open(self.path, "rb")  # noqa: SIM115  (held for the reader's life)
            self._pid = os.getpid()
        return self._stream

    def _read_at(self, offset: int, size: int) -> bytes:
        return os.pread(self._handle().fileno(), size, offset)  # no shared file position: thread-safe

    def _damaged(
        self, problem: str, *, offset: int | None = None, record: str | None = None
    ) -> SceneFormatError:
        return SceneFormatError(
            self.file, problem, offset=offset, record=record, hint=SALVAGE_HINT.format(file=self.file)
        )

    def _open(self) -> None:
        if not self.path.is_file():
            raise SceneFormatError(
                self.file, "no such file", hint="check the path (or the dataset's index.json)"
            )
        size = self.path.stat().st_size
        if self._read_at(0, 8) != MAGIC:
            raise SceneFormatError(
                self.file,
                "not an MCAP file (bad magic bytes at the start)",
                offset=0,
                hint="pass a scene log written by explorevla-rl (.mcap)",
            )
        footer_at = size - 8 - FOOTER_BYTES
        tail = self._read_at(footer_at, FOOTER_BYTES + 8) if footer_at > 8 else b""
        if len(tail) != FOOTER_BYTES + 8 or tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
            first = scan_log(self.path).first_problem
            offset, record = (first.offset, first.record) if first else (size, "footer")
            raise self._damaged(
                f"the file ends before its footer ({size} bytes): it was cut short (a writer "
                f"died or a copy stopped); first bad record: {first.problem if first else '?'}",
                offset=offset,
                record=record,
            )
        summary_start, _summary_offset_start, summary_crc = struct.unpack_from("<QQI", tail, 9)
        if not 8 < summary_start <= footer_at:
            raise self._damaged(
                f"footer points the summary at byte {summary_start}", offset=footer_at, record="footer"
            )
        self._summary_start = summary_start
        summary = self._read_at(summary_start, footer_at - summary_start)
        crc = zlib.crc32(tail[: 1 + 8 + 8 + 8], zlib.crc32(summary))
        if summary_crc != 0 and crc != summary_crc:
            raise self._damaged(
                "summary CRC mismatch: the index at the end of the file is damaged",
                offset=summary_start,
                record="summary",
            )
        self._parse_summary(summary, summary_start)
        self._read_metadata()

    def _parse_summary(self, summary: bytes, start: int) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[ChunkIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        kinds = {Opcode.SCHEMA: self.schemas, Opcode.CHANNEL: self.channels}
        pos = 0
        while pos < len(summary):
            if pos + 9 > len(summary):
                raise self._damaged("summary record header cut short", offset=start + pos, record="summary")
            opcode, length = struct.unpack_from("<BQ", summary, pos)
            if pos + 9 + length > len(summary):
                raise self._damaged(
                    "summary record overruns the summary", offset=start + pos, record="summary"
                )
            if opcode in kinds or opcode in (Opcode.CHUNK_INDEX, Opcode.METADATA_INDEX):
                record = read_record(
                    summary[pos : pos + 9 + length], self.file, start + pos, opcode, record="summary"
                )
                if opcode == Opcode.CHUNK_INDEX:
                    self.chunk_indexes.append(record)
                elif opcode == Opcode.METADATA_INDEX:
                    self.metadata_indexes.append(record)
                else:
                    kinds[opcode][record.id] = record
            pos += 9 + length
        self.chunk_indexes.sort(key=lambda c: c.chunk_start_offset)
        topics = {c.topic: c for c in self.channels.values()}
        for topic, name in (
            (STATE_TOPIC, scene_v1.SCENE_STATE_NAME),
            (SENSORS_TOPIC, scene_v1.SCENE_SENSORS_NAME),
        ):
            channel = topics.get(topic)
            if channel is None:
                raise SceneFormatError(
                    self.file,
                    f"missing channel {topic!r} (schema {name})",
                    record="summary",
                    hint="the file lacks scene data; regenerate it with write_log / write_dataset",
                )
            schema = self.schemas.get(channel.schema_id)
            if schema is None or schema.name != name:
                raise SceneFormatError(
                    self.file,
                    f"channel {topic!r} has schema {schema.name if schema else None!r}, expected {name!r}",
                    record="summary",
                    hint="regenerate the file with write_log",
                )
        self._state_id, self._sensors_id = topics[STATE_TOPIC].id, topics[SENSORS_TOPIC].id

    def _read_metadata(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        for index in self.metadata_indexes:
            record = read_record(
                self._read_at(index.offset, index.length),
                self.file,
                index.offset,
                Opcode.METADATA,
                record="metadata",
            )
            self.metadata[record.name] = dict(record.metadata)
        info = self.metadata.get(LOG_METADATA)
        if info is None or SCENES_METADATA not in self.metadata:
            raise SceneFormatError(
                self.file,
                f"no {LOG_METADATA!r} / {SCENES_METADATA!r} metadata: not a scene log of explorevla-rl",
                record="metadata",
                hint="write scene logs with explorevla_rl.scenes.write_log",
            )
        try:
            self.format_version = int(info["format_version"])
            scenes = self.metadata[SCENES_METADATA]
            self.tokens: list[str] = json.loads(scenes["tokens"])
            self.log_times_ns: list[int] = json.loads(scenes["log_time_ns"])
        except (KeyError, ValueError, RecursionError) as err:  # RecursionError: JSON nested too deep
            raise SceneFormatError(
                self.file,
                f"metadata unreadable: {err}",
                record="metadata",
                hint=SALVAGE_HINT.format(file=self.file),
            ) from err
        if self.format_version > FORMAT_VERSION:
            raise SceneFormatError(
                self.file,
                f"file {self.file} was written with format version "
                f"{self.format_version}, this library reads <= {FORMAT_VERSION}",
                record="metadata",
                hint="upgrade explorevla-rl",
            )
        problem = _scene_index_problem(self.tokens, self.log_times_ns, info.get("num_scenes"))
        if problem:
            raise self._damaged(f"scene index in the metadata is damaged: {problem}", record="metadata")
        self.log_name = info.get("log_name", "")
        self._time_of = dict(zip(self.tokens, self.log_times_ns))

    def _data_section_crc_mismatch(self) -> bool:
        """Whether the data-section CRC in ``DataEnd`` (just before the summary) disagrees with the bytes.

        Reads the whole data section: only called on the error path, to tell a damaged scene index from a
        token the log never held. ``False`` when the file stores no such CRC.
        """
        data_end = self._summary_start - DATA_END_BYTES
        record = self._read_at(data_end, DATA_END_BYTES) if data_end >= len(MAGIC) else b""
        if len(record) != DATA_END_BYTES or record[0] != Opcode.DATA_END:
            return True  # the footer points the summary where no DataEnd record precedes it
        (stored,) = struct.unpack_from("<I", record, 9)
        if stored == 0:
            return False
        crc, block = 0, 1 << 22
        for start in range(0, data_end, block):
            crc = zlib.crc32(self._read_at(start, min(block, data_end - start)), crc)
        return crc != stored

    # ---------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.tokens)

    def __contains__(self, token: object) -> bool:
        return token in self._time_of

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._stream is not None and self._pid == os.getpid():
            self._stream.close()
        self._stream = None
        self._chunks.clear()

    def _chunk(self, number: int) -> dict[int, dict[int, memoryview]]:
        """Messages of chunk ``number`` (in offset order): log time -> channel id -> message data."""
        if number in self._chunks:
            self._chunks.move_to_end(number)
            return self._chunks[number]
        index = self.chunk_indexes[number]
        buffer = self._read_at(index.chunk_start_offset, index.chunk_length)
        try:
            by_time = chunk_messages(
                buffer, validate_crc=self.validate_crcs, decompressor=self._decompressor()
            )
        except DECODE_ERRORS as err:
            raise self._damaged(
                f"chunk {number} is damaged ({err})",
                offset=index.chunk_start_offset,
                record=f"chunk {number} of {len(self.chunk_indexes)}",
            ) from err
        self._chunks[number] = by_time
        while len(self._chunks) > self._cached_chunks:
            self._chunks.popitem(last=False)
        return by_time

    def _decompressor(self) -> zstandard.ZstdDecompressor:
        if self._zstd is None or self._zstd[0] != os.getpid():
            self._zstd = (os.getpid(), zstandard.ZstdDecompressor())
        return self._zstd[1]

    def _chunks_at(self, log_time_ns: int) -> list[int]:
        return [
            i
            for i, c in enumerate(self.chunk_indexes)
            if c.message_start_time <= log_time_ns <= c.message_end_time
        ]

    def _decode(self, token: str, found: dict[int, memoryview], offset: int | None) -> Scene:
        for channel_id, topic in ((self._state_id, STATE_TOPIC), (self._sensors_id, SENSORS_TOPIC)):
            if channel_id not in found:
                raise SceneFormatError(
                    self.file,
                    f"scene {token!r} has no message on channel {topic!r}",
                    record=f"scene {token!r}",
                    offset=offset,
                    hint=SALVAGE_HINT.format(file=self.file),
                )
        try:
            scene = decode_scene(found[self._state_id], found[self._sensors_id])
            scene.validate()
        except (ValueError, TypeError, DecodeError) as err:
            raise SceneFormatError(
                self.file,
                f"scene unreadable: {err}",
                record=f"scene {token!r}",
                offset=offset,
                hint=SALVAGE_HINT.format(file=self.file),
            ) from err
        if scene.token != token:
            raise SceneFormatError(
                self.file,
                f"the message at the time of scene {token!r} holds {scene.token!r}",
                record=f"scene {token!r}",
                offset=offset,
                hint=SALVAGE_HINT.format(file=self.file),
            )
        return scene

    def read(self, token: str) -> Scene:
        """The scene ``token``.

        Raises ``KeyError`` (naming the file and some of its tokens) if the log has no such scene, and
        `SceneFormatError` if ``token`` is missing from an index whose data-section CRC fails (the index
        was damaged) or its chunk or messages are damaged.
        """
        if token not in self._time_of:
            if self._data_section_crc_mismatch():
                raise self._damaged(
                    f"no scene {token!r} in the scene index, and the data-section CRC does not match: the "
                    "index (or another record outside the chunks) is damaged and may have lost that scene",
                    record="metadata",
                )
            some = ", ".join(map(repr, self.tokens[:3])) + (", ..." if len(self.tokens) > 3 else "")
            raise KeyError(
                f"{self.file}: no scene {token!r} in this log; pass one of its {len(self.tokens)} tokens "
                f"({some}; LogReader.tokens lists them all)"
            )
        t = self._time_of[token]
        found: dict[int, memoryview] = {}
        numbers = self._chunks_at(t)
        for number in numbers:
            found.update(self._chunk(number).get(t, {}))
        offset = self.chunk_indexes[numbers[0]].chunk_start_offset if numbers else None
        return self._decode(token, found, offset)

    def __iter__(self) -> Iterator[Scene]:
        return self.scenes()

    def scenes(self, tokens: Collection[str] | None = None) -> Iterator[Scene]:
        """The scenes (all, or those in ``tokens``) in write order, reading each chunk once, front to back.

        A scene is decoded as soon as no later chunk can hold part of it, so memory stays at a few chunks.
        """
        order = list(zip(self.tokens, self.log_times_ns))
        if any(a[1] >= b[1] for a, b in itertools.pairwise(order)):  # not from write_log: no streaming
            order.sort(key=lambda item: item[1])
        # the earliest time any chunk from k on can hold, for each k (chunks are in file order)
        later_start = [c.message_start_time for c in self.chunk_indexes] + [1 << 64]
        for k in range(len(self.chunk_indexes) - 1, -1, -1):
            later_start[k] = min(later_start[k], later_start[k + 1])
        pending: dict[int, dict[int, memoryview]] = {}
        first_offset: dict[int, int] = {}
        position = 0
        for number, index in enumerate(self.chunk_indexes):
            for t, found in self._chunk(number).items():
                pending.setdefault(t, {}).update(found)
                first_offset.setdefault(t, index.chunk_start_offset)
            while position < len(order) and order[position][1] < later_start[number + 1]:
                token, t = order[position]
                position += 1
                found = pending.pop(t, {})
                if tokens is None or token in tokens:
                    yield self._decode(token, found, first_offset.get(t))
        for token, t in order[position:]:  # indexed scenes with no message at all
            if tokens is None or token in tokens:
                yield self._decode(token, pending.pop(t, {}), first_offset.get(t))

    def read_all(self) -> list[Scene]:
        return list(self)


def read_log(path: str | os.PathLike, *, validate_crcs: bool = True) -> list[Scene]:
    """Every scene of the log at ``path``, in write order (raises `SceneFormatError` on a damaged file)."""
    with LogReader(path, validate_crcs=validate_crcs) as reader:
        return reader.read_all()
