"""Hypothesis strategies that damage a file's bytes the ways real files get damaged.

A mutation is one of: a flipped bit, a byte set to 0x00 / 0xff / anything, a cut (truncation), random bytes
inserted, a range deleted, a range zeroed, a range overwritten with random bytes, or the whole file replaced
(empty, random bytes, random bytes after the MCAP magic). `damaged` draws one to three of them and returns the
damaged bytes with a description precise enough to rebuild the input by hand (``"flip byte 1234 ^ 0x04"``).

Offsets are drawn uniformly over the file or near a structural offset given by the caller (record headers,
CRC fields, the footer): that is where a single flip changes a length, an opcode or a CRC, the places a
reader is most likely to mishandle.

Example:
    >>> from hypothesis import given, settings
    >>> seen = []
    >>> @settings(max_examples=5, database=None, derandomize=True)
    ... @given(damaged(b"0123456789", boundaries=[4]))
    ... def probe(case):
    ...     seen.append(case)
    >>> probe()
    >>> all(isinstance(data, bytes) and isinstance(text, str) for data, text in seen)
    True
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

from hypothesis import strategies as st

MCAP_MAGIC = b"\x89MCAP0\r\n"
_MAX_RUN = 64  # longest inserted / deleted / zeroed run, in bytes


def mcap_boundaries(data: bytes) -> list[int]:
    """Offsets of every top-level MCAP record header in ``data`` and of the fields just after it.

    Walks the ``opcode (1 byte) | length (8 bytes)`` prefixes from the end of the magic; stops at the first
    prefix that overruns the file (the list is still useful on a damaged file).
    """
    out, pos = [0], len(MCAP_MAGIC)
    while pos + 9 <= len(data):
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        out += [pos, pos + 1, pos + 9]  # opcode, length, first field of the record
        if pos + 9 + length > len(data):
            break
        pos += 9 + length
    out += [
        max(len(data) - 8 - 29, 0),
        max(len(data) - 8 - 4, 0),
        max(len(data) - 8, 0),
    ]  # footer, CRC, magic
    return sorted({o for o in out if 0 <= o < max(len(data), 1)})


def _offset(size: int, boundaries: Sequence[int]) -> st.SearchStrategy[int]:
    uniform = st.integers(0, max(size - 1, 0))
    near = [b for b in boundaries if b < size]
    if not near:
        return uniform
    structural = st.tuples(st.sampled_from(near), st.integers(0, 24)).map(
        lambda p: min(p[0] + p[1], size - 1)
    )
    return st.one_of(uniform, structural)


@st.composite
def mutation(draw, data: bytes, boundaries: Sequence[int] = ()) -> tuple[bytes, str]:
    """One damage to ``data``: ``(damaged bytes, description)``."""
    size = len(data)
    kinds = ["truncate", "insert", "empty", "random"] + (
        ["flip", "set", "delete", "zero", "overwrite"] if size else []
    )
    kind = draw(st.sampled_from(kinds))
    if kind == "empty":
        return b"", "replace the file by 0 bytes"
    if kind == "random":
        body = draw(st.binary(min_size=0, max_size=256))
        prefix = draw(st.sampled_from([b"", MCAP_MAGIC]))
        return (
            prefix + body,
            f"replace the file by {prefix!r} + {len(body)} random bytes {body[:16].hex()}...",
        )
    if kind == "truncate":
        keep = draw(st.one_of(st.integers(0, max(size - 1, 0)), _offset(size, boundaries)))
        return data[:keep], f"cut the file to its first {keep} bytes (of {size})"
    offset = draw(_offset(size, boundaries)) if size else 0
    if kind == "flip":
        mask = draw(st.one_of(st.sampled_from([1 << k for k in range(8)]), st.integers(1, 255)))
        out = bytearray(data)
        out[offset] ^= mask
        return bytes(out), f"flip byte {offset} ^ 0x{mask:02x}"
    if kind == "set":
        value = draw(st.one_of(st.sampled_from([0x00, 0xFF]), st.integers(0, 255)))
        out = bytearray(data)
        out[offset] = value
        return bytes(out), f"set byte {offset} to 0x{value:02x}"
    if kind == "insert":
        extra = draw(st.binary(min_size=1, max_size=_MAX_RUN))
        return data[:offset] + extra + data[offset:], f"insert {len(extra)} bytes {extra.hex()} at {offset}"
    length = draw(st.integers(1, _MAX_RUN))
    end = min(offset + length, size)
    if kind == "delete":
        return data[:offset] + data[end:], f"delete bytes {offset}..{end}"
    if kind == "zero":
        return data[:offset] + bytes(end - offset) + data[end:], f"zero bytes {offset}..{end}"
    noise = draw(st.binary(min_size=end - offset, max_size=end - offset))
    return data[:offset] + noise + data[end:], f"overwrite bytes {offset}..{end} with {noise.hex()}"


@st.composite
def damaged(draw, data: bytes, boundaries: Sequence[int] = (), max_steps: int = 3) -> tuple[bytes, str]:
    """One to ``max_steps`` mutations applied in turn: ``(damaged bytes, "step; step; ...")``."""
    steps = []
    for _ in range(draw(st.integers(1, max_steps))):
        data, text = draw(mutation(data, boundaries))
        steps.append(text)
    return data, "; ".join(steps)


_WRONG_VALUES = (
    None,
    "x",
    "",
    0,
    -1,
    1.5,
    True,
    [],
    {},
    [[1.0, 2.0]],
    [None],
    10**9,
    10**30,
    math.nan,
    math.inf,
    -math.inf,
)


@st.composite
def case_edit(draw, case: dict) -> tuple[list, str, object, str]:
    """A place in a JSON ``case`` and what to do there: ``(path, op, value, description)``.

    The place is found by a random walk from the root (a dict key, or the first, middle or last item of a
    list), stopping at a leaf or by chance; ``op`` is ``delete``, ``replace`` (by a value of a wrong type,
    NaN, inf, a huge int), ``shorten`` or ``extend`` (a list one item shorter or longer).
    """
    path, node = [], case
    while True:
        if isinstance(node, dict):
            key = draw(st.sampled_from(sorted(node)))
        else:
            key = draw(st.sampled_from(sorted({0, len(node) // 2, len(node) - 1})))
        path.append(key)
        child = node[key]
        if not isinstance(child, dict | list) or not child or draw(st.booleans()):
            break
        node = child
    target = node[path[-1]]
    ops = ["delete", "replace"] + (["shorten", "extend"] if isinstance(target, list) else [])
    op = draw(st.sampled_from(ops))
    value = draw(st.sampled_from(_WRONG_VALUES)) if op == "replace" else None
    where = "".join(f"[{k!r}]" for k in path)
    text = {
        "delete": f"delete case{where}",
        "replace": f"set case{where} = {value!r}",
        "shorten": f"drop the last item of case{where}",
        "extend": f"repeat the last item of case{where}",
    }[op]
    return path, op, value, text
