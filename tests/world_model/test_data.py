import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.world_model.data import SceneArrays, load_scene_arrays, tokenize_arrays
from explorevla_rl.world_model.tokenizer import ImageTokenizer

from .conftest import tiny_config


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    return generate_dataset(
        tmp_path_factory.mktemp("ds"), num_scenes=5, seed=3, test_fraction=0.4, image_hw=(16, 32)
    )


def test_load_scene_arrays_from_a_generated_dataset(dataset):
    train = load_scene_arrays(dataset, split="train")
    test = load_scene_arrays(dataset, split="test")
    assert len(train) + len(test) == 5 and len(test) >= 1
    assert train.image.shape[1:] == (2, 3, 16, 32) and train.image.dtype == torch.uint8
    assert train.future_image.shape[1:] == (3, 16, 32) and train.future_depth_m.shape[1:] == (16, 32)
    assert train.state.shape[1:] == (schema.STATE_DIM,) and train.expert.shape[1:] == (8, 3)
    assert set(train.scene_type) <= {"straight", "curve", "intersection", "merge"}
    # the state vector is the ego status of the current frame with the command one-hot
    assert torch.equal(train.state[:, 4:].argmax(-1), train.command)
    codes = tokenize_arrays(ImageTokenizer(tiny_config().tokenizer).eval(), train)
    assert codes.frame_codes.shape == (len(train), 2, 8) and codes.future_depth.shape == (len(train), 8)


def test_missing_split_error(dataset):
    with pytest.raises(ValueError, match="split 'val'"):
        load_scene_arrays(dataset, split="val")


def test_from_scenes_needs_a_batch():
    from explorevla_rl.scenes.scene import Scene

    with pytest.raises(ValueError, match="takes a batch of scenes"):
        SceneArrays.from_scenes(Scene.blank(image_hw=(16, 32)))


def test_latest_frames_keeps_the_newest_and_refuses_more_than_held(tmp_path):
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    path = generate_dataset(tmp_path / "ds", num_scenes=3, seed=3, test_fraction=0.0, image_hw=(16, 32),
                            past_frames=3)
    arrays = load_scene_arrays(path, split="train")
    assert arrays.image.shape[1:] == (4, 3, 16, 32) and arrays.depth_m.shape[1:] == (4, 16, 32)
    two = arrays.latest_frames(2)
    assert torch.equal(two.image, arrays.image[:, 2:]) and torch.equal(two.depth_m, arrays.depth_m[:, 2:])
    assert torch.equal(two.future_image, arrays.future_image) and arrays.latest_frames(4) is arrays
    with pytest.raises(ValueError, match=r"hold 4 camera frames each .*5 were asked for"):
        arrays.latest_frames(5)
