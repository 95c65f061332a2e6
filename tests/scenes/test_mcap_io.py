import hashlib
import itertools
import math

import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from explorevla_rl.scenes import LogReader, Scene, SceneFormatError, mcap_io, read_log, write_log
from explorevla_rl.scenes.proto import scene_v1

from .io_factories import assert_scenes_equal, random_scene


@pytest.fixture
def scenes():
    return [random_scene(i, num_agents=i % 4, num_polygons=2 + i % 3) for i in range(6)]


def test_round_trip_every_field(tmp_path, scenes):
    path = tmp_path / "log_a.mcap"
    write_log(path, scenes, log_name="log_a")
    back = read_log(path)
    assert len(back) == len(scenes)
    for a, b in zip(scenes, back):
        assert_scenes_equal(a, b)
    assert back[0].ego_pose.dtype == torch.float64 and back[0].camera_depth_m.dtype == torch.float32
    assert back[2].command_text == "go ünïcode 2"


def test_random_access_matches_sequential_read(tmp_path, scenes):
    path = tmp_path / "log_a.mcap"
    write_log(path, scenes, log_name="log_a")
    with LogReader(path, cached_chunks=0) as reader:
        assert reader.tokens == [s.token for s in scenes]
        for scene in reversed(scenes):
            assert_scenes_equal(scene, reader.read(scene.token))
        with pytest.raises(KeyError, match="no scene 'nope'"):
            reader.read("nope")


def test_special_float_values_are_kept_bit_for_bit(tmp_path):
    scene = random_scene(0)
    scene.ego_pose[0] = torch.tensor([math.nan, -0.0, math.inf], dtype=torch.float64)
    scene.ego_pose[1, 0] = 651_234.123456789012  # UTM-sized global coordinate keeps float64 precision
    write_log(tmp_path / "x.mcap", [scene], log_name="log_a")
    back = read_log(tmp_path / "x.mcap")[0]
    assert torch.equal(back.ego_pose.view(torch.int64), scene.ego_pose.view(torch.int64))


def test_empty_sizes_round_trip(tmp_path):
    scene = Scene.blank(token="empty")  # no agents, polygons, lights, 0x0 images
    write_log(tmp_path / "e.mcap", [scene], log_name="e")
    assert_scenes_equal(scene, read_log(tmp_path / "e.mcap")[0])


def test_same_input_gives_identical_bytes(tmp_path, scenes):
    write_log(tmp_path / "a.mcap", scenes, log_name="log_a")
    write_log(tmp_path / "b.mcap", [s.clone() for s in scenes], log_name="log_a")
    digest = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.mcap", "b.mcap")]
    assert digest[0] == digest[1]


def test_log_times_follow_timestamps_and_stay_unique(tmp_path):
    scenes = [random_scene(i, timestamp_us=t) for i, t in enumerate((5, 5, 3, 10))]
    assert mcap_io.log_times_ns(scenes) == [5000, 5001, 5002, 10000]
    write_log(tmp_path / "t.mcap", scenes, log_name="log_a")
    assert [s.token for s in read_log(tmp_path / "t.mcap")] == [s.token for s in scenes]


def test_file_layout_chunks_crcs_and_foxglove_channels(tmp_path, scenes):
    path = tmp_path / "log_a.mcap"
    write_log(path, scenes, log_name="log_a")
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schemas == {
            "/explorevla/scene": "explorevla_rl.v1.SceneState",
            "/explorevla/sensors": "explorevla_rl.v1.SceneSensors",
            "/tf": "foxglove.FrameTransform",
            "/agents": "foxglove.SceneUpdate",
            "/camera/front": "foxglove.CompressedImage",
        }
        decoded = {}
        for _, channel, message, msg in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((message.log_time, msg))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["explorevla_rl/log"]["format_version"] == "1"
    assert meta["explorevla_rl/log"]["num_scenes"] == str(len(scenes))
    assert all(len(v) == len(scenes) for k, v in decoded.items() if k != "/tf")
    t, image = decoded["/camera/front"][1]
    assert image.format == "png" and image.data[:8] == b"\x89PNG\r\n\x1a\n"
    assert (
        t == scenes[1].timestamp_us.item() * 1000 == image.timestamp.seconds * 10**9 + image.timestamp.nanos
    )
    transforms = [msg for t, msg in decoded["/tf"] if t == decoded["/tf"][0][0]]
    assert {(m.parent_frame_id, m.child_frame_id) for m in transforms} <= {
        ("map", "ego"),
        ("ego", "camera_front"),
    }
    tf = [msg for t, msg in decoded["/tf"] if msg.child_frame_id == "ego"][3]
    yaw = scenes[3].ego_pose[-1, 2].item()
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "ego")
    assert tf.translation.x == pytest.approx(scenes[3].ego_pose[-1, 0].item())
    assert math.hypot(tf.rotation.z, tf.rotation.w) == pytest.approx(1.0)
    assert math.atan2(tf.rotation.z, tf.rotation.w) * 2 == pytest.approx(math.remainder(yaw, 2 * math.pi))
    _, update = decoded["/agents"][3]
    shown = (scenes[3].agent_valid & scenes[3].agent_present[:, 0]).sum().item()
    assert len(update.entities) == shown
    if shown:
        assert update.entities[0].cubes[0].size.x == pytest.approx(scenes[3].agent_size_m[0, 0].item())


def test_schema_table_covers_every_scene_field():
    blank = Scene.blank(num_agents=1, num_polygons=1)
    tables = scene_v1.STATE_TENSORS + scene_v1.SENSOR_TENSORS
    tensor_fields = {k: v.dtype for k, v in blank._tensordict.items() if isinstance(v, torch.Tensor)}
    assert {name: dtype for _, name, dtype in tables} == tensor_fields
    strings = {name for _, name, _ in scene_v1.STATE_STRINGS}
    assert strings | set(tensor_fields) == set(Scene.__annotations__)
    numbers = [n for n, _, _ in scene_v1.STATE_STRINGS + scene_v1.STATE_TENSORS]
    assert len(set(numbers)) == len(numbers)


def test_write_is_atomic_and_keeps_the_old_file_on_failure(tmp_path, scenes):
    path = tmp_path / "log_a.mcap"
    write_log(path, scenes[:2], log_name="log_a")
    before = path.read_bytes()
    bad = random_scene(9)
    bad.agent_pose = bad.agent_pose[:1]  # inconsistent: 1 pose track for 3 agents
    with pytest.raises(SceneFormatError, match=r"scene 'tok_9'.*'agent_pose' has 1 entries"):
        write_log(path, [scenes[0], bad], log_name="log_a")
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["log_a.mcap"]  # no .partial left behind


def test_write_refuses_wrong_dtype_other_log_and_duplicate_tokens(tmp_path):
    scene = random_scene(0)
    scene.ego_pose = scene.ego_pose.float()
    with pytest.raises(SceneFormatError, match=r"'ego_pose' has dtype torch.float32.*\.to\(torch.float64\)"):
        write_log(tmp_path / "x.mcap", [scene], log_name="log_a")
    with pytest.raises(SceneFormatError, match="belongs to log 'log_a', not 'other'"):
        write_log(tmp_path / "x.mcap", [random_scene(1)], log_name="other")
    with pytest.raises(SceneFormatError, match="tokens repeat"):
        write_log(tmp_path / "x.mcap", [random_scene(1), random_scene(1)], log_name="log_a")


def test_batched_scene_is_written_scene_by_scene(tmp_path):
    from explorevla_rl.scenes import stack_scenes

    batch = stack_scenes([random_scene(0, num_agents=2), random_scene(1, num_agents=2)])
    write_log(tmp_path / "b.mcap", batch, log_name="log_a")
    back = read_log(tmp_path / "b.mcap")
    assert [s.token for s in back] == ["tok_0", "tok_1"]
    assert torch.equal(back[1].agent_pose, batch.agent_pose[1])


def test_multi_chunk_log_streams_every_scene_once_in_order(tmp_path):
    scenes = [random_scene(i, image_hw=(64, 112)) for i in range(14)]  # incompressible: several chunks
    path = tmp_path / "big.mcap"
    write_log(path, scenes, log_name="log_a")
    with LogReader(path, cached_chunks=1) as reader:
        assert len(reader.chunk_indexes) >= 3
        spans = [(c.message_start_time, c.message_end_time) for c in reader.chunk_indexes]
        assert any(a[1] == b[0] for a, b in itertools.pairwise(spans))  # a scene split over two chunks
        back = list(reader)
        assert len(back) == len(scenes)
        for a, b in zip(scenes, back):
            assert_scenes_equal(a, b)
        assert [s.token for s in reader.scenes({"tok_9", "tok_3"})] == ["tok_3", "tok_9"]


def test_camera_frame_transform_follows_the_extrinsics(tmp_path):
    scene = Scene.blank(token="cam", image_hw=(4, 6))
    yaw = 0.3
    scene.camera_extrinsics = torch.tensor(
        [
            [math.cos(yaw), -math.sin(yaw), 0, 1.5],
            [math.sin(yaw), math.cos(yaw), 0, 0.2],
            [0, 0, 1, 1.6],
            [0, 0, 0, 1],
        ]
    )
    write_log(tmp_path / "c.mcap", [scene], log_name="c")
    with open(tmp_path / "c.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        camera = [
            m for _, c, _, m in reader.iter_decoded_messages(topics=["/tf"]) if m.child_frame_id != "ego"
        ]
    assert len(camera) == 1 and camera[0].parent_frame_id == "ego"
    assert camera[0].translation.x == pytest.approx(1.5) and camera[0].translation.z == pytest.approx(1.6)
    assert 2 * math.atan2(camera[0].rotation.z, camera[0].rotation.w) == pytest.approx(yaw, abs=1e-6)


def test_scene_index_metadata_nested_too_deeply_is_a_scene_format_error(tmp_path):
    """A crafted metadata string of 100 000 nested lists raised a raw RecursionError from json.loads."""
    path = tmp_path / "deep.mcap"
    with open(path, "wb") as stream:
        writer = mcap_io.open_writer(stream)
        mcap_io.register_layout(writer)
        writer.add_metadata(mcap_io.LOG_METADATA, {"format_version": "1", "log_name": "x", "num_scenes": "1"})
        writer.add_metadata(mcap_io.SCENES_METADATA, {"tokens": "[" * 100_000 + "]" * 100_000,
                                                      "log_time_ns": "[0]"})
        writer.finish()
    with pytest.raises(SceneFormatError, match=rf"{path}: metadata unreadable: maximum recursion depth"):
        LogReader(path)
