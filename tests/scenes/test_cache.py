import errno
import json
import os
import re
import subprocess
import sys

import pytest
import torch

from explorevla_rl.scenes import SceneDataset, SceneFormatError, stack_scenes, write_dataset
from explorevla_rl.scenes.cache import SceneCache

from .io_factories import assert_scenes_equal, random_scene


def _scenes(scale=1.0):
    out = []
    for i in range(5):
        s = random_scene(i, log_name=f"log_{i % 2}", num_agents=i, num_polygons=1 + i, num_lights=i % 3)
        s.agent_pose = s.agent_pose * scale
        out.append(s)
    return out


def _assert_batches_equal(a, b):
    assert a.batch_size == b.batch_size
    for name, value in a._tensordict.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b.get(name).dtype and torch.equal(value, b.get(name)), name
    for name in ("token", "log_name", "source", "data_split", "scene_type", "command_text"):
        assert list(getattr(a, name)) == list(getattr(b, name)), name
    for i in range(a.batch_size[0]):
        assert list(a[i].agent_tokens) == list(b[i].agent_tokens)
        assert list(a[i].polygon_tokens) == list(b[i].polygon_tokens)


def test_cached_batch_equals_stacked_direct_reads(tmp_path):
    root = write_dataset(tmp_path / "ds", {"train": _scenes()})
    ds = SceneDataset(root)
    rows = [4, 0, 2, 2, -1]
    direct = stack_scenes([ds.read(i) for i in rows], sizes=ds.sizes)
    cached = ds.batch(rows)
    _assert_batches_equal(direct, cached)
    assert (cached.polygon_layer[1, 1:] == -1).all()  # padding value of stack_scenes kept
    assert not cached.agent_valid[1].any() and not cached.agent_valid[2, 2:].any()  # padded agents invalid
    assert torch.equal(cached.agent_pose[2, :2], ds.read(2).agent_pose)
    for i in range(len(ds)):
        assert_scenes_equal(ds.read(i), ds[i])  # unpadded from the cache, as written


def test_cache_location_meta_and_built_once(tmp_path):
    root = write_dataset(tmp_path / "ds", {"train": _scenes()[:3], "test": [random_scene(9, split="test")]})
    SceneDataset(root, split="train").batch([0])
    meta_path = root / "cache" / "train" / "meta.json"
    meta = json.loads(meta_path.read_text())
    assert meta["format_version"] == 1 and meta["num_scenes"] == 3 and len(meta["source_hash"]) == 64
    assert meta["sizes"] == SceneDataset(root).sizes
    built_at = meta_path.stat().st_mtime_ns
    SceneDataset(root, split="train").batch([1, 2])
    assert meta_path.stat().st_mtime_ns == built_at  # reused, not rebuilt
    fresh = SceneDataset(root)
    fresh[0]  # one scene never starts a cache build
    assert not (root / "cache" / "all").exists()
    fresh.batch([0])
    assert (root / "cache" / "all" / "meta.json").is_file()
    assert fresh._ready_cache() is fresh.cache()  # single scenes now come from the cache


def test_cache_rebuilds_when_the_files_change(tmp_path):
    root = write_dataset(tmp_path / "ds", {"train": _scenes()})
    before = SceneDataset(root).batch([3]).agent_pose.clone()
    old_hash = SceneDataset(root).source_hash()
    write_dataset(root, {"train": _scenes(scale=2.0)})
    ds = SceneDataset(root)
    assert ds.source_hash() != old_hash
    assert torch.equal(ds.batch([3]).agent_pose, before * 2.0)
    # touching one log (same bytes, new mtime) is a change too
    hash_before = ds.source_hash()
    log = root / "logs" / "log_0.mcap"
    stat = log.stat()
    os.utime(log, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))
    assert SceneDataset(root).source_hash() != hash_before


def test_cache_build_refuses_mismatched_scenes(tmp_path):
    sizes = {"A": 1, "Q": 4, "V": 5, "C": 7, "L": 2, "R": 9}
    with pytest.raises(ValueError, match="has 3 entries on axis A, more than the cache's 1"):
        SceneCache.build(tmp_path / "c", [random_scene(0, num_agents=3)], sizes=sizes, source_hash="x")
    with pytest.raises(ValueError, match="needs the same image size"):
        SceneCache.build(
            tmp_path / "c",
            [random_scene(0, num_agents=1), random_scene(1, num_agents=1, image_hw=(2, 2))],
            sizes=sizes,
            source_hash="x",
        )
    with pytest.raises(ValueError, match=r"1 of the 2 rows .* got no scene"):
        SceneCache.build(
            tmp_path / "c", [random_scene(0, num_agents=1)], sizes=sizes, source_hash="x", num_scenes=2
        )
    assert not (tmp_path / "c").exists()  # nothing half-built left behind
    cache = SceneCache.build(tmp_path / "c", [random_scene(0, num_agents=1)], sizes=sizes, source_hash="x")
    with pytest.raises(IndexError, match="out of range for a cache of 1"):
        cache.gather([1])


_BUILD_TOO_BIG = """
import sys
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scenes.cache import SceneCache
scenes = [Scene.blank(num_agents=3, token=f"s{i}", image_hw=(64, 64)) for i in range(40)]
sizes = {"A": 3, "Q": 0, "V": 4, "C": 2, "L": 0, "R": 50}
SceneCache.build(sys.argv[1], scenes, sizes=sizes, source_hash="h")
"""


def test_a_full_disk_raises_enospc_naming_path_and_bytes_instead_of_sigbus(small_tmpfs):
    """40 scenes of 64x64 frames need about 4 MB on a 2 MiB disk: an OSError, not a SIGBUS, and no
    temporary build directory left behind."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    run = subprocess.run([sys.executable, "-c", _BUILD_TOO_BIG, str(small_tmpfs / "c")], capture_output=True,
                         text=True, env=env, timeout=120)
    assert run.returncode == 1, (run.returncode, run.stderr[-2000:])  # -7 = killed by SIGBUS
    assert re.search(rf"OSError: \[Errno 28\] no space for the scene cache at {small_tmpfs}: it needs "
                     r"[\d,]+ bytes, [\d,]+ are free", run.stderr), run.stderr[-2000:]
    assert list(small_tmpfs.iterdir()) == []


def test_memmap_files_are_allocated_before_they_are_written(small_tmpfs):
    """The free-space check can pass and the disk still fill before the pages are written (another writer):
    the files' blocks are reserved up front, so that fails with ENOSPC too."""
    from explorevla_rl.scenes.cache import _reserve

    tensors = small_tmpfs / "c.building-1" / "tensors"
    tensors.mkdir(parents=True)
    with open(tensors / "camera_image.memmap", "wb") as fh:
        fh.truncate(4 << 20)  # a sparse 4 MiB file on the 2 MiB disk, as a memmap is created
    with pytest.raises(OSError, match=r"no space for the scene cache at .*: it needs 4,194,304 bytes") as err:
        _reserve(tensors, 4 << 20)
    assert err.value.errno == errno.ENOSPC


def test_stale_build_directories_of_dead_processes_are_removed_on_open(tmp_path):
    root = write_dataset(tmp_path / "ds", {"train": _scenes()[:2]})
    ds = SceneDataset(root)
    ds.batch([0])
    cache_dir = root / "cache" / "all"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True)
    stale = cache_dir.with_name(f"all.building-{int(dead.stdout)}")  # a build killed with SIGKILL
    (stale / "tensors").mkdir(parents=True)
    alive = cache_dir.with_name(f"all.building-{os.getppid()}")  # a build still running elsewhere
    alive.mkdir()
    SceneDataset(root)[0]  # opening the cache
    assert not stale.exists() and alive.exists()
    stale = cache_dir.with_name(f"train.building-{int(dead.stdout)}")
    (stale / "tensors").mkdir(parents=True)
    SceneDataset(root, split="train").batch([1])  # a build of cache/train
    assert not stale.exists() and alive.exists()


def _depth_scenes(depth_m: float):
    scenes = []
    for i in range(3):
        s = random_scene(i, log_name="log_0")
        s.camera_depth_m = torch.full_like(s.camera_depth_m, depth_m)
        scenes.append(s)
    return scenes


@pytest.mark.parametrize("damage", ["truncated", "deleted"])
def test_a_damaged_cache_file_is_detected_on_open_and_rebuilt(tmp_path, damage):
    """A truncated memmap file read as zeros (empty depth), a deleted one raised AttributeError: the
    manifest's file sizes catch both on open; the dataset warns naming the file and rebuilds."""
    root = write_dataset(tmp_path / "ds", {"train": _depth_scenes(7.0)})
    assert SceneDataset(root).batch([2]).camera_depth_m.eq(7.0).all()
    target = root / "cache" / "all" / "tensors" / "camera_depth_m.memmap"
    if damage == "truncated":
        os.truncate(target, target.stat().st_size // 2)
    else:
        target.unlink()
    why = r"(has \d+ bytes, \d+ when the cache was built|missing)"
    with pytest.warns(UserWarning, match=rf"{target}: .*{why}"):
        batch = SceneDataset(root).batch([2])
    assert batch.camera_depth_m.eq(7.0).all()
    if damage == "deleted":
        target.unlink()
    else:
        os.truncate(target, 10)
    with pytest.raises(SceneFormatError, match=r"camera_depth_m\.memmap"):  # the cache itself refuses
        SceneCache.load(target.parent.parent)


def test_a_same_size_rewrite_of_a_log_with_its_mtime_kept_rebuilds_the_cache(tmp_path):
    """The log's own CRCs (summary, data section) are part of the cache key: a rewrite of the same size,
    its mtime put back, no longer serves the old scene."""
    def scene(seed):  # one scene whose index entry does not depend on the seed
        s = random_scene(seed, token="tok_0", log_name="log_0", timestamp_us=1_000_000)
        s.scene_type, s.source = "straight", "synthetic"
        return s

    root = write_dataset(tmp_path / "ds", {"train": [scene(110)]})
    log, index = root / "logs" / "log_0.mcap", (root / "index.json").read_bytes()
    before = SceneDataset(root).batch([0]).agent_pose.clone()
    stat = log.stat()
    write_dataset(root, {"train": [scene(111)]})
    assert log.stat().st_size == stat.st_size  # the same size (random values compress alike)
    assert (root / "index.json").read_bytes() == index
    os.utime(log, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    fresh = SceneDataset(root).batch([0]).agent_pose
    assert not torch.equal(fresh, before)
    assert torch.equal(fresh, SceneDataset(root, cache=False).batch([0]).agent_pose)


@pytest.mark.parametrize(
    ("indices", "match"),
    [
        ([0.0, 1.7], r"scene indices must be integers, got float 0.0 at position 0"),
        ([0, 1.7], r"scene indices must be integers, got float 1.7 at position 1"),
        ([True, 0], r"scene indices must be integers, got bool True at position 0"),
        (torch.tensor([0.0, 2.9]), r"scene indices must be an integer tensor, got torch.float32"),
        (torch.tensor([True, False]), r"scene indices must be an integer tensor, got torch.bool"),
    ],
)
@pytest.mark.parametrize("cache", [True, False])
def test_float_and_bool_indices_are_refused_not_truncated(tmp_path, indices, match, cache):
    """ds.batch([0, 1.7]) gave scenes 0 and 1 (1.7 truncated); a bool mask gave scenes 1 and 0."""
    ds = SceneDataset(write_dataset(tmp_path / "ds", {"train": _scenes()[:3]}), cache=cache)
    with pytest.raises(TypeError, match=match):
        ds.batch(indices)
    with pytest.raises(TypeError, match=r"scene indices must be integers, got float 1.5"):
        ds[1.5]
    assert list(ds.batch(torch.tensor([2, 0])).token) == ["tok_2", "tok_0"]  # integer tensors as before
    assert ds[torch.tensor(1)].token == "tok_1"


def test_a_read_only_dataset_gets_its_cache_in_the_user_cache_directory(small_tmpfs, tmp_path, monkeypatch):
    """The default cache inside a read-only dataset raised OSError EROFS; it is now built under
    $XDG_CACHE_HOME with a warning saying so, and found there by the next open."""
    root = write_dataset(small_tmpfs / "ds", {"train": _scenes()[:3]})
    remount = subprocess.run(["mount", "-o", "remount,ro", str(small_tmpfs)], capture_output=True)
    if remount.returncode != 0:
        pytest.skip(f"cannot remount the tmpfs read-only: {remount.stderr.decode().strip()}")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "user-cache"))
    ds = SceneDataset(root)
    with pytest.warns(UserWarning, match=rf"the dataset at {root} cannot be written \(Read-only file system: "
                                         rf".*\): its scene cache is built in {tmp_path}/user-cache/"):
        batch = ds.batch([2, 0])
    assert list(batch.token) == ["tok_2", "tok_0"]
    assert ds.cache().directory == ds.fallback_cache_dir and (ds.fallback_cache_dir / "meta.json").is_file()
    again = SceneDataset(root)
    assert again._ready_cache() is not None  # found without a build, without a warning
    assert_scenes_equal(again[1], SceneDataset(root, cache=False)[1])
