import pytest
import torch

from envs.factories import tiny_scenes
from explorevla_rl.envs.source import SceneBatchSource, SceneSource, as_scene_source
from explorevla_rl.scenes.scene import Scene


def test_batch_source_serves_by_index():
    source = as_scene_source(tiny_scenes(4))
    assert isinstance(source, SceneBatchSource) and isinstance(source, SceneSource) and len(source) == 4
    batch = source.batch(torch.tensor([3, 0, 3]))
    assert list(batch.token) == ["scene_3", "scene_0", "scene_3"]
    assert batch.ego_velocity_mps[:, -1, 0].tolist() == [3.0, 0.0, 3.0]


def test_single_scene_becomes_a_batch_of_one():
    assert len(as_scene_source(Scene.blank(token="only"))) == 1


def test_two_batch_dims_are_refused():
    scenes = tiny_scenes(4).reshape(2, 2)
    with pytest.raises(ValueError, match=r"one batch dim \[B\], got batch_size \(2, 2\)"):
        as_scene_source(scenes)


def test_any_object_with_len_and_batch_is_a_source():
    class Two:
        def __len__(self):
            return 2

        def batch(self, indices):
            return tiny_scenes(2)[torch.as_tensor(indices)]

    src = Two()
    assert as_scene_source(src) is src


def test_bad_inputs(tmp_path):
    with pytest.raises(TypeError, match="must be a SceneDataset, a Scene batch or a dataset path, got int"):
        as_scene_source(3)
    file = tmp_path / "index.json"
    file.write_text("{}")
    with pytest.raises(NotADirectoryError, match="is a file; pass the dataset directory"):
        as_scene_source(file)

    class Empty:
        def __len__(self):
            return 0

        def batch(self, indices):
            raise IndexError(indices)

    with pytest.raises(ValueError, match="no scenes in Empty"):
        as_scene_source(Empty())
