"""A decode-once cache of scenes: every scene padded to common sizes, stacked, stored as a tensordict memmap.

Layout of a cache directory::

    meta.json      format version, cache layout version, source hash, sizes, scene count, skipped files,
                   and the size of every other file of the cache (checked on every open)
    strings.json   per scene: identity strings, token lists (unpadded) and its own sizes
    tensors/       the tensor fields of the stacked ``Scene [N]`` (`tensordict` memmap, one file per field)

`SceneCache.build` writes it into a temporary directory (``<name>.building-<pid>``) and renames it into
place, under a file lock, so concurrent processes build it once and never see half a cache. The memmap
files are allocated in full before they are written (``posix_fallocate``), after a free-space check: a full
disk raises ``OSError`` (``ENOSPC``) naming the path and the bytes needed, where a growing mapping would
kill the process with SIGBUS. Temporary directories of builds whose process died are removed by the next
build or open (`remove_stale_builds`). `SceneCache.load` refuses a cache whose files are missing or of
another size than recorded (`SceneFormatError`: a truncated memmap would read as zeros); `load_if_valid`
then warns and returns ``None``, so the dataset rebuilds it. `SceneCache.gather` returns a padded
``Scene [B]`` equal to ``stack_scenes(scenes, sizes)``; `SceneCache.scene` returns one scene unpadded, equal
to the scene as written.

Example:
    >>> import tempfile
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.cache import SceneCache
    >>> scenes = [Scene.blank(num_agents=1, token="a"), Scene.blank(num_agents=3, token="b")]
    >>> cache = SceneCache.build(tempfile.mkdtemp() + "/c", scenes, sizes={"A": 3, "Q": 0, "V": 4, "C": 2,
    ...                          "L": 0, "R": 50}, source_hash="h")
    >>> batch = cache.gather([1, 0])
    >>> batch.batch_size, batch.agent_valid.sum(-1).tolist(), list(batch.token)
    (torch.Size([2]), [3, 1], ['b', 'a'])
    >>> cache.scene(0).agent_pose.shape
    torch.Size([1, 51, 3])
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import json
import os
import shutil
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict

from explorevla_rl.scenes.errors import SceneFormatError
from explorevla_rl.scenes.proto import scene_v1
from explorevla_rl.scenes.scene import FORMAT_VERSION, PAD_VALUES, VARIABLE_DIMS, Scene

CACHE_LAYOUT_VERSION = 2  # 2: meta.json records the size of every file
_STRINGS = tuple(name for _, name, repeated in scene_v1.STATE_STRINGS if not repeated)
_TOKEN_LISTS = {"agent_tokens": "A", "polygon_tokens": "Q"}
_TENSOR_FIELDS = tuple(name for _, name, _ in scene_v1.STATE_TENSORS + scene_v1.SENSOR_TENSORS)


def _padded_shape(value: torch.Tensor, name: str, sizes: Mapping[str, int]) -> list[int]:
    shape = list(value.shape)
    for dim, group in VARIABLE_DIMS.get(name, ()):
        shape[dim] = sizes[group]
    return shape


def _own_sizes(scene: Scene) -> dict[str, int]:
    out = {}
    for name, dims in VARIABLE_DIMS.items():
        for dim, group in dims:
            out[group] = getattr(scene, name).shape[dim]
    return out


@contextlib.contextmanager
def build_lock(directory: Path, *, optional: bool = False):
    """An exclusive lock beside ``directory`` (held while one process builds or opens it).

    With ``optional``, a lock file that cannot be created (a read-only dataset, which nobody can be
    building) means no lock instead of an error.
    """
    try:
        directory.parent.mkdir(parents=True, exist_ok=True)
        lock = open(directory.with_name(directory.name + ".lock"), "w")  # noqa: SIM115  (closed below)
    except OSError:
        if not optional:
            raise
        yield
        return
    with lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def as_indices(indices: Sequence[int] | torch.Tensor) -> torch.Tensor:
    """Scene indices as int64 ``[B]``; floats and bools are refused, not truncated (``1.7`` is not scene 1).

    Example:
        >>> as_indices([2, 0]).tolist(), as_indices(torch.tensor([1], dtype=torch.int32)).dtype
        ([2, 0], torch.int64)
        >>> as_indices([0, 1.5])
        Traceback (most recent call last):
        ...
        TypeError: scene indices must be integers, got float 1.5 at position 1
    """
    if isinstance(indices, torch.Tensor):
        if indices.dtype == torch.bool or indices.is_floating_point() or indices.is_complex():
            raise TypeError(f"scene indices must be an integer tensor, got {indices.dtype}")
        return indices.to(torch.int64).reshape(-1)
    if isinstance(indices, int | np.integer) and not isinstance(indices, bool):
        indices = [indices]
    values = list(indices)
    for i, value in enumerate(values):
        integer_tensor = isinstance(value, torch.Tensor) and value.ndim == 0 and not (
            value.dtype == torch.bool or value.is_floating_point() or value.is_complex()
        )
        integer = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
        if not (integer or integer_tensor):
            shown = value.item() if isinstance(value, torch.Tensor) and value.numel() == 1 else value
            raise TypeError(
                f"scene indices must be integers, got {type(shown).__name__} {shown!r} at position {i}"
            )
    return torch.as_tensor([int(v) for v in values], dtype=torch.int64)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_builds(directory: str | os.PathLike) -> list[Path]:
    """Remove the ``<name>.building-<pid>`` directories beside ``directory`` whose process is gone (a build
    killed before it could clean up); returns what was removed. Builds of live processes are left alone.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "all.building-999999999").mkdir(); (root / f"all.building-{os.getpid()}").mkdir()
        >>> [p.name for p in remove_stale_builds(root / "all")], sorted(p.name for p in root.iterdir())
        (['all.building-999999999'], ['all.building-...'])
    """
    directory = Path(directory)
    removed = []
    for tmp in sorted(directory.parent.glob(f"{glob.escape(directory.name)}.building-*")):
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and not _process_alive(int(pid)):
            shutil.rmtree(tmp, ignore_errors=True)
            if not tmp.exists():
                removed.append(tmp)
    return removed


def _no_space(path: Path, needed: int, free: int, err: OSError | None = None) -> OSError:
    detail = f" ({err.strerror})" if err is not None and err.strerror else ""
    return OSError(
        errno.ENOSPC,
        f"no space for the scene cache at {path}: it needs {needed:,} bytes, {free:,} are free{detail}; "
        "free some space (or put the dataset on a larger disk), or read it with "
        "SceneDataset(..., cache=False)",
        str(path),
    )


def _reserve(directory: Path, needed: int) -> None:
    """Allocate the blocks of every memmap file under ``directory`` now, so that no page written through the
    mapping can meet a full disk (SIGBUS); a full disk raises ENOSPC here instead."""
    for file in sorted(directory.rglob("*.memmap")):
        fd = os.open(file, os.O_RDWR)
        try:
            size = os.fstat(fd).st_size
            try:
                os.posix_fallocate(fd, 0, size)
            except OSError as err:
                if err.errno in (errno.ENOSPC, errno.EDQUOT):
                    raise _no_space(directory.parent, needed, shutil.disk_usage(directory).free, err) from err
                if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                    raise
                _write_zeros(fd, size, directory, needed)  # a file system without fallocate
        finally:
            os.close(fd)


def _write_zeros(fd: int, size: int, directory: Path, needed: int) -> None:
    block = bytes(1 << 20)
    for offset in range(0, size, len(block)):
        try:
            os.pwrite(fd, block[: min(len(block), size - offset)], offset)
        except OSError as err:
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                raise _no_space(directory.parent, needed, shutil.disk_usage(directory).free, err) from err
            raise


class SceneCache:
    """Padded, stacked scenes in a memmap; random gathers of a batch without decoding anything.

    Build with `SceneCache.build`, open with `SceneCache.load` (or `SceneCache.load_if_valid`).

    Example:
        >>> import tempfile
        >>> from explorevla_rl.scenes.scene import Scene
        >>> path = tempfile.mkdtemp() + "/cache"
        >>> sizes = {"A": 0, "Q": 0, "V": 4, "C": 2, "L": 0, "R": 50}
        >>> _ = SceneCache.build(path, [Scene.blank(token="x")], sizes=sizes, source_hash="abc")
        >>> SceneCache.load_if_valid(path, source_hash="abc").tokens
        ['x']
        >>> SceneCache.load_if_valid(path, source_hash="other") is None
        True
    """

    def __init__(
        self, directory: str | os.PathLike, *, meta: dict, strings: dict, tensors: TensorDict
    ) -> None:
        self.directory = Path(directory)
        self.meta = meta
        self.sizes: dict[str, int] = dict(meta["sizes"])
        self.tokens: list[str] = list(strings["token"])
        self._strings = strings
        self._tensors = tensors
        self._fields = [(name, tensors.get(name).as_subclass(torch.Tensor)) for name in _TENSOR_FIELDS]
        self._objects: dict[str, list[NonTensorData | None]] = {}

    def __len__(self) -> int:
        return len(self.tokens)

    # ---------------------------------------------------------------------------------------------
    @classmethod
    def build(
        cls,
        directory: str | os.PathLike,
        scenes: Iterable[Scene],
        *,
        sizes: Mapping[str, int],
        source_hash: str,
        num_scenes: int | None = None,
        rows: Iterable[int] | None = None,
        extra_meta: Mapping | None = None,
    ) -> SceneCache:
        """Write the cache of ``scenes`` (unbatched) padded to ``sizes``; returns it opened.

        ``scenes`` may be a generator (``num_scenes`` then sizes the memmap; default: ``len(scenes)``);
        ``rows`` (parallel to ``scenes``) places each scene at its row, so scenes can come in any order.
        """
        directory = Path(directory)
        if num_scenes is None:
            scenes = list(scenes)
            num_scenes = len(scenes)
        if num_scenes == 0:
            raise ValueError(f"cannot cache zero scenes at {directory}: the dataset (split) is empty")
        tmp = directory.with_name(f"{directory.name}.building-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        remove_stale_builds(directory)
        try:
            rows = range(num_scenes) if rows is None else rows
            strings = cls._fill(tmp, zip(rows, scenes), num_scenes, dict(sizes))
            (tmp / "strings.json").write_text(json.dumps(strings))
            meta = {
                "format_version": FORMAT_VERSION,
                "cache_layout_version": CACHE_LAYOUT_VERSION,
                "source_hash": source_hash,
                "num_scenes": num_scenes,
                "sizes": dict(sizes),
                **(extra_meta or {}),
                "files": {
                    str(f.relative_to(tmp)): f.stat().st_size for f in sorted(tmp.rglob("*")) if f.is_file()
                },
            }
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
            if directory.exists():
                shutil.rmtree(directory)
            os.replace(tmp, directory)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return cls.load(directory)

    @staticmethod
    def _fill(tmp: Path, pairs, num_scenes: int, sizes: dict[str, int]) -> dict:
        names = (*_STRINGS, *_TOKEN_LISTS, "sizes")
        strings: dict[str, list] = {name: [None] * num_scenes for name in names}
        memmap = None
        for row, scene in pairs:
            if not 0 <= row < num_scenes or strings["token"][row] is not None:
                raise ValueError(
                    f"row {row} is outside the {num_scenes} rows of the cache at {tmp} or given twice"
                )
            if memmap is None:
                template = {
                    name: torch.zeros(
                        _padded_shape(getattr(scene, name), name, sizes), dtype=getattr(scene, name).dtype
                    )
                    for name in _TENSOR_FIELDS
                }
                # a file per field, allocated in full (zeros), then the fields padded with -1 filled in place
                needed = num_scenes * sum(t.numel() * t.element_size() for t in template.values())
                free = shutil.disk_usage(tmp).free
                if needed > free:
                    raise _no_space(tmp.parent, needed, free)
                memmap = TensorDict(template, batch_size=[]).expand(num_scenes).memmap_like(tmp / "tensors")
                _reserve(tmp / "tensors", needed)
                for name, value in PAD_VALUES.items():
                    memmap.get(name).fill_(value)
            own = _own_sizes(scene)
            for group, n in own.items():
                if n > sizes[group]:
                    raise ValueError(
                        f"scene {scene.token!r} has {n} entries on axis {group}, more than the "
                        f"cache's {sizes[group]}: recompute the dataset sizes"
                    )
            for name in _TENSOR_FIELDS:
                value = getattr(scene, name)
                target = memmap.get(name)[row]
                if list(target.shape) != _padded_shape(value, name, sizes):
                    raise ValueError(
                        f"scene {scene.token!r}: field {name!r} has shape {tuple(value.shape)}, the "
                        f"cache holds {tuple(target.shape)} (every scene of a dataset needs the same "
                        f"image size and frame counts)"
                    )
                target[tuple(slice(0, n) for n in value.shape)] = value
            for name in _STRINGS:
                strings[name][row] = str(getattr(scene, name))
            for name in _TOKEN_LISTS:
                strings[name][row] = [str(t) for t in getattr(scene, name)]
            strings["sizes"][row] = own
        missing = [row for row, token in enumerate(strings["token"]) if token is None]
        if missing:
            raise ValueError(
                f"{len(missing)} of the {num_scenes} rows of the cache at {tmp} got no scene "
                f"(first: row {missing[0]})"
            )
        return strings

    @classmethod
    def load(cls, directory: str | os.PathLike) -> SceneCache:
        """Open the cache at ``directory`` after checking that every file it recorded is there, at its size.

        Raises:
            SceneFormatError: a file is missing, has another size than when the cache was built, or does
                not parse; the message names the file.
        """
        directory = Path(directory)
        hint = f"delete {directory} (SceneDataset rebuilds it from the logs)"
        meta_path = directory / "meta.json"
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as err:
            raise SceneFormatError(meta_path, f"unreadable scene-cache manifest ({err})", hint=hint) from err
        files = meta.get("files") if isinstance(meta, dict) else None
        if not isinstance(files, dict):
            raise SceneFormatError(meta_path, "the scene-cache manifest lists no files", hint=hint)
        for name, size in sorted(files.items()):
            path = directory / name
            if not path.is_file():
                raise SceneFormatError(path, "a file of the scene cache is missing", hint=hint)
            if path.stat().st_size != size:
                raise SceneFormatError(
                    path,
                    f"the scene-cache file has {path.stat().st_size} bytes, {size} when the cache was built "
                    "(truncated or replaced: it would read as zeros or another scene's data)",
                    hint=hint,
                )
        try:
            strings = json.loads((directory / "strings.json").read_text())
            tensors = TensorDict.load_memmap(directory / "tensors")
            return cls(directory, meta=meta, strings=strings, tensors=tensors)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise SceneFormatError(directory, f"unreadable scene cache ({type(err).__name__}: {err})",
                                   hint=hint) from err

    @classmethod
    def load_if_valid(cls, directory: str | os.PathLike, *, source_hash: str) -> SceneCache | None:
        """The cache at ``directory`` if it exists and was built from sources with ``source_hash``."""
        meta_path = Path(directory) / "meta.json"
        if not meta_path.is_file():
            return None
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError:
            return None  # a foreign or damaged meta file: the caller rebuilds the cache
        if (
            not isinstance(meta, dict)
            or meta.get("source_hash") != source_hash
            or meta.get("format_version") != FORMAT_VERSION
            or meta.get("cache_layout_version") != CACHE_LAYOUT_VERSION
        ):
            return None
        try:
            return cls.load(directory)
        except SceneFormatError as err:
            warnings.warn(f"{err}; the cache is rebuilt", stacklevel=2)
            return None

    # ---------------------------------------------------------------------------------------------
    def _stack(self, name: str, rows: list[int]) -> NonTensorStack:
        """Strings (or padded token lists) ``name`` of ``rows`` as a stack; one object per scene, once."""
        objects = self._objects.setdefault(name, [None] * len(self))
        picked = [objects[i] for i in rows]
        if any(p is None for p in picked):  # identity only: NonTensorData has no truth value
            for k, i in enumerate(rows):
                if objects[i] is None:
                    value = self._strings[name][i]
                    if name in _TOKEN_LISTS:
                        value = value + [""] * (self.sizes[_TOKEN_LISTS[name]] - len(value))
                    objects[i] = NonTensorData(value)
                picked[k] = objects[i]
        return NonTensorStack(*picked)

    def gather(self, indices: Sequence[int] | torch.Tensor) -> Scene:
        """Scenes ``indices`` as one padded ``Scene [B]`` (the cache's sizes on every variable axis)."""
        index = as_indices(indices)
        if index.numel() and (int(index.min()) < -len(self) or int(index.max()) >= len(self)):
            raise IndexError(f"scene index out of range for a cache of {len(self)} scenes")
        index = index % max(len(self), 1)
        # index_select per field: faster than indexing the TensorDict at once (benchmarks/results/
        # design_notes.md)
        out = TensorDict(
            {name: torch.index_select(value, 0, index) for name, value in self._fields},
            batch_size=[index.numel()],
        )
        rows = index.tolist()
        for name in (*_STRINGS, *_TOKEN_LISTS):
            out._set_str(name, self._stack(name, rows), inplace=False, validated=True)
        return Scene.from_tensordict(out)

    def scene(self, i: int) -> Scene:
        """Scene ``i`` unpadded: its own sizes, exactly as written."""
        i = int(as_indices([i])[0]) if not isinstance(i, torch.Tensor) else int(as_indices(i)[0])
        if not -len(self) <= i < len(self):
            raise IndexError(f"scene index {i} out of range for a cache of {len(self)} scenes")
        i = i % len(self)
        own = self._strings["sizes"][i]
        fields = {}
        for name in _TENSOR_FIELDS:
            value = self._tensors.get(name)[i]
            for dim, group in VARIABLE_DIMS.get(name, ()):
                value = value.narrow(dim, 0, own[group])
            fields[name] = value.clone()
        td = TensorDict(fields, batch_size=[])
        for name in _STRINGS:
            td.set_non_tensor(name, self._strings[name][i])
        for name in _TOKEN_LISTS:
            td.set_non_tensor(name, list(self._strings[name][i]))
        return Scene.from_tensordict(td)
