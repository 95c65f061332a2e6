"""Low-level MCAP record handling shared by the scene-log reader, checker and salvager.

`chunk_messages` decompresses one chunk record, checks its CRC and indexes its messages by log time and
channel without building a record object per message; `read_record` parses one record at a known offset;
`atomic_write` writes a file through a temporary file of its own (``<name>.<pid>-<random>.partial``) and a
rename. `scan_log` walks every record of a file (the magic, each record's length prefix, every chunk
decompressed and CRC-checked, the data-section and summary CRCs, the closing magic) into a `ScanReport` of
`Problem`s and intact records: the reader's diagnosis of a damaged file and the salvager's input.

Example:
    >>> import io
    >>> from mcap.writer import Writer
    >>> from explorevla_rl.scenes.mcap_records import MAGIC, chunk_messages
    >>> stream = io.BytesIO()
    >>> writer = Writer(stream)
    >>> writer.start()
    >>> channel = writer.register_channel(topic="/t", message_encoding="raw", schema_id=0)
    >>> writer.add_message(channel, log_time=7, data=b"hello", publish_time=7)
    >>> writer.finish()
    >>> data = stream.getvalue()
    >>> data[:8] == MAGIC
    True
    >>> start = data.index(b"\x06", 8 + 9 + 4 + 4)    # the chunk record after the header record
    >>> {t: {c: bytes(m) for c, m in msgs.items()} for t, msgs in chunk_messages(data[start:]).items()}
    {7: {1: b'hello'}}
"""

from __future__ import annotations

import errno
import io
import mmap
import os
import secrets
import shutil
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Message, Metadata, MetadataIndex, Schema
from mcap.stream_reader import breakup_chunk

from explorevla_rl.scenes.errors import SALVAGE_HINT, SceneFormatError

MAGIC = b"\x89MCAP0\r\n"
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
#: what a damaged chunk or message can raise while being parsed
DECODE_ERRORS = (
    McapError,
    ValueError,
    zstandard.ZstdError,
    struct.error,
    EOFError,
    IndexError,
    KeyError,
    OverflowError,
    MemoryError,
)


def footer_crcs(path: str | os.PathLike) -> str:
    """The CRCs an MCAP file stores of itself, as hex: its summary CRC (footer) and data-section CRC
    (``DataEnd``); ``""`` when the file has no readable footer. Reads about 60 bytes: a cheap fingerprint of
    the content (any rewrite changes them) for caches keyed on files.

    Example:
        >>> import io, tempfile
        >>> from mcap.writer import Writer
        >>> path = Path(tempfile.mkdtemp()) / "a.mcap"
        >>> with open(path, "wb") as fh:
        ...     w = Writer(fh); w.start(); w.finish()
        >>> len(footer_crcs(path)), footer_crcs(Path(tempfile.mkdtemp()) / "missing.mcap")
        (16, '')
    """
    try:
        with open(path, "rb") as fh:
            size = fh.seek(0, os.SEEK_END)
            footer_at = size - len(MAGIC) - FOOTER_BYTES
            if footer_at < len(MAGIC):
                return ""
            fh.seek(footer_at)
            tail = fh.read(FOOTER_BYTES)
            summary_start, _, summary_crc = struct.unpack_from("<QQI", tail, 9)
            data_end = (summary_start or footer_at) - (1 + 8 + 4)  # DataEnd: opcode, length, CRC
            data_crc = 0
            if len(MAGIC) <= data_end < footer_at:
                fh.seek(data_end)
                record = fh.read(1 + 8 + 4)
                if record[:1] == bytes([Opcode.DATA_END]):
                    (data_crc,) = struct.unpack_from("<I", record, 9)
    except (OSError, struct.error):
        return ""
    return f"{summary_crc:08x}{data_crc:08x}"


def atomic_write(path: Path, fill) -> None:
    """Call ``fill(stream)`` on a temporary file beside ``path``, fsync, then rename onto ``path`` (never
    half a file). The temporary name is unique (``<name>.<pid>-<random>.partial``), so writers of one path
    never write into each other's file. A full disk raises ``OSError`` (ENOSPC) naming ``path``; the
    temporary file is removed."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{secrets.token_hex(4)}.partial")
    written = 0
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies, as for open()
        with open(fd, "wb") as stream:
            try:
                fill(stream)
                stream.flush()
            finally:
                written = stream.tell()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except OSError as err:
        if err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        free = shutil.disk_usage(path.parent).free
        raise OSError(
            err.errno,
            f"no space left on the device while writing {path} ({written:,} bytes written, {free:,} free); "
            "free some space or write to another disk (the files already there are complete)",
            str(path),
        ) from err
    finally:
        if tmp.exists():
            tmp.unlink()


def read_record(buffer: bytes, file: str, offset: int, expected: int, *, record: str | None = None):
    """Parse the record starting at ``buffer[0]`` (opcode ``expected``) into its mcap record object.

    ``offset`` is where ``buffer`` starts in ``file`` and ``record`` names the record in errors (default: the
    opcode's name). Raises `SceneFormatError` naming the file, the record and the offset when the bytes are
    cut short, carry another opcode, or do not parse (a damaged length or string field).
    """
    kind = Opcode(expected).name.lower().replace("_", " ")
    where = record or f"{kind} record"

    def damaged(problem: str) -> SceneFormatError:
        return SceneFormatError(
            file, problem, offset=offset, record=where, hint=SALVAGE_HINT.format(file=file)
        )

    if len(buffer) < 9:
        raise damaged(f"{kind} record cut short: {len(buffer)} of at least 9 bytes")
    opcode, length = struct.unpack_from("<BQ", buffer, 0)
    if opcode != expected or 9 + length > len(buffer):
        raise damaged(
            f"expected a {Opcode(expected).name} record, found opcode 0x{opcode:02x} ({length} bytes)"
        )
    stream = ReadDataStream(io.BytesIO(buffer[9 : 9 + length]))
    kinds = {
        Opcode.CHUNK: Chunk,
        Opcode.METADATA: Metadata,
        Opcode.SCHEMA: Schema,
        Opcode.CHANNEL: Channel,
        Opcode.CHUNK_INDEX: ChunkIndex,
        Opcode.METADATA_INDEX: MetadataIndex,
    }
    try:
        if expected == Opcode.MESSAGE:
            return Message.read(stream, length)
        return kinds[expected].read(stream)
    except DECODE_ERRORS as err:  # UnicodeDecodeError is a ValueError; mcap's EndOfFile an McapError
        raise damaged(f"{kind} record unreadable ({type(err).__name__}: {err})") from err


def chunk_messages(
    buffer: bytes, *, validate_crc: bool = True, decompressor: zstandard.ZstdDecompressor | None = None
) -> dict[int, dict[int, memoryview]]:
    """Decompress the chunk record ``buffer`` (opcode first), check its CRC, and index its messages.

    Returns log time -> channel id -> message data (views into the decompressed chunk). The python mcap
    reader builds a record object per message; walking the 9-byte record headers with ``struct`` is faster.
    Raises ``ValueError`` (CRC, layout), ``struct.error`` or ``zstandard.ZstdError`` on a damaged chunk.
    """
    opcode, length = struct.unpack_from("<BQ", buffer, 0)
    if opcode != Opcode.CHUNK or 9 + length > len(buffer):
        raise ValueError(f"expected a chunk record, found opcode 0x{opcode:02x} of {length} bytes")
    _, _, raw_size, crc, name_len = struct.unpack_from("<QQQII", buffer, 9)
    compression = bytes(buffer[41 : 41 + name_len]).decode()
    (data_len,) = struct.unpack_from("<Q", buffer, 41 + name_len)
    data = memoryview(buffer)[49 + name_len : 49 + name_len + data_len]
    if len(data) != data_len:
        raise ValueError(f"chunk data cut short: {len(data)} of {data_len} bytes")
    if compression == "zstd":
        raw = (decompressor or zstandard.ZstdDecompressor()).decompress(data, max_output_size=raw_size)
    elif compression == "":
        raw = bytes(data)
    else:
        raise ValueError(f"chunk compression {compression!r} is not one this library writes (zstd)")
    if len(raw) != raw_size:
        raise ValueError(f"chunk decompressed to {len(raw)} bytes, its header says {raw_size}")
    if validate_crc and crc != 0 and zlib.crc32(raw) != crc:
        raise ValueError(f"chunk CRC mismatch: stored {crc:#010x}, computed {zlib.crc32(raw):#010x}")
    view, pos, out = memoryview(raw), 0, {}
    while pos < raw_size:
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        end = pos + 9 + length
        if end > raw_size:
            raise ValueError(f"record at byte {pos} of the chunk overruns it")
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time = struct.unpack_from("<HIQ", raw, pos + 9)
            out.setdefault(log_time, {})[channel_id] = view[pos + 9 + 22 : end]
        pos = end
    return out


# --------------------------------------------------------------------------------------------------
# the record walker (checker, salvager, and the reader's diagnosis of a file cut short)
_OPCODES = {int(op) for op in Opcode}


@dataclass
class Problem:
    """One damaged place in a file.

    Example:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "notes.mcap"
        >>> _ = path.write_text("not a scene log")
        >>> [problem] = scan_log(path).problems
        >>> problem.record, problem.offset
        ('magic', 0)
        >>> print(problem)
        /...notes.mcap: magic at byte offset 0: bad magic bytes: not an MCAP file
    """

    file: str
    offset: int | None
    record: str
    problem: str

    def __str__(self) -> str:
        where = f"byte offset {self.offset}" if self.offset is not None else "offset unknown"
        return f"{self.file}: {self.record} at {where}: {self.problem}"


@dataclass
class ScanReport:
    """What a linear scan of one file found (``messages``, ``schemas``... only from intact records).

    Example:
        >>> import tempfile
        >>> from explorevla_rl.scenes import mcap_io
        >>> from explorevla_rl.scenes.scene import Scene
        >>> path = os.path.join(tempfile.mkdtemp(), "log.mcap")
        >>> mcap_io.write_log(path, [Scene.blank(token="a"), Scene.blank(token="b")], log_name="log")
        >>> report = scan_log(path)
        >>> report.chunks_ok, report.chunks_total, report.data_crc_ok, report.first_problem
        (1, 1, True, None)
        >>> os.truncate(path, report.size - 8)  # lose the closing magic bytes
        >>> report = scan_log(path)
        >>> report.chunks_ok, report.chunks_total, report.data_crc_ok, report.first_problem.record
        (1, 1, True, 'closing magic')
    """

    file: str
    size: int
    problems: list[Problem] = field(default_factory=list)
    chunks_total: int = 0
    chunks_ok: int = 0
    messages: list[Message] = field(default_factory=list)
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: the data-section CRC in ``DataEnd`` matched (``None``: not stored, or the file ends before it)
    data_crc_ok: bool | None = None
    #: Schema / Channel records of the summary section, merged into ``schemas`` / ``channels`` only once the
    #: footer's summary CRC matches them (a damaged summary can carry a changed id, name or topic)
    summary_schemas: dict[int, Schema] = field(default_factory=dict)
    summary_channels: dict[int, Channel] = field(default_factory=dict)

    @property
    def first_problem(self) -> Problem | None:
        return self.problems[0] if self.problems else None


def _parse(opcode: int, body: bytes):
    stream = ReadDataStream(io.BytesIO(body))
    kinds = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata, Opcode.CHUNK: Chunk}
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    return kinds[opcode].read(stream)


def scan_log(path: str | os.PathLike, *, collect: bool = False) -> ScanReport:
    """Walk every record of ``path``; with ``collect`` keep the records of intact chunks for salvage."""
    path = Path(path)
    file = str(path)
    size = path.stat().st_size
    report = ScanReport(file=file, size=size)
    if size == 0:
        report.problems.append(Problem(file, 0, "header", "the file is empty"))
        return report
    with open(path, "rb") as stream, mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ) as data:
        _scan(data, report, collect)
    return report


def _scan(data, report: ScanReport, collect: bool) -> None:
    file, size, add = report.file, report.size, report.problems.append
    if data[:8] != MAGIC:
        add(Problem(file, 0, "magic", "bad magic bytes: not an MCAP file"))
        return
    pos, in_summary, summary_start, footer_seen, data_problem = 8, False, None, False, False
    while pos < size:
        if size - pos < 9:
            add(
                Problem(
                    file,
                    pos,
                    "record header",
                    f"the file was cut short: {size - pos} bytes left where a 9-byte record header starts",
                )
            )
            return
        opcode, length = struct.unpack_from("<BQ", data, pos)
        name = Opcode(opcode).name if opcode in _OPCODES else f"0x{opcode:02x}"
        if opcode not in _OPCODES:
            add(
                Problem(
                    file,
                    pos,
                    "record",
                    f"unknown record opcode {name}: a damaged byte, or a damaged length in the record before",
                )
            )
            return
        end = pos + 9 + length
        if end > size:
            add(
                Problem(
                    file,
                    pos,
                    f"{name.lower()} record",
                    f"the file was cut short: the record needs {length} bytes, "
                    f"the file ends {size - pos - 9} bytes after its header",
                )
            )
            return
        body = bytes(data[pos + 9 : end])
        if opcode == Opcode.CHUNK:
            number = report.chunks_total
            report.chunks_total += 1
            try:
                records = breakup_chunk(_parse(opcode, body), validate_crc=True)
            except DECODE_ERRORS as err:
                add(Problem(file, pos, f"chunk {number}", f"damaged chunk ({type(err).__name__}: {err})"))
                data_problem = True
            else:
                report.chunks_ok += 1
                if collect:
                    for record in records:
                        _keep(report, record)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.MESSAGE):
            try:
                record = _parse(opcode, body)
            except DECODE_ERRORS as err:
                add(Problem(file, pos, f"{name.lower()} record", f"unreadable ({err})"))
                data_problem = data_problem or not in_summary
            else:
                if collect or opcode == Opcode.METADATA:
                    _keep(report, record, in_summary=in_summary)
        elif opcode == Opcode.DATA_END:
            (stored,) = struct.unpack_from("<I", data, pos + 9)
            report.data_crc_ok = None if stored == 0 else stored == zlib.crc32(data[:pos])
            if report.data_crc_ok is False and not data_problem:
                add(
                    Problem(
                        file,
                        pos,
                        "data section",
                        "data-section CRC mismatch: a byte between the start of "
                        "the file and this offset changed (header, metadata or "
                        "an index record)",
                    )
                )
            in_summary, summary_start = True, end
        elif opcode == Opcode.FOOTER:
            footer_seen = True
            start, _, stored = struct.unpack_from("<QQI", data, pos + 9)
            crc_from = start if start else summary_start
            checkable = stored != 0 and crc_from is not None
            summary_ok = checkable and stored == zlib.crc32(data[crc_from : pos + 25])
            if checkable and not summary_ok:
                add(
                    Problem(
                        file,
                        crc_from,
                        "summary",
                        "summary CRC mismatch: the index at the end of the file is damaged",
                    )
                )
            if summary_ok:  # records from the data section (CRC-checked chunks) come first
                for sid, schema in report.summary_schemas.items():
                    report.schemas.setdefault(sid, schema)
                for cid, channel in report.summary_channels.items():
                    report.channels.setdefault(cid, channel)
            if data[end:] != MAGIC:
                add(
                    Problem(
                        file,
                        end,
                        "closing magic",
                        f"expected the 8 magic bytes after the footer, found {size - end} other bytes",
                    )
                )
            return
        pos = end
    if not footer_seen:
        add(Problem(file, size, "footer", "the file was cut short: it ends without a footer"))


def _keep(report: ScanReport, record, *, in_summary: bool = False) -> None:
    if isinstance(record, Message):
        if not in_summary:
            report.messages.append(record)
    elif isinstance(record, Schema):
        (report.summary_schemas if in_summary else report.schemas).setdefault(record.id, record)
    elif isinstance(record, Channel):
        (report.summary_channels if in_summary else report.channels).setdefault(record.id, record)
    elif isinstance(record, Metadata):
        report.metadata.setdefault(record.name, dict(record.metadata))
