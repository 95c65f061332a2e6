import hashlib
import json
import os
import pickle
import re

import pytest
import torch

from explorevla_rl.scenes import SceneDataset, SceneFormatError, read_log, write_dataset

from .io_factories import assert_scenes_equal, random_scene


def _splits():
    train = [random_scene(i, log_name=f"log_{i % 2}", num_agents=1 + i, split="train") for i in range(4)]
    test = [random_scene(10 + i, log_name="log_1", num_polygons=6, split="") for i in range(2)]
    return {"train": train, "test": test}


@pytest.fixture
def dataset_dir(tmp_path):
    return write_dataset(tmp_path / "ds", _splits())


def test_layout_and_index(dataset_dir):
    assert sorted(p.name for p in (dataset_dir / "logs").iterdir()) == ["log_0.mcap", "log_1.mcap"]
    index = json.loads((dataset_dir / "index.json").read_text())
    entries = {e["token"]: e for e in index["scenes"]}
    assert [e["token"] for e in index["scenes"]] == [f"tok_{i}" for i in (0, 1, 2, 3, 10, 11)]
    assert entries["tok_3"] == {
        "token": "tok_3",
        "file": "logs/log_1.mcap",
        "log_name": "log_1",
        "start_ns": 3 * 500_000_000,
        "end_ns": 3 * 500_000_000,
        "split": "train",
        "scene_type": "curve",
        "source": "synthetic",
    }
    assert entries["tok_10"]["split"] == "test"
    assert index["sizes"] == {"A": 4, "Q": 6, "V": 5, "C": 7, "L": 2, "R": 9}
    in_log_1 = [s.token for s in read_log(dataset_dir / "logs/log_1.mcap")]
    assert in_log_1 == ["tok_1", "tok_3", "tok_10", "tok_11"]  # time order within a log


def test_indexing_by_int_and_token_gives_the_written_scene(dataset_dir):
    originals = {s.token: s for scenes in _splits().values() for s in scenes}
    for cache in (False, True):
        ds = SceneDataset(dataset_dir, cache=cache)
        assert len(ds) == 6 and ds.tokens[-1] == "tok_11"
        assert ds.splits == ["train"] * 4 + ["test"] * 2
        assert ds.scene_types == ["straight", "curve", "straight", "curve", "straight", "curve"]
        for i, token in enumerate(ds.tokens):
            expected = originals[token].clone()
            if expected.data_split == "":
                expected.data_split = "test"  # filled in from the split it was listed under
            assert_scenes_equal(expected, ds[i])
            assert_scenes_equal(expected, ds[token])
        assert_scenes_equal(ds[-1], ds["tok_11"])
        with pytest.raises(IndexError, match="out of range for 6 scenes"):
            ds[6]
        with pytest.raises(KeyError, match="no scene 'missing'"):
            ds["missing"]


def test_split_filter_and_common_batch_shapes(dataset_dir):
    train, test = SceneDataset(dataset_dir, split="train"), SceneDataset(dataset_dir, split="test")
    assert train.tokens == ["tok_0", "tok_1", "tok_2", "tok_3"] and test.tokens == ["tok_10", "tok_11"]
    a, b = train.batch([0, 1]), test.batch(torch.tensor([1]))
    assert a.agent_pose.shape[1:] == b.agent_pose.shape[1:] == (4, 51, 3)
    assert a.polygon_xy.shape[1:] == b.polygon_xy.shape[1:] == (6, 5, 2)
    with pytest.raises(ValueError, match=r"no split 'val'.*\['test', 'train'\]"):
        SceneDataset(dataset_dir, split="val")


def test_missing_or_empty_directory_says_where_it_looked(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no scene dataset at .*nothing.*looked for .*json.*not"):
        SceneDataset(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty/index.json.*holds no scene dataset.*scenes generate"):
        SceneDataset(tmp_path / "empty")


def test_write_dataset_refuses_bad_input(tmp_path):
    scene = random_scene(0, split="test")
    with pytest.raises(ValueError, match="data_split 'test': set it to 'train'"):
        write_dataset(tmp_path / "a", {"train": [scene]})
    nameless = random_scene(1, log_name="")
    with pytest.raises(ValueError, match="needs a log_name"):
        write_dataset(tmp_path / "a", {"train": [nameless]})
    with pytest.raises(ValueError, match="appears twice"):
        write_dataset(tmp_path / "a", {"train": [random_scene(2)], "test": [random_scene(2, split="test")]})
    with pytest.raises(ValueError, match="one image size"):
        write_dataset(tmp_path / "a", {"train": [random_scene(3), random_scene(4, image_hw=(4, 4))]})


def test_same_scenes_give_identical_files(tmp_path):
    def digest(root):
        files = sorted(p for p in root.rglob("*") if p.is_file())
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    first, second = write_dataset(tmp_path / "a", _splits()), write_dataset(tmp_path / "b", _splits())
    assert digest(first) == digest(second)


def test_dataset_pickles_without_open_files(dataset_dir):
    ds = SceneDataset(dataset_dir, cache=False)
    first = ds[0]
    clone = pickle.loads(pickle.dumps(ds))
    assert_scenes_equal(first, clone[0])


def test_a_failed_rewrite_loses_nothing(dataset_dir):
    before = {p.name: p.read_bytes() for p in (dataset_dir / "logs").iterdir()}
    index = (dataset_dir / "index.json").read_bytes()
    splits = _splits()
    bad = splits["test"][-1]
    bad.polygon_layer = bad.polygon_layer[:2]  # inconsistent, in the last log written
    with pytest.raises(SceneFormatError, match=r"scene 'tok_11'.*'polygon_layer' has 2 entries"):
        write_dataset(dataset_dir, splits)
    assert {p.name: p.read_bytes() for p in (dataset_dir / "logs").iterdir()} == before
    assert (dataset_dir / "index.json").read_bytes() == index


def test_streaming_writer_gives_the_same_dataset_as_write_dataset(tmp_path):
    from explorevla_rl.scenes import DatasetWriter

    splits = _splits()
    whole = write_dataset(tmp_path / "whole", splits)
    by_log: dict[str, list] = {}
    for split, scenes in splits.items():
        for scene in scenes:
            by_log.setdefault(scene.log_name, []).append((split, scene))
    with DatasetWriter(tmp_path / "stream") as writer:
        for log_name in sorted(by_log):
            names, scenes = zip(*by_log[log_name])
            writer.write_log(list(scenes), split=list(names))
    a, b = SceneDataset(whole, cache=False), SceneDataset(tmp_path / "stream", cache=False)
    # the stream lists each split's scenes in the order they were written (log by log)
    assert b.tokens == ["tok_0", "tok_2", "tok_1", "tok_3", "tok_10", "tok_11"]
    assert dict(zip(a.tokens, a.splits)) == dict(zip(b.tokens, b.splits))
    for token in a.tokens:
        assert_scenes_equal(a[token], b[token])
    index_a = json.loads((whole / "index.json").read_text())
    index_b = json.loads((tmp_path / "stream" / "index.json").read_text())
    assert index_a["sizes"] == index_b["sizes"]
    assert sorted(index_a["scenes"], key=str) == sorted(index_b["scenes"], key=str)


def test_streaming_writer_errors_and_interruption(tmp_path):
    from explorevla_rl.scenes import DatasetWriter

    root = write_dataset(tmp_path / "ds", _splits())
    assert (root / "index.json").exists()
    one = random_scene(50, log_name="log_9", split="train")
    with pytest.raises(RuntimeError, match="conversion failed"), DatasetWriter(root) as writer:
        writer.write_log([one], split="train")
        raise RuntimeError("conversion failed")
    # the stale index (which listed logs this writer may have replaced) is gone; the new log is complete
    assert not (root / "index.json").exists()
    assert [s.token for s in read_log(root / "logs" / "log_9.mcap")] == ["tok_50"]
    writer = DatasetWriter(tmp_path / "other")
    writer.write_log([one], split="train")
    with pytest.raises(ValueError, match="log 'log_9' was already written"):
        writer.write_log([random_scene(51, log_name="log_9", split="train")], split="train")
    with pytest.raises(ValueError, match="write_log writes one log at a time"):
        writer.write_log([random_scene(52, log_name="a", split="train"),
                          random_scene(53, log_name="b", split="train")], split="train")
    with pytest.raises(ValueError, match="split lists 2 names for 1 scenes"):
        writer.write_log([random_scene(54, log_name="c", split="train")], split=["train", "test"])
    with pytest.raises(ValueError, match="token 'tok_50' appears twice"):
        writer.write_log([random_scene(50, log_name="d", split="train")], split="train")
    with pytest.raises(ValueError, match="no scenes given"):
        DatasetWriter(tmp_path / "empty").close()


def test_a_second_writer_of_one_directory_fails_naming_the_holder(tmp_path):
    from explorevla_rl.scenes import DatasetWriter

    splits = _splits()
    first = DatasetWriter(tmp_path / "ds")
    first.write_log([s for s in splits["train"] if s.log_name == "log_0"], split="train")
    second = DatasetWriter(tmp_path / "ds")
    busy = rf"the dataset at {tmp_path / 'ds'} is being written by another writer \(process {os.getpid()}"
    with pytest.raises(BlockingIOError, match=busy + r" holds .*\.write\.lock\)"):
        second.write_log([random_scene(60, log_name="log_7", split="train")], split="train")
    assert not (tmp_path / "ds" / "logs" / "log_7.mcap").exists()
    first.close()
    write_dataset(tmp_path / "ds", splits)  # free again once the first writer closed
    assert len(SceneDataset(tmp_path / "ds", cache=False)) == 6


def test_generate_into_a_directory_being_written_fails_and_leaves_it_alone(tmp_path, capsys):
    """`scenes generate` into a directory another writer holds: it fails with one line naming the holder
    and exit code 2 (before: it mixed the logs and exited 0), and the first writer's dataset is intact."""
    from explorevla_rl.cli import main
    from explorevla_rl.scenes import DatasetWriter

    holder = DatasetWriter(tmp_path / "ds")
    holder.write_log([random_scene(0, log_name="log_0", split="train")], split="train")
    argv = ["scenes", "generate", "--out", str(tmp_path / "ds"), "--num-scenes", "2", "--seed", "0",
            "--image-size", "16", "32", "--workers", "1"]
    assert main(argv) == 2
    assert "is being written by another writer" in capsys.readouterr().err
    with pytest.raises(BlockingIOError, match="is being written by another writer"):
        main([*argv, "--debug"])  # the exception itself behind --debug
    assert sorted(p.name for p in (tmp_path / "ds" / "logs").iterdir()) == ["log_0.mcap"]
    holder.close()
    assert SceneDataset(tmp_path / "ds", cache=False).tokens == ["tok_0"]


def test_writers_of_one_path_never_share_a_temporary_file(tmp_path):
    """Each atomic write has a temporary file of its own: a write into the same path while another is
    under way (another process writing the same log) leaves both complete, the last rename winning."""
    from explorevla_rl.scenes.mcap_records import atomic_write

    target = tmp_path / "log.mcap"
    seen = []

    def inner(stream):
        stream.write(b"inner")
        seen.extend(sorted(p.name for p in tmp_path.iterdir()))

    def outer(stream):
        stream.write(b"outer")
        atomic_write(target, inner)

    atomic_write(target, outer)
    own = rf"log\.mcap\.{os.getpid()}-[0-9a-f]{{8}}\.partial"  # this process, a random part
    assert len(seen) == 2 and all(re.fullmatch(own, name) for name in seen)
    assert target.read_bytes() == b"outer"
    assert [p.name for p in tmp_path.iterdir()] == ["log.mcap"]


def test_a_full_disk_names_the_log_being_written_and_leaves_no_partial_file(small_tmpfs):
    """Writing 12 logs of about 190 kB to a 2 MiB disk: ENOSPC named the log (it named no file)."""
    scenes = [random_scene(i, log_name=f"log_{i:02d}", image_hw=(64, 112)) for i in range(12)]
    with pytest.raises(OSError, match=rf"no space left on the device while writing {small_tmpfs}/ds/logs/"
                                      r"log_\d+\.mcap \([\d,]+ bytes written, [\d,]+ free\)") as err:
        write_dataset(small_tmpfs / "ds", {"train": scenes})
    assert err.value.errno == 28
    logs = sorted(p.name for p in (small_tmpfs / "ds" / "logs").iterdir())
    assert logs and all(name.endswith(".mcap") for name in logs)  # complete logs only
    assert not (small_tmpfs / "ds" / "index.json").exists()


@pytest.mark.parametrize(
    ("edit", "problem"),
    [
        (lambda index: index["scenes"][2].pop("split"), r"scenes\[2\] has no 'split'"),
        (lambda index: index["scenes"][1].update(start_ns="late"),
         r"scenes\[1\]\.start_ns must be an integer, got 'late'"),
        (lambda index: index["scenes"][0].update(file="../../etc/passwd"),
         r"scenes\[0\]\.file '\.\./\.\./etc/passwd' must be a path inside logs/"),
        (lambda index: index.update(scenes={"tok_0": {}}), "'scenes' must be a list"),
        (lambda index: index["sizes"].update(A=-1), "'sizes' must map size groups to non-negative integers"),
    ],
)
def test_a_damaged_index_entry_is_named(dataset_dir, edit, problem):
    """A missing 'split' raised KeyError 'split' from deep inside SceneDataset."""
    path = dataset_dir / "index.json"
    index = json.loads(path.read_text())
    edit(index)
    path.write_text(json.dumps(index))
    with pytest.raises(SceneFormatError, match=rf"{path}: damaged dataset index: {problem}"):
        SceneDataset(dataset_dir)
