import hashlib
import json

import pytest

from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.synthetic.cli import add_generate_parser, add_render_parser
from explorevla_rl.scenes.synthetic.generate import generate_dataset, plan_dataset, scene_seed


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and "cache" not in p.relative_to(root).parts}


def test_same_seed_gives_byte_identical_files(tmp_path):
    a = generate_dataset(tmp_path / "a", num_scenes=5, seed=3, image_hw=(8, 14))
    b = generate_dataset(tmp_path / "b", num_scenes=5, seed=3, image_hw=(8, 14), workers=2)
    c = generate_dataset(tmp_path / "c", num_scenes=5, seed=4, image_hw=(8, 14))
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)
    ds = SceneDataset(a)
    assert len(ds) == 5 and sorted(set(ds.splits)) == ["test", "train"]
    index = json.loads((a / "index.json").read_text())
    assert {e["scene_type"] for e in index["scenes"]} == {"straight", "curve", "intersection", "merge"}


def test_plan_groups_scenes_into_logs_and_splits():
    plans = plan_dataset(num_scenes=50, seed=1, test_fraction=0.2)
    assert sum(p.split == "test" for p in plans) == 10
    assert len({p.log_name for p in plans if p.split == "train"}) == 2  # 40 train scenes, 20 per log
    assert len({p.token for p in plans}) == 50 and len({p.seed for p in plans}) == 50
    assert plans[3].seed == scene_seed(1, 3)
    times = [p.timestamp_us for p in plans if p.log_name == plans[0].log_name]
    assert times == sorted(times) and len(set(times)) == len(times)


def test_extra_training_scenes_leave_the_test_split_as_it_is():
    plans = plan_dataset(num_scenes=50, seed=1, test_fraction=0.2)
    more = plan_dataset(num_scenes=50, seed=1, test_fraction=0.2, extra_train_scenes=30)
    assert [p for p in more if p.split == "test"] == [p for p in plans if p.split == "test"]
    assert [p for p in more[:40]] == [p for p in plans[:40]]  # the first training scenes too
    extra = more[50:]
    assert len(extra) == 30 and {p.split for p in extra} == {"train"}
    assert len({p.token for p in more}) == 80 and len({p.seed for p in more}) == 80
    assert len({p.log_name for p in more if p.split == "train"}) == 4  # 70 train scenes, 20 per log
    times = [p.timestamp_us for p in more if p.log_name == extra[-1].log_name]
    assert len(set(times)) == len(times)


def test_extra_test_scenes_come_after_every_other_scene_and_change_none_of_them():
    more = plan_dataset(num_scenes=50, seed=1, test_fraction=0.2, extra_train_scenes=30)
    most = plan_dataset(num_scenes=50, seed=1, test_fraction=0.2, extra_train_scenes=30, extra_test_scenes=25)
    assert most[:80] == more  # every scene of the smaller dataset, in its place
    extra = most[80:]
    assert len(extra) == 25 and {p.split for p in extra} == {"test"}
    tests = [p for p in most if p.split == "test"]
    assert tests[:10] == [p for p in more if p.split == "test"] and tests[10:] == extra
    assert len({p.token for p in most}) == 105 and len({(p.log_name, p.timestamp_us) for p in tests}) == 35


@pytest.mark.parametrize(("kwargs", "match"), [({"num_scenes": 0}, "num_scenes must be >= 1"),
                                               ({"num_scenes": 3, "test_fraction": 1.0}, "test_fraction"),
                                               ({"num_scenes": 3, "extra_train_scenes": -1},
                                                "extra_train_scenes must be >= 0"),
                                               ({"num_scenes": 3, "extra_test_scenes": -2},
                                                "extra_test_scenes must be >= 0, got -2")])
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        plan_dataset(seed=0, **kwargs)


def test_cli_generate_then_render(tmp_path, capsys):
    import argparse

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    add_generate_parser(sub)
    add_render_parser(sub)
    out = tmp_path / "ds"
    args = parser.parse_args(["generate", "--out", str(out), "--num-scenes", "4", "--seed", "9",
                              "--image-size", "8", "14", "--workers", "1", "--quiet"])
    assert args.func(args) == 0
    assert "wrote 4 synthetic scenes" in capsys.readouterr().out
    token = SceneDataset(out).tokens[1]
    png = tmp_path / "scene.png"
    args = parser.parse_args(["render", token, "--scenes", str(out), "--out", str(png)])
    assert args.func(args) == 0 and png.stat().st_size > 1000
    args = parser.parse_args(["render", "nope", "--scenes", str(out), "--out", str(png)])
    with pytest.raises(SystemExit, match="no scene with token 'nope'"):
        args.func(args)
