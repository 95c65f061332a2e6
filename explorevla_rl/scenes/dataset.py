"""A scene dataset on disk: one MCAP log per ``log_name`` under ``logs/``, an ``index.json`` beside them,
and a memmap cache under ``cache/`` built on first use.

``index.json`` (sorted keys, no wall-clock time: the same scenes give the same bytes)::

    {"format_version": 1, "sizes": {"A": .., "Q": .., "V": .., "C": .., "L": .., "R": ..},
     "scenes": [{"token", "file", "log_name", "start_ns", "end_ns", "split", "scene_type", "source"}, ...]}

Scenes are listed split by split, each split in the order it was given; ``sizes`` are the largest sizes
over the whole dataset, so batches of every split have the same shapes.

Example:
    >>> import tempfile, warnings
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.dataset import SceneDataset, write_dataset
    >>> def scene(token, log, agents):
    ...     s = Scene.blank(num_agents=agents, token=token); s.log_name = log; return s
    >>> root = write_dataset(tempfile.mkdtemp(), {"train": [scene("a", "l1", 1), scene("b", "l2", 3)],
    ...                                           "test": [scene("c", "l1", 2)]})
    >>> ds = SceneDataset(root)
    >>> len(ds), ds.tokens, ds.splits
    (3, ['a', 'b', 'c'], ['train', 'train', 'test'])
    >>> ds["c"].data_split, ds.batch([0, 2]).agent_pose.shape
    ('test', torch.Size([2, 3, 51, 3]))
    >>> len(SceneDataset(root, split="test"))
    1
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import warnings
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TextIO

import torch

from explorevla_rl.scenes.cache import SceneCache, as_indices, build_lock, remove_stale_builds
from explorevla_rl.scenes.errors import SceneFormatError
from explorevla_rl.scenes.mcap_check import check_log
from explorevla_rl.scenes.mcap_io import LogReader, check_scene, log_times_ns, write_log
from explorevla_rl.scenes.mcap_records import atomic_write, footer_crcs
from explorevla_rl.scenes.scene import FORMAT_VERSION, Scene, scene_sizes, stack_scenes

INDEX_FILE = "index.json"
LOGS_DIR = "logs"
CACHE_DIR = "cache"
#: what building the cache inside a dataset that cannot be written raises (errno)
_NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM)
WRITE_LOCK = ".write.lock"
_LOG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SIZE_GROUPS = ("A", "Q", "V", "C", "L", "R")


class DatasetWriter:
    """Write a dataset log by log, holding only the log being written in memory.

    `write_log` checks one log's scenes and writes ``logs/<log_name>.mcap``; `close` writes
    ``index.json`` (atomically, last). A stale ``index.json`` is removed before the first log is written,
    so an interrupted conversion never leaves an index that lists files it did not finish; logs already
    written stay complete (each is written atomically). Use it as a context manager: the index is written
    only when the block ends without an exception.

    From its first log to `close`, the writer holds an exclusive lock on the directory (``fcntl.flock`` on
    ``.write.lock`` in it): a second writer of the same directory, in this process or another, fails with
    ``BlockingIOError`` naming the directory and the process that holds it, instead of mixing two datasets.

    Example:
        >>> import tempfile
        >>> from explorevla_rl.scenes.scene import Scene
        >>> def scene(token, log, t):
        ...     s = Scene.blank(token=token); s.log_name = log; s.timestamp_us = torch.tensor(t); return s
        >>> root = tempfile.mkdtemp()
        >>> with DatasetWriter(root) as writer:
        ...     writer.write_log([scene("a", "l1", 0), scene("b", "l1", 500_000)], split="train")
        ...     writer.write_log([scene("c", "l2", 0)], split=["test"])
        >>> SceneDataset(root).tokens, SceneDataset(root).splits
        (['a', 'b', 'c'], ['train', 'train', 'test'])
    """

    def __init__(self, out_dir: str | os.PathLike) -> None:
        self.out_dir = Path(out_dir)
        self._entries: list[dict] = []
        self._seen: set[str] = set()
        self._logs: set[str] = set()
        self._frames: tuple | None = None
        self._sizes: dict[str, int] = {}
        self._split_rank: dict[str, int] = {}
        self._started = False
        self._lock: TextIO | None = None
        self._closed = False

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None and not self._closed:
                self.close()
        finally:
            self._unlock()

    def check_free(self) -> None:
        """Fail now (``BlockingIOError``) if another writer holds the directory, without keeping the lock:
        a caller with minutes of work before its first log (``scenes generate``) learns it at once. The
        lock that protects the files is taken by the first `write_log`."""
        self._take_lock()
        self._unlock()

    def _take_lock(self) -> None:
        """Hold the directory's write lock (or fail naming who holds it)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / WRITE_LOCK
        lock = open(path, "a+")  # noqa: SIM115  (held until close)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            lock.seek(0)
            holder = lock.read().strip() or "unknown"
            lock.close()
            raise BlockingIOError(
                errno.EWOULDBLOCK,
                f"the dataset at {self.out_dir} is being written by another writer (process {holder} holds "
                f"{path}); wait for it to finish, or write to another directory",
            ) from err
        lock.seek(0)
        lock.truncate()
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        self._lock = lock

    def _unlock(self) -> None:
        if self._lock is not None:
            self._lock.truncate(0)  # a finished dataset holds no process id (the same scenes, the same bytes)
            self._lock.flush()
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None

    def check(self, scene: Scene, split: str) -> Scene:
        """Check one scene against the dataset so far; returns it with ``data_split`` filled in."""
        where = f"scene {scene.token!r} of split {split!r}"
        if scene.data_split not in ("", split):
            raise ValueError(
                f"{where} has data_split {scene.data_split!r}: set it to {split!r} or list the "
                f"scene under {scene.data_split!r}"
            )
        if not _LOG_NAME.match(scene.log_name or ""):
            raise ValueError(
                f"{where} has log_name {scene.log_name!r}: every scene needs a log_name made of "
                f"letters, digits, '.', '_' or '-' (it names the file logs/<log_name>.mcap)"
            )
        if scene.token in self._seen:
            raise ValueError(f"{where}: token {scene.token!r} appears twice in the dataset")
        shape = (tuple(scene.camera_image.shape), tuple(scene.future_image.shape))
        if self._frames is not None and shape != self._frames:
            raise ValueError(
                f"{where} has camera/future frames of shape {shape}, other scenes {self._frames}: "
                f"one dataset holds one image size and frame count"
            )
        check_scene(scene, None)
        self._frames = shape
        if scene.data_split == "":
            scene = scene.clone(recurse=False)
            scene.data_split = split
        return scene

    def write_log(self, scenes: Sequence[Scene], *, split: str | Sequence[str]) -> None:
        """Check and write the scenes of one log (unbatched, any order: they are sorted by time).

        ``split`` names the split of every scene, or one split per scene.
        """
        splits = [split] * len(scenes) if isinstance(split, str) else list(split)
        if len(splits) != len(scenes):
            raise ValueError(f"split lists {len(splits)} names for {len(scenes)} scenes; give one name or "
                             "one per scene")
        if not scenes:
            return
        log_names = sorted({s.log_name for s in scenes})
        if len(log_names) != 1:
            raise ValueError(f"write_log writes one log at a time, got scenes of logs {log_names}; call it "
                             "once per log_name (write_dataset groups them for you)")
        log_name = log_names[0]
        if log_name in self._logs:
            raise ValueError(f"log {log_name!r} was already written to {self.out_dir}: give all scenes of a "
                             "log in one write_log call")
        checked = [self.check(scene, name) for scene, name in zip(scenes, splits)]
        if not self._started:  # the old index would list files this writer is replacing
            self._take_lock()
            (self.out_dir / INDEX_FILE).unlink(missing_ok=True)
            self._started = True
        ordered = sorted(checked, key=lambda s: int(s.timestamp_us))  # stable: ties keep their order
        path = self.out_dir / LOGS_DIR / f"{log_name}.mcap"
        write_log(path, ordered, log_name=log_name)
        times = dict(zip((s.token for s in ordered), log_times_ns(ordered)))
        for scene in checked:
            self._split_rank.setdefault(scene.data_split, len(self._split_rank))
            self._seen.add(scene.token)
            self._entries.append({
                "token": scene.token, "log_name": log_name, "split": scene.data_split,
                "scene_type": scene.scene_type, "source": scene.source, "file": f"{LOGS_DIR}/{log_name}.mcap",
                "start_ns": times[scene.token], "end_ns": times[scene.token],
            })
        for group, size in scene_sizes(checked).items():
            self._sizes[group] = max(self._sizes.get(group, 0), size)
        self._logs.add(log_name)

    def close(self, *, order: Sequence[str] | None = None) -> Path:
        """Write ``index.json``: scenes split by split (in order of first appearance), each split in the
        order written, or in ``order`` (every token once). Returns ``out_dir``. Closing twice writes once."""
        if self._closed:
            return self.out_dir
        if not self._entries:
            raise ValueError(f"no scenes given to write under {self.out_dir}")
        if order is None:
            entries = sorted(self._entries, key=lambda e: self._split_rank[e["split"]])  # stable
        else:
            by_token = {e["token"]: e for e in self._entries}
            if sorted(order) != sorted(by_token):
                raise ValueError("order must list every written token exactly once")
            entries = [by_token[token] for token in order]
        index = {
            "format_version": FORMAT_VERSION,
            "sizes": {g: self._sizes.get(g, 0) for g in _SIZE_GROUPS},
            "scenes": entries,
        }
        text = (json.dumps(index, indent=1, sort_keys=True) + "\n").encode()
        atomic_write(self.out_dir / INDEX_FILE, lambda stream: stream.write(text))
        self._closed = True
        self._unlock()
        return self.out_dir


def write_dataset(out_dir: str | os.PathLike, scenes_by_split: Mapping[str, Sequence[Scene]]) -> Path:
    """Write ``scenes_by_split`` (split name -> unbatched scenes) as a dataset under ``out_dir``.

    Scenes are grouped by ``log_name`` into ``logs/<log_name>.mcap`` (in time order within a log); a scene
    with an empty ``data_split`` gets its split's name, one naming another split is refused. Every scene is
    checked before any file is replaced; ``index.json`` is written last, atomically. Returns ``out_dir``.
    For more scenes than fit in memory, write log by log with `DatasetWriter`.
    """
    precheck = DatasetWriter(out_dir)
    by_log: dict[str, list[tuple[str, Scene]]] = {}
    order: list[str] = []
    for split, scenes in scenes_by_split.items():
        for scene in scenes:
            precheck._seen.add(precheck.check(scene, split).token)
            by_log.setdefault(scene.log_name, []).append((split, scene))
            order.append(scene.token)
    if not order:
        raise ValueError(f"no scenes given to write under {out_dir}")
    with DatasetWriter(out_dir) as writer:
        for log_name in sorted(by_log):
            splits, scenes = zip(*by_log[log_name])
            writer.write_log(list(scenes), split=list(splits))
        return writer.close(order=order)


def load_index(path: str | os.PathLike) -> dict:
    """The parsed ``index.json`` of the dataset at ``path`` (errors say where they looked)."""
    root = Path(path)
    index_path = root / INDEX_FILE
    if not index_path.is_file():
        found = sorted(root.glob(f"{LOGS_DIR}/*.mcap")) if root.is_dir() else []
        state = (
            "does not exist"
            if not root.exists()
            else f"has {len(found)} .mcap logs but no {INDEX_FILE}"
            if found
            else "holds no scene dataset"
        )
        raise FileNotFoundError(
            f"no scene dataset at {root}: looked for {index_path}, the directory {state}. "
            f"Create one with `explorevla-rl scenes generate --out {root}` or write_dataset()"
        )
    try:
        index = json.loads(index_path.read_text())
        version = int(index["format_version"])
        index["scenes"], index["sizes"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, RecursionError) as err:
        raise SceneFormatError(
            index_path,
            f"unreadable dataset index ({type(err).__name__}: {err})",
            hint="rewrite the dataset with write_dataset / `scenes generate`",
        ) from err
    if version > FORMAT_VERSION:
        raise SceneFormatError(
            index_path,
            f"file {index_path} was written with format version {version}, "
            f"this library reads <= {FORMAT_VERSION}",
            hint="upgrade explorevla-rl",
        )
    _check_index(index, index_path)
    return index


#: what every entry of ``index.json``'s ``scenes`` holds, and the type of each value
_ENTRY_KEYS = {"token": str, "file": str, "log_name": str, "split": str, "scene_type": str, "source": str,
               "start_ns": int, "end_ns": int}


def _check_index(index: dict, index_path: Path) -> None:
    """Every size a non-negative int, every scene entry an object with `_ENTRY_KEYS` of the right types
    and a ``file`` inside ``logs/``; a `SceneFormatError` names the entry and the key."""

    def bad(problem: str) -> SceneFormatError:
        return SceneFormatError(index_path, f"damaged dataset index: {problem}",
                                hint="rewrite the dataset with write_dataset / `scenes generate`")

    sizes = index["sizes"]
    if not isinstance(sizes, dict) or not all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in sizes.values()
    ):
        raise bad(f"'sizes' must map size groups to non-negative integers, got {str(sizes)[:80]}")
    scenes = index["scenes"]
    if not isinstance(scenes, list):
        raise bad(f"'scenes' must be a list of scene entries, got {type(scenes).__name__}")
    for i, entry in enumerate(scenes):
        if not isinstance(entry, dict):
            raise bad(f"scenes[{i}] must be an object, got {type(entry).__name__}")
        for key, kind in _ENTRY_KEYS.items():
            if key not in entry:
                raise bad(f"scenes[{i}] has no {key!r} (an entry holds {sorted(_ENTRY_KEYS)})")
            if not isinstance(entry[key], kind) or isinstance(entry[key], bool):
                what = "an integer" if kind is int else "a string"
                raise bad(f"scenes[{i}].{key} must be {what}, got {entry[key]!r:.60}")
        file = Path(entry["file"])
        if file.is_absolute() or ".." in file.parts or file.parts[:1] != (LOGS_DIR,):
            raise bad(f"scenes[{i}].file {entry['file']!r} must be a path inside {LOGS_DIR}/ of the dataset")


class SceneDataset:
    """The scenes of a dataset directory (all splits, or one), by index or token, singly or in batches.

    Args:
        path: the dataset directory (holding ``index.json`` and ``logs/``).
        split: keep only this split (``None``: every split, in index order).
        cache: read batches through the memmap cache under ``path/cache/<split or all>/`` (built by the
            first ``batch`` call, rebuilt when a log or the index changes; single scenes come from it once it
            exists, from MCAP before); ``False`` decodes MCAP on every read. A dataset that cannot be
            written (read-only, another user's) gets its cache under `fallback_cache_dir`, with a warning.
        skip_bad_files: check every file's records and CRCs on opening and leave out damaged or missing files
            (counted in a warning); by default a damaged file raises `SceneFormatError` when read.

    ``ds[i]`` and ``ds["token"]`` give a scene exactly as written; ``ds.batch(indices)`` gives ``Scene [B]``
    padded to the dataset-wide ``ds.sizes`` (the token lists of a cached batch are plain lists per scene).

    Example:
        >>> import tempfile
        >>> from explorevla_rl.scenes.scene import Scene
        >>> s = Scene.blank(token="t0"); s.log_name = "log"
        >>> ds = SceneDataset(write_dataset(tempfile.mkdtemp(), {"train": [s]}), split="train")
        >>> ds[0].token, ds.scene_types, ds.batch([0, 0]).batch_size
        ('t0', [''], torch.Size([2]))
    """

    def __init__(
        self,
        path: str | os.PathLike,
        split: str | None = None,
        *,
        cache: bool = True,
        skip_bad_files: bool = False,
        max_open_files: int = 32,
    ) -> None:
        self.path = Path(path)
        self.split = split
        self.use_cache = cache
        self.max_open_files = max_open_files
        index = load_index(self.path)
        entries = index["scenes"]
        available = sorted({e["split"] for e in entries})
        if split is not None:
            entries = [e for e in entries if e["split"] == split]
            if not entries:
                raise ValueError(f"no split {split!r} in the dataset at {self.path}: it has {available}")
        self.sizes: dict[str, int] = {g: int(index["sizes"].get(g, 0)) for g in _SIZE_GROUPS}
        self.available_splits = available
        self.skipped_files: list[str] = []
        if skip_bad_files:
            entries = self._drop_bad_files(entries)
        if not entries:
            raise ValueError(f"no readable scenes left in the dataset at {self.path} (split {split!r})")
        self._entries = entries
        self.tokens: list[str] = [e["token"] for e in entries]
        self._position = {token: i for i, token in enumerate(self.tokens)}
        self._readers: OrderedDict[str, LogReader] = OrderedDict()
        self._cache: SceneCache | None = None
        self._cache_looked = False

    # ---------------------------------------------------------------------------------------------
    def _drop_bad_files(self, entries: list[dict]) -> list[dict]:

        bad: dict[str, str] = {}
        for file in sorted({e["file"] for e in entries}):
            full = self.path / file
            problems = check_log(full) if full.is_file() else [f"{full}: the file is missing"]
            if problems:
                bad[file] = str(problems[0])
        if bad:
            kept = [e for e in entries if e["file"] not in bad]
            warnings.warn(
                f"{self.path}: skipped {len(bad)} damaged or missing file(s) holding "
                f"{len(entries) - len(kept)} scene(s): "
                + "; ".join(bad.values())
                + f". Run `explorevla-rl scenes check {self.path}` for details",
                stacklevel=3,
            )
            self.skipped_files = sorted(bad)
            entries = kept
        return entries

    @property
    def splits(self) -> list[str]:
        """The split of each scene, parallel to ``tokens``."""
        return [e["split"] for e in self._entries]

    @property
    def scene_types(self) -> list[str]:
        return [e["scene_type"] for e in self._entries]

    @property
    def sources(self) -> list[str]:
        return [e["source"] for e in self._entries]

    @property
    def files(self) -> list[str]:
        """The log file of each scene, relative to ``path``."""
        return [e["file"] for e in self._entries]

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return (
            f"SceneDataset({str(self.path)!r}, split={self.split!r}, scenes={len(self)}, sizes={self.sizes})"
        )

    def __getstate__(self) -> dict:  # open files and memmaps are reopened lazily in each worker
        state = dict(self.__dict__)
        state["_readers"], state["_cache"], state["_cache_looked"] = OrderedDict(), None, False
        return state

    # ---------------------------------------------------------------------------------------------
    def _reader(self, file: str) -> LogReader:
        reader = self._readers.get(file)
        if reader is None:
            reader = self._readers[file] = LogReader(self.path / file)
            while len(self._readers) > self.max_open_files:
                self._readers.popitem(last=False)[1].close()
        self._readers.move_to_end(file)
        return reader

    def _index_of(self, key: int | str) -> int:
        if isinstance(key, str):
            if key not in self._position:
                raise KeyError(f"no scene {key!r} in {self!r}")
            return self._position[key]
        i = int(as_indices([key])[0])  # a float or bool key is refused, not truncated
        if not -len(self) <= i < len(self):
            raise IndexError(f"scene index {i} out of range for {len(self)} scenes")
        return i % len(self)

    def read(self, key: int | str) -> Scene:
        """Scene ``key`` decoded from its MCAP log (never the cache)."""
        entry = self._entries[self._index_of(key)]
        return self._reader(entry["file"]).read(entry["token"])

    def __getitem__(self, key: int | str) -> Scene:
        i = self._index_of(key)
        cache = self._ready_cache()
        return cache.scene(i) if cache is not None else self.read(i)

    def _ready_cache(self) -> SceneCache | None:
        """The cache if it is open or valid on disk (a single-scene read never starts a build)."""
        if not self.use_cache:
            return None
        if self._cache is None and not self._cache_looked:
            self._cache_looked = True
            for directory in (self.cache_dir, self.fallback_cache_dir):
                if self._cache is None and (directory / "meta.json").is_file():
                    with build_lock(directory, optional=True):
                        remove_stale_builds(directory)
                        self._cache = SceneCache.load_if_valid(directory, source_hash=self.source_hash())
        return self._cache

    def batch(self, indices: Sequence[int] | torch.Tensor) -> Scene:
        """Scenes ``indices`` as ``Scene [B]`` padded to ``self.sizes``."""
        if self.use_cache:
            return self.cache().gather(indices)
        rows = as_indices(indices).tolist()
        return stack_scenes([self.read(i) for i in rows], sizes=self.sizes)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    # ---------------------------------------------------------------------------------------------
    @property
    def cache_dir(self) -> Path:
        """Where the cache is built: ``path/cache/<split or all>`` (`fallback_cache_dir` when that fails)."""
        return self.path / CACHE_DIR / (self.split or "all")

    @property
    def fallback_cache_dir(self) -> Path:
        """The cache of a dataset that cannot be written (read-only, not owned): under the user's cache
        directory (``$XDG_CACHE_HOME`` or ``~/.cache``), keyed by the dataset's absolute path."""
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
        key = hashlib.sha256(str(self.path.resolve()).encode()).hexdigest()[:16]
        return base / "explorevla-rl" / "scene-cache" / key / (self.split or "all")

    def source_hash(self) -> str:
        """Hash of what the cache is built from: the index, every log's size, mtime and stored CRCs (its
        summary and data-section CRCs: any rewrite changes them, same size and mtime or not), the kept
        scenes."""
        digest = hashlib.sha256((self.path / INDEX_FILE).read_bytes())
        for file in sorted(set(self.files)):
            stat = (self.path / file).stat()
            crcs = footer_crcs(self.path / file)
            digest.update(f"{file}:{stat.st_size}:{stat.st_mtime_ns}:{crcs}\n".encode())
        digest.update(json.dumps(self.tokens).encode())
        return digest.hexdigest()

    def cache(self) -> SceneCache:
        """The memmap cache of this dataset (split), built now if missing or out of date."""
        if self._cache is None:
            source_hash = self.source_hash()
            cache = self._ready_cache()
            if cache is None:
                try:
                    cache = self._open_or_build(self.cache_dir, source_hash)
                except OSError as err:
                    if err.errno not in _NOT_WRITABLE:
                        raise
                    fallback = self.fallback_cache_dir
                    warnings.warn(
                        f"the dataset at {self.path} cannot be written ({os.strerror(err.errno)}: "
                        f"{err.filename or self.cache_dir}): its scene cache is built in {fallback} instead",
                        stacklevel=2,
                    )
                    cache = self._open_or_build(fallback, source_hash)
            self._cache = cache
        return self._cache

    def _open_or_build(self, directory: Path, source_hash: str) -> SceneCache:
        with build_lock(directory, optional=True):  # another process may be building it now
            cache = SceneCache.load_if_valid(directory, source_hash=source_hash)
            return cache if cache is not None else self._build_cache(source_hash, directory)

    def _build_cache(self, source_hash: str, directory: Path) -> SceneCache:
        # read each log once, front to back (its scenes are in log-time order), one scene in memory at a time
        rows = sorted(range(len(self)), key=lambda i: (self.files[i], self._entries[i]["start_ns"]))

        def in_file_order():
            expected = iter(rows)
            for file in sorted(set(self.files)):
                wanted = {self.tokens[i] for i in rows if self.files[i] == file}
                with LogReader(self.path / file) as reader:
                    missing = sorted(wanted - set(reader.tokens))
                    if missing:
                        raise SceneFormatError(
                            self.path / INDEX_FILE,
                            f"{len(missing)} indexed scene(s) are not in {file}, e.g. {missing[:3]}",
                            hint="rewrite the dataset (index and logs) with write_dataset",
                        )
                    for scene in reader.scenes(wanted):
                        if scene.token in wanted:
                            row = next(expected)
                            if self.tokens[row] != scene.token:
                                raise SceneFormatError(
                                    self.path / file,
                                    f"scene {scene.token!r} comes where the index puts {self.tokens[row]!r}",
                                    hint="rewrite the dataset with write_dataset",
                                )
                            yield scene

        return SceneCache.build(
            directory,
            in_file_order(),
            sizes=self.sizes,
            rows=rows,
            source_hash=source_hash,
            num_scenes=len(self),
            extra_meta={"split": self.split, "skipped_files": self.skipped_files},
        )
