"""``explorevla-rl convert navsim`` end to end: fixture pickles + JPEGs + the toy GeoPackage -> a dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from explorevla_rl import schema
from explorevla_rl.cli import main
from explorevla_rl.convert.navsim_cli import read_tokens
from explorevla_rl.convert.openscene import to_global
from explorevla_rl.scenes.dataset import SceneDataset
from tests.convert import fixtures_openscene as fx

O_X, O_Y = fx.ORIGIN


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim_cli")
    return root, fx.write_dataset_inputs(root)


def _args(d, out, *extra):
    return ["convert", "navsim", "--logs", str(d["logs"]), "--sensors", str(d["sensors"]), "--maps",
            str(d["maps"]), "--out", str(out), "--image-size", "16", "28", "--quiet", *extra]


@pytest.fixture(scope="module")
def pdm_closed(inputs):
    root, d = inputs
    assert main(_args(d, root / "out", "--split", "navtrain")) == 0
    return SceneDataset(root / "out", cache=False)


def test_drivable_polygons_route_and_lights_from_the_geopackage(pdm_closed):
    scene = pdm_closed[fx.frame_token(3)]
    # the map spec's toy map: tokens and layers in NAVSIM's drivable-map order
    assert scene.polygon_tokens == ["100", "200", "1000", "2000", "3000", "400"]
    layers = schema.MapLayer
    assert scene.polygon_layer.tolist() == [layers.ROADBLOCK, layers.ROADBLOCK, layers.LANE, layers.LANE,
                                            layers.LANE_CONNECTOR, layers.INTERSECTION]
    assert scene.polygon_on_route.tolist() == [False, False, True, True, True, False]
    ring = scene.polygon_xy[0, :4].numpy() - fx.ORIGIN  # roadblock 100: box x 0..50, y -2..2
    assert sorted(map(tuple, np.round(ring, 6))) == [(0.0, -2.0), (0.0, 2.0), (50.0, -2.0), (50.0, 2.0)]
    # centerline x = 0, 25, 50, 50, 60, 60, 110 at y = 0 (WGS84 storage: ~1e-9 m round-trip error)
    np.testing.assert_allclose(scene.centerline[:, 0].numpy() - O_X, [0, 25, 50, 50, 60, 60, 110], atol=1e-6)
    np.testing.assert_allclose(scene.centerline[:, 1].numpy(), O_Y, atol=1e-6)
    assert scene.light_polygon_index.tolist() == [4]  # connector 3000; 9999 is not on the map
    assert scene.light_red[0].tolist() == [True] * 35 + [False] * 16
    side = json.loads((pdm_closed.path / "navsim_scenes.json").read_text())[fx.frame_token(3)]
    assert side["speed_limit_mps"] == 13.4 and side["starting_lane_id"] == "1000"
    assert side["corrected_route_roadblock_ids"] == fx.ROUTE
    assert set(side["logged_route_lane_ids"]) == {"1000", "3000", "2000"}


def test_pdm_closed_reference_follows_the_centerline(pdm_closed):
    scene = pdm_closed[fx.frame_token(3)]
    assert scene.reference_poses.shape == (50, 3) and float(scene.reference_interval_s) == pytest.approx(0.1)
    # PDM-Closed starts from the ego pose projected onto the centerline (y = 0, heading 0, global) and
    # drives along it
    poses = scene.reference_poses.numpy()
    assert np.all(np.diff(poses[:, 0]) > 0) and poses[-1, 0] > 10.0
    world = to_global(scene.ego_pose[3].numpy(), poses)
    np.testing.assert_allclose(world[:, 1], O_Y, atol=0.02)
    np.testing.assert_allclose(world[:, 2], 0.0, atol=1e-3)
    assert len(pdm_closed) == 15


def test_human_reference_and_navmini(inputs):
    root, d = inputs
    assert main(_args(d, root / "human", "--split", "navmini", "--reference", "human")) == 0
    ds = SceneDataset(root / "human", cache=False)
    assert ds.tokens == [fx.frame_token(3), fx.frame_token(17)]
    scene = ds[0]
    np.testing.assert_array_equal(scene.reference_poses.numpy(), scene.expert_poses.numpy())


def test_token_list_and_gap_filter(inputs, tmp_path):
    _, d = inputs
    yaml = tmp_path / "navtrain.yaml"
    yaml.write_text("log_names:\n  - " + fx.LOG_NAME + "\ntokens:\n  - " + fx.frame_token(4)
                    + "\n  - '" + fx.frame_token(12) + "'  # spans the gap\nhas_route: true\n")
    assert read_tokens(yaml) == {fx.frame_token(4), fx.frame_token(12)}
    out = tmp_path / "out"
    assert main(_args(d, out, "--split", "navtrain", "--reference", "human", "--tokens", str(yaml),
                      "--max-frame-gap-s", "0.6")) == 0
    assert SceneDataset(out, cache=False).tokens == [fx.frame_token(4)]
    plain = tmp_path / "tokens.txt"
    plain.write_text(fx.frame_token(5) + "\n# comment\n\n")
    assert read_tokens(plain) == {fx.frame_token(5)}
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(ValueError, match="holds no token"):
        read_tokens(tmp_path / "empty.txt")


def test_bad_split_is_refused_by_argparse(inputs, capsys):
    root, d = inputs
    with pytest.raises(SystemExit):
        main(_args(d, root / "x", "--split", "navhard"))
    assert "invalid choice: 'navhard'" in capsys.readouterr().err


def test_pdm_closed_reference_is_the_planner_on_the_converted_scene(inputs, pdm_closed):
    from explorevla_rl.planning import with_pdm_closed_reference
    from explorevla_rl.scenes.scene import stack_scenes

    root, d = inputs
    assert main(_args(d, root / "human3", "--split", "navtrain", "--reference", "human",
                      "--max-scenes", "3")) == 0
    human = SceneDataset(root / "human3", cache=False)
    planned = with_pdm_closed_reference(stack_scenes([human[i] for i in range(3)]), speed_limit_mps=13.4)
    for i, token in enumerate(human.tokens):
        np.testing.assert_allclose(pdm_closed[token].reference_poses.numpy(),
                                   planned.reference_poses[i].numpy(), rtol=0, atol=1e-9)


@pytest.mark.slow  # ~20 s: two spawned worker processes import torch
def test_workers_give_the_same_dataset(inputs, tmp_path):
    _, d = inputs
    second = "2021.06.01.10.00.00_veh-40_00001_00500"
    frames = fx.build_frames(log_name=second, token_base=0xDEF000)
    fx.write_log(tmp_path / "logs", frames, name=second)
    fx.write_log(tmp_path / "logs", fx.build_frames())
    fx.write_sensors(tmp_path / "sensors", frames)
    fx.write_sensors(tmp_path / "sensors", fx.build_frames())
    two = {"logs": tmp_path / "logs", "sensors": tmp_path / "sensors", "maps": d["maps"]}
    common = ("--split", "navmini", "--reference", "human")
    assert main(_args(two, tmp_path / "one", *common)) == 0
    assert main(_args(two, tmp_path / "two", *common, "--workers", "2")) == 0
    one, par = SceneDataset(tmp_path / "one", cache=False), SceneDataset(tmp_path / "two", cache=False)
    assert one.tokens == par.tokens == [fx.frame_token(3), fx.frame_token(17),
                                        fx.frame_token(3, base=0xDEF000), fx.frame_token(17, base=0xDEF000)]
    for token in one.tokens:
        a, b = one[token], par[token]
        assert a.log_name == b.log_name
        for name in ("ego_pose", "agent_pose", "camera_image", "polygon_xy", "light_red", "reference_poses"):
            assert bool((getattr(a, name) == getattr(b, name)).all()), name
    sidecars = [(tmp_path / name / "navsim_scenes.json").read_text() for name in ("one", "two")]
    assert sidecars[0] == sidecars[1]


def test_errors_print_a_message_and_exit_nonzero(inputs, tmp_path, capsys):
    _, d = inputs
    assert main(_args(d, tmp_path / "x", "--split", "navtrain", "--max-scenes", "0")) == 2
    assert "error: --max-scenes must be >= 1, got 0" in capsys.readouterr().err
    assert main(_args(d, tmp_path / "x", "--split", "navtrain", "--workers", "0")) == 2
    assert "error: --workers must be >= 1" in capsys.readouterr().err
    empty = tmp_path / "sensors"
    empty.mkdir()
    bad = {**d, "sensors": empty}
    assert main(_args(bad, tmp_path / "x", "--split", "navtrain", "--reference", "human")) == 1
    err = capsys.readouterr().err
    assert "frame 2: key cams.CAM_F0.data_path names" in err and "which is not a file under --sensors" in err
    assert main(_args(d, tmp_path / "x", "--split", "navtrain", "--depth", str(tmp_path / "nodepth"))) == 1
    assert "depth folder" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing written on failure


def test_converted_scenes_score_the_logged_drive_as_safe(pdm_closed):
    from explorevla_rl.scoring.scorer import PDMScorer

    scenes = pdm_closed.batch(list(range(6)))  # windows before the dropped frame
    out = PDMScorer("v1")(scenes, scenes.expert_poses[:, None])
    # the logged drive stays on the road (map, ego poses and frames agree) and hits nothing
    assert out["dac"].flatten().tolist() == [1.0] * 6 and out["nc"].flatten().tolist() == [1.0] * 6
    assert bool((out["ep"] > 0.5).all()) and bool((out["score"] > 0.8).all())


def test_the_help_says_the_pickled_logs_must_come_from_a_trusted_source(capsys):
    with pytest.raises(SystemExit):
        main(["convert", "navsim", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "unpickling a file can run any code it holds: convert only logs from a trusted source" in text
    assert "they are unpickled, so they must come from a trusted source" in text


@pytest.mark.parametrize("doc", ["README.md", "docs/navsim.md"])
def test_the_docs_say_the_pickled_logs_must_come_from_a_trusted_source(doc):
    from pathlib import Path

    text = " ".join((Path(__file__).resolve().parents[2] / doc).read_text().split())
    assert "convert only logs from a trusted source" in text and "docs/security.md" in text
