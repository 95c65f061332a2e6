import json
import os

import pytest
import torch

from explorevla_rl.scenes import SceneDataset, stack_scenes, write_dataset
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
