"""Seed files and oracles for fuzzing the scene-log reader and the reference-case reader.

Each oracle runs one reader on one damaged input and returns an `Outcome`: a label saying what the reader
did (counted by ``benchmarks/fuzz_readers.py``) and, when the reader broke its documented contract, a
``leak`` describing how (exception type, message, the line that raised it and the last line of this
project on the way). The tests assert ``outcome.leak is None``.

The documented contract:

* MCAP logs (`explorevla_rl.scenes.mcap_io`, ``errors``, ``dataset``, ``commands``): `read_log` and
  `LogReader.read` return the scenes exactly as written or raise `SceneFormatError` naming the file
  (``LogReader.read`` also raises ``KeyError`` for a token its index does not list); ``SceneDataset(...,
  skip_bad_files=True)`` opens, leaves out what it cannot read and reads the rest exactly; ``explorevla-rl
  scenes check`` exits 0 (sound) or 1 (damaged), never with a traceback, and ``--salvage`` writes a file
  that checks clean and holds only scenes as written.
* Parity cases (`explorevla_rl.scenes.parity_cases`): `load_cases` raises ``ValueError`` naming the file and
  the line; `case_to_scene` returns a `Scene` or raises ``ValueError`` naming the case or the key.

Example:
    >>> import tempfile, os
    >>> seeds = mcap_seeds(tempfile.mkdtemp())
    >>> sorted(seeds), len(seeds["one_chunk"].scenes), seeds["four_chunks"].num_chunks
    (['four_chunks', 'one_chunk'], 3, 4)
    >>> fuzz_read_log(seeds["one_chunk"].path, seeds["one_chunk"].scenes)
    Outcome(target='read_log', label='read every scene as written', leak=None)
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import gzip
import io
import json
import math
import os
import traceback
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from scenes.io_factories import assert_scenes_equal, random_scene

from explorevla_rl.scenes import mcap_io
from explorevla_rl.scenes.commands import register
from explorevla_rl.scenes.dataset import SceneDataset, write_dataset
from explorevla_rl.scenes.errors import SceneFormatError
from explorevla_rl.scenes.mcap_check import check_log
from explorevla_rl.scenes.mcap_io import LogReader, read_log, write_log
from explorevla_rl.scenes.parity_cases import case_proposals, case_to_scene, expected_outputs, load_cases
from explorevla_rl.scenes.scene import Scene

REPO = Path(__file__).resolve().parents[2]
REFERENCE_ASSET = REPO / "tests" / "assets" / "pdm_cases_public.jsonl.gz"
REFERENCE_CASE_ID = "public_0026"  # 2 agents, 1 traffic light, 23 polygons: every branch of case_to_scene


@dataclass(frozen=True)
class Outcome:
    """What one reader did with one input; ``leak`` is set when that broke the documented contract."""

    target: str
    label: str
    leak: str | None = None


def _frames(err: BaseException) -> str:
    frames = traceback.extract_tb(err.__traceback__)
    if not frames:
        return "no traceback"
    ours = [f for f in frames if f"{os.sep}explorevla_rl{os.sep}" in f.filename]

    def where(frame) -> str:
        name = frame.filename
        for root in (str(REPO) + os.sep, "site-packages" + os.sep):
            if root in name:
                name = name.split(root, 1)[1]
        return f"{name}:{frame.lineno} ({frame.name}: {frame.line})"

    text = f"raised at {where(frames[-1])}"
    if ours and ours[-1] is not frames[-1]:
        text += f", last project frame {where(ours[-1])}"
    return text


def leak(target: str, err: BaseException, what: str = "undocumented exception") -> Outcome:
    """An `Outcome` for ``err`` escaping ``target`` against its contract."""
    return Outcome(
        target, f"LEAK {type(err).__name__}", f"{what}: {type(err).__qualname__}: {err} -- {_frames(err)}"
    )


def _names_file(target: str, err: BaseException, path: Path, label: str) -> Outcome:
    if str(path) not in str(err) and path.name not in str(err):
        return Outcome(target, f"LEAK {label} without the file name", f"message names no file: {err}")
    return Outcome(target, label)


def compare(scenes: Sequence[Scene], originals: Sequence[Scene], *, subset: bool = False) -> str | None:
    """``None`` when ``scenes`` are the originals (in order, or any of them with ``subset``), else why not."""
    by_token = {s.token: s for s in originals}
    if not subset and [s.token for s in scenes] != [s.token for s in originals]:
        return f"returned tokens {[s.token for s in scenes]}, wrote {[s.token for s in originals]}"
    for scene in scenes:
        if scene.token not in by_token:
            return f"returned a scene {scene.token!r} that was never written"
        try:
            assert_scenes_equal(by_token[scene.token], scene)
        except AssertionError as err:
            return f"scene {scene.token!r} differs from the one written (field {err})"
    return None


# --------------------------------------------------------------------------------------------------
# MCAP seeds
@dataclass(frozen=True)
class McapSeed:
    """An intact log: its path, its bytes, the scenes written, and its structural offsets."""

    path: Path
    data: bytes
    scenes: list[Scene]
    num_chunks: int


def seed_scenes() -> list[Scene]:
    """Three tiny scenes of random values in every field (2 agents, 2 polygons, 1 light, 2x3 images)."""
    return [
        random_scene(i, num_agents=2, num_polygons=2, num_vertices=3, num_lights=1, image_hw=(2, 3))
        for i in range(3)
    ]


def mcap_seeds(directory: str | os.PathLike) -> dict[str, McapSeed]:
    """Two logs of `seed_scenes`: one zstd chunk, and 1 KiB chunks (scenes spanning chunks)."""
    directory = Path(directory)
    scenes = seed_scenes()
    out = {}
    for name, chunk_bytes in (("one_chunk", mcap_io.CHUNK_SIZE_BYTES), ("four_chunks", 1024)):
        path = directory / f"{name}.mcap"
        default, mcap_io.CHUNK_SIZE_BYTES = mcap_io.CHUNK_SIZE_BYTES, chunk_bytes  # open_writer reads it
        try:
            write_log(path, scenes, log_name="log_a")
        finally:
            mcap_io.CHUNK_SIZE_BYTES = default
        with LogReader(path) as reader:
            chunks = len(reader.chunk_indexes)
        out[name] = McapSeed(path=path, data=path.read_bytes(), scenes=scenes, num_chunks=chunks)
    return out


# --------------------------------------------------------------------------------------------------
# MCAP oracles
def fuzz_read_log(path: Path, originals: Sequence[Scene]) -> Outcome:
    """`read_log`: every scene as written, or `SceneFormatError` naming the file."""
    try:
        scenes = read_log(path)
    except SceneFormatError as err:
        return _names_file("read_log", err, path, "SceneFormatError")
    except Exception as err:  # the fuzzer's job: report whatever escapes
        return leak("read_log", err)
    problem = compare(scenes, originals)
    if problem:
        return Outcome("read_log", "LEAK returned changed scenes", f"read_log {problem}")
    return Outcome("read_log", "read every scene as written")


def fuzz_log_reader(path: Path, originals: Sequence[Scene]) -> Outcome:
    """`LogReader` opened once, then ``read(token)`` of every written token."""
    try:
        reader = LogReader(path)
    except SceneFormatError as err:
        return _names_file("LogReader.read", err, path, "SceneFormatError on opening")
    except Exception as err:
        return leak("LogReader.read", err, "undocumented exception on opening")
    refused = absent = 0
    with reader:
        for original in originals:
            try:
                scene = reader.read(original.token)
            except SceneFormatError as err:
                outcome = _names_file("LogReader.read", err, path, "SceneFormatError")
                if outcome.leak:
                    return outcome
                refused += 1
                continue
            except KeyError as err:
                if original.token in reader.tokens:  # documented only for a token the index lacks
                    return leak("LogReader.read", err, "KeyError for a token the index lists")
                absent += 1
                continue
            except Exception as err:
                return leak("LogReader.read", err)
            problem = compare([scene], originals, subset=True) or (
                None if scene.token == original.token else f"read({original.token!r}) gave {scene.token!r}"
            )
            if problem:
                return Outcome("LogReader.read", "LEAK returned a changed scene", f"LogReader.read {problem}")
    if absent:
        return Outcome("LogReader.read", "KeyError: token lost from the damaged index (documented)")
    return Outcome(
        "LogReader.read", "some scenes refused (SceneFormatError)" if refused else "read every scene"
    )


def run_scenes_check(path: Path, salvage: Path | None) -> tuple[int, str]:
    """``explorevla-rl scenes check PATH [--salvage OUT]`` in process: ``(exit code, stdout + stderr)``."""
    parser = argparse.ArgumentParser(prog="explorevla-rl")
    register(parser.add_subparsers(dest="command"))
    argv = ["scenes", "check", str(path)] + ([] if salvage is None else ["--salvage", str(salvage)])
    args = parser.parse_args(argv)
    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        code = args.func(args)
    return code, text.getvalue()


def fuzz_scenes_check(
    path: Path, originals: Sequence[Scene], workdir: Path, *, intact: bytes | None = None
) -> Outcome:
    """``scenes check --salvage``: exit 0 only if the reader reads it all; on exit 1 a valid salvaged file."""
    target = Path(workdir) / "salvaged.mcap"
    target.unlink(missing_ok=True)
    try:
        code, text = run_scenes_check(path, target)
    except Exception as err:
        return leak("scenes check", err, "the command crashed")
    if code == 0:
        reread = fuzz_read_log(path, originals)
        if reread.label != "read every scene as written":
            return Outcome(
                "scenes check", "LEAK exit 0 on a file the reader refuses", f"check passed, {reread}"
            )
        if intact is not None and path.read_bytes() == intact:
            return Outcome("scenes check", "exit 0 (the damage left the bytes as they were)")
        return Outcome("scenes check", "exit 0 on changed bytes that read as written")
    if code != 1:
        return Outcome(
            "scenes check", f"LEAK exit {code}", f"exit code {code}, expected 0 or 1: {text[-500:]}"
        )
    if "DAMAGED" not in text or path.name not in text:
        return Outcome("scenes check", "LEAK exit 1 without naming the file", text[-500:])
    if not target.is_file():
        return Outcome("scenes check", "LEAK --salvage wrote nothing", text[-500:])
    try:
        problems = check_log(target)
        kept = read_log(target)
    except Exception as err:
        return leak("scenes check", err, "the salvaged file cannot be read")
    if problems:
        return Outcome("scenes check", "LEAK salvaged file is damaged", f"salvaged file: {problems[0]}")
    problem = compare(kept, originals, subset=True)
    if problem:
        return Outcome("scenes check", "LEAK salvage changed a scene", f"salvaged file {problem}")
    return Outcome("scenes check", f"exit 1, salvaged {len(kept)} of {len(originals)} scenes")


def dataset_seed(directory: str | os.PathLike) -> tuple[Path, list[Scene]]:
    """A dataset of two logs: ``logs/log_a.mcap`` (to damage: the `seed_scenes`) and an intact ``log_b``."""
    scenes = seed_scenes()
    others = [
        random_scene(
            10 + i,
            log_name="log_b",
            num_agents=1,
            num_polygons=1,
            num_vertices=3,
            num_lights=0,
            image_hw=(2, 3),
        )
        for i in range(2)
    ]
    root = write_dataset(Path(directory) / "dataset", {"train": scenes + others})
    return root, scenes + others


def fuzz_dataset(root: Path, originals: Sequence[Scene]) -> Outcome:
    """``SceneDataset(root, skip_bad_files=True)`` with ``logs/log_a.mcap`` damaged: opens, reads the rest."""
    damaged = "logs/log_a.mcap"
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ds = SceneDataset(root, skip_bad_files=True, cache=False)
    except Exception as err:
        return leak("SceneDataset", err, "skip_bad_files=True did not open the dataset")
    skipped = damaged in ds.skipped_files
    if skipped and not any(damaged in str(w.message) for w in caught):
        return Outcome("SceneDataset", "LEAK skipped a file silently", "no warning names logs/log_a.mcap")
    expected = [s for s in originals if not (skipped and s.log_name == "log_a")]
    try:
        scenes = [ds[i] for i in range(len(ds))]
    except Exception as err:
        return leak("SceneDataset", err, "skip_bad_files=True kept a file it cannot read")
    problem = compare(scenes, expected)
    if problem:
        return Outcome("SceneDataset", "LEAK returned changed scenes", f"SceneDataset {problem}")
    return Outcome(
        "SceneDataset", "skipped the damaged file" if skipped else "kept the file, read as written"
    )


# --------------------------------------------------------------------------------------------------
# parity cases
def reference_case() -> dict:
    """Case `REFERENCE_CASE_ID` of the public asset without what `case_to_scene` never reads (proposals)."""
    for case in load_cases(REFERENCE_ASSET):
        if case["case_id"] == REFERENCE_CASE_ID:
            case["proposals"] = []
            case["reference"].pop("sim_states", None)
            if case.get("human"):
                case["human"].pop("sim_states", None)
            return case
    raise LookupError(f"{REFERENCE_CASE_ID} is not in {REFERENCE_ASSET}")


def write_cases(path: Path, cases: Sequence[dict]) -> bytes:
    """Write ``cases`` as JSON lines (gzip when ``path`` ends in ``.gz``); returns the bytes written."""
    text = "".join(json.dumps(c) + "\n" for c in cases).encode()
    data = gzip.compress(text, mtime=0) if path.name.endswith(".gz") else text
    path.write_bytes(data)
    return data


def _names_case(err: BaseException, case: dict, keys: Sequence[str]) -> bool:
    text = str(err)
    case_id = case.get("case_id") if isinstance(case, dict) else None
    named = [str(case_id)] if isinstance(case_id, str) and case_id else []
    return any(n in text for n in named + [str(k) for k in keys if isinstance(k, str)])


def fuzz_reference_file(path: Path, keys: Sequence[str] = ()) -> Outcome:
    """`load_cases` over the file, then `case_to_scene` on every case it yields."""
    try:
        cases = list(load_cases(path))
    except ValueError as err:
        return _names_file("load_cases", err, path, type(err).__name__)
    except Exception as err:
        return leak("load_cases", err)
    labels = []
    for case in cases:
        try:
            scene = case_to_scene(case)
        except ValueError as err:
            if not _names_case(err, case, keys):
                return Outcome(
                    "case_to_scene",
                    f"LEAK {type(err).__name__} naming no case or key",
                    f"message names neither the case nor the key {list(keys)}: {err} -- {_frames(err)}",
                )
            labels.append("ValueError")
            continue
        except Exception as err:
            return leak("case_to_scene", err)
        finite = all(math.isfinite(float(v)) for v in scene.ego_pose.reshape(-1))
        labels.append("returned a Scene" if finite else "returned a Scene with non-finite ego poses")
    if not labels:
        return Outcome("load_cases", "no cases")
    return Outcome(
        "case_to_scene", labels[0] if len(set(labels)) == 1 else "mixed: " + ", ".join(sorted(set(labels)))
    )


def scoring_case(num_proposals: int = 3) -> dict:
    """Case `REFERENCE_CASE_ID` with its first ``num_proposals`` proposals and every official output (what
    ``score-cases`` reads)."""
    for case in load_cases(REFERENCE_ASSET):
        if case["case_id"] == REFERENCE_CASE_ID:
            case["proposals"] = case["proposals"][:num_proposals]
            return case
    raise LookupError(f"{REFERENCE_CASE_ID} is not in {REFERENCE_ASSET}")


def fuzz_scoring_file(path: Path, keys: Sequence[str] = ()) -> Outcome:
    """What ``score-cases`` reads of a file: `load_cases`, then `case_to_scene`, `case_proposals` and
    `expected_outputs` of every case; each returns or raises ``ValueError`` naming the file and line or the
    case or key."""
    try:
        cases = list(load_cases(path))
    except ValueError as err:
        return _names_file("load_cases", err, path, type(err).__name__)
    except Exception as err:
        return leak("load_cases", err)
    readers = (("case_to_scene", case_to_scene), ("case_proposals", lambda c: case_proposals([c])),
               ("expected_outputs", expected_outputs))
    labels = []
    for case in cases:
        for name, read in readers:
            try:
                read(case)
            except ValueError as err:
                if not _names_case(err, case, keys):
                    return Outcome(name, f"LEAK {type(err).__name__} naming no case or key",
                                   f"message names neither the case nor the key {list(keys)}: {err} -- "
                                   f"{_frames(err)}")
                labels.append(f"ValueError from {name}")
                break
            except Exception as err:
                return leak(name, err)
        else:
            labels.append("read the case, its proposals and outputs")
    if not labels:
        return Outcome("load_cases", "no cases")
    return Outcome("score-cases reader", labels[0] if len(set(labels)) == 1 else "mixed: " + ", ".join(
        sorted(set(labels))))


def mutate_case(case: dict, path: Sequence, op: str, value=None) -> dict:
    """A deep copy of ``case`` with ``op`` (``delete``, ``replace``, ``shorten``, ``extend``) at ``path``."""
    case = copy.deepcopy(case)
    node = case
    for key in path[:-1]:
        node = node[key]
    key = path[-1]
    if op == "delete":
        del node[key]
    elif op == "replace":
        node[key] = value
    elif op == "shorten":
        node[key] = node[key][: max(len(node[key]) - 1, 0)]
    elif op == "extend":
        node[key] = node[key] + node[key][-1:] if node[key] else [0.0]
    else:
        raise ValueError(f"unknown case mutation {op!r}")
    return case
