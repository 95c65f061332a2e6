"""Low-level MCAP record handling shared by the scene-log reader, checker and salvager.

`chunk_messages` decompresses one chunk record, checks its CRC and indexes its messages by log time and
channel without building a record object per message; `read_record` parses one record at a known offset;
`atomic_write` writes a file through a temporary file of its own (``<name>.<pid>-<random>.partial``) and a
rename.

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
import os
import secrets
import shutil
import struct
import zlib
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Message, Metadata, MetadataIndex, Schema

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
