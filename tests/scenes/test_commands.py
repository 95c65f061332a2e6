import json

import pytest

from explorevla_rl.cli import main
from explorevla_rl.scenes import read_log, write_dataset, write_log
from explorevla_rl.scenes.commands import check_dataset, summarize

from .io_factories import random_scene


@pytest.fixture
def dataset_dir(tmp_path):
    train = [random_scene(i, log_name=f"log_{i % 2}") for i in range(4)]
    test = [random_scene(10 + i, log_name="log_2", split="test") for i in range(2)]
    for s in test:
        s.source = "navsim"
    return write_dataset(tmp_path / "ds", {"train": train, "test": test})


def test_info_counts_by_split_type_and_source(dataset_dir, capsys):
    summary = summarize(dataset_dir)
    assert summary["scenes"] == 6 and summary["files"] == 3
    assert summary["by_split"] == {"test": 2, "train": 4}
    assert summary["by_scene_type"] == {"curve": 3, "straight": 3}
    assert summary["by_source"] == {"navsim": 2, "synthetic": 4}
    assert main(["scenes", "info", str(dataset_dir)]) == 0
    out = capsys.readouterr().out
    assert "6 scenes in 3 file(s)" in out and "by split: test 2, train 4" in out
    assert main(["scenes", "info", str(dataset_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["by_source"]["navsim"] == 2
    assert main(["scenes", "info", str(dataset_dir / "logs" / "log_2.mcap")]) == 0
    assert "2 scenes in 1 file(s)" in capsys.readouterr().out


def test_info_on_a_missing_directory_fails_clearly(tmp_path, capsys):
    assert main(["scenes", "info", str(tmp_path / "none")]) == 1
    assert "looked for" in capsys.readouterr().err


def test_check_passes_a_sound_dataset(dataset_dir, capsys):
    assert main(["scenes", "check", str(dataset_dir)]) == 0
    assert "3 of 3 file(s) ok, 0 damaged" in capsys.readouterr().out


def test_check_reports_first_damaged_record_and_salvages(dataset_dir, tmp_path, capsys):
    log = dataset_dir / "logs" / "log_1.mcap"
    data = bytearray(log.read_bytes())
    data[len(data) // 3] ^= 0x10  # inside the single chunk
    log.write_bytes(bytes(data))
    assert main(["scenes", "check", str(dataset_dir)]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "log_1.mcap: chunk 0 at byte offset" in out and "--salvage OUT" in out
    assert "2 of 3 file(s) ok, 1 damaged" in out
    assert main(["scenes", "check", str(dataset_dir), "--salvage", str(tmp_path / "saved")]) == 1
    out = capsys.readouterr().out
    assert "logs/log_1.mcap: kept 0/1 chunks, 0/2 scenes" in out and "dataset of 4 scenes written" in out
    assert main(["scenes", "check", str(tmp_path / "saved")]) == 0
    assert summarize(tmp_path / "saved")["scenes"] == 4


def test_check_and_salvage_one_cut_file(tmp_path, capsys):
    scenes = [random_scene(i, image_hw=(64, 112)) for i in range(12)]
    path = tmp_path / "log_a.mcap"
    write_log(path, scenes, log_name="log_a")
    path.write_bytes(path.read_bytes()[:-200_000])
    assert main(["scenes", "check", str(path), "--salvage", str(tmp_path / "out")]) == 1
    out = capsys.readouterr().out
    assert "the file was cut short" in out and "salvage" in out
    saved = read_log(tmp_path / "out" / "log_a.mcap")
    assert 0 < len(saved) < len(scenes) and [s.token for s in saved] == [
        s.token for s in scenes[: len(saved)]
    ]


def test_check_dataset_notices_index_and_files_disagreeing(dataset_dir):
    (dataset_dir / "logs" / "log_2.mcap").unlink()
    problems = check_dataset(dataset_dir)
    assert "listed in index.json but missing" in problems["logs/log_2.mcap"][0].problem
    assert problems["logs/log_0.mcap"] == []


def test_scenes_without_subcommand_prints_help(capsys):
    assert main(["scenes"]) == 2
    assert "info" in capsys.readouterr().out


def test_generate_refuses_a_history_the_ego_cannot_place_before_writing_anything(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["scenes", "generate", "--out", str(out), "--num-scenes", "2", "--past-frames", "4"]) == 2
    assert "past_frames must be an int from 0 to 3 (the ego history reaches back 1.5 s), got 4" in \
        capsys.readouterr().err
    assert not out.exists()
