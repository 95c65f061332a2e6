import dataclasses
import os
import random

import numpy as np
import pytest
import torch

from explorevla_rl.training import checkpoint as ckpt


def _model():
    torch.manual_seed(1)
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    m[0].weight.requires_grad_(False)  # frozen base: not stored
    return m


def _step(model, opt):
    loss = model(torch.randn(5, 3)).pow(2).sum()
    opt.zero_grad()
    loss.backward()
    opt.step()


def test_round_trip_restores_parameters_optimizer_and_rngs(tmp_path):
    model = _model()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=0.1)
    _step(model, opt)
    path = ckpt.save_training_state(tmp_path / "c" / "last.pt", model=model, optimizer=opt,
                                    position={"step": 7, "frames": 56}, config={"seed": 0})
    assert path.is_file() and not (tmp_path / "c" / "last.pt.tmp").exists()
    expected_next = (torch.rand(3), np.random.rand(2), random.random())
    _step(model, opt)  # continue past the checkpoint

    other = _model()
    other_opt = torch.optim.AdamW([p for p in other.parameters() if p.requires_grad], lr=0.1)
    payload = ckpt.load_training_state(path, model=other, optimizer=other_opt)
    assert payload["position"] == {"step": 7, "frames": 56} and payload["config"] == {"seed": 0}
    assert set(payload["trainable"]) == {"0.bias", "1.weight", "1.bias"}
    # the RNGs continue exactly where they were when the checkpoint was written
    assert torch.equal(torch.rand(3), expected_next[0])
    assert np.array_equal(np.random.rand(2), expected_next[1])
    assert random.random() == expected_next[2]
    # one more identical step from the restored state gives identical parameters
    ckpt.load_training_state(path, model=other, optimizer=other_opt)
    torch.manual_seed(5)
    _step(other, other_opt)
    ref = _model()
    ref_opt = torch.optim.AdamW([p for p in ref.parameters() if p.requires_grad], lr=0.1)
    ckpt.load_training_state(path, model=ref, optimizer=ref_opt)
    torch.manual_seed(5)
    _step(ref, ref_opt)
    for a, b in zip(other.parameters(), ref.parameters()):
        assert torch.equal(a, b)


def test_normalizer_state_is_saved_and_restored(tmp_path):
    class Norm:
        def __init__(self, lo):
            self.lo = lo

        def state_dict(self):
            return {"lo": torch.tensor(self.lo)}

        def load_state_dict(self, state):
            self.lo = float(state["lo"])

    model = _model()
    path = ckpt.save_training_state(tmp_path / "n.pt", model=model, normalizer=Norm(0.25))
    restored = Norm(0.0)
    ckpt.load_training_state(path, model=model, normalizer=restored)
    assert restored.lo == 0.25


def test_mismatched_model_is_reported_with_names(tmp_path):
    path = ckpt.save_training_state(tmp_path / "a.pt", model=_model())
    with pytest.raises(ValueError, match=r"missing \['bias', 'weight'\].*unknown \['0.bias'"):
        ckpt.load_training_state(path, model=torch.nn.Linear(3, 4))
    wide = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 3))
    wide[0].weight.requires_grad_(False)
    with pytest.raises(ValueError, match=r"'1.weight' has shape \(2, 4\)"):
        ckpt.load_training_state(path, model=wide)


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        ckpt.read_training_state(tmp_path / "missing.pt")
    torn = tmp_path / "torn.pt"
    torn.write_bytes(b"PK\x03\x04 not a checkpoint")
    with pytest.raises(ValueError, match="not a readable training checkpoint"):
        ckpt.read_training_state(torn)
    other = tmp_path / "other.pt"
    torch.save({"format": "something-else"}, other)
    with pytest.raises(ValueError, match="not an explorevla-rl GRPO checkpoint"):
        ckpt.read_training_state(other)


def test_an_interrupted_write_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    model = _model()
    path = ckpt.save_training_state(tmp_path / "last.pt", model=model, position={"step": 1})

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ckpt.save_training_state(path, model=model, position={"step": 2})
    monkeypatch.undo()
    assert ckpt.read_training_state(path)["position"] == {"step": 1}


def test_a_model_of_another_size_is_refused_naming_the_fields(tmp_path):
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel

    def unified(dim, layers):
        tokenizer = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16, base_channels=8,
                                    max_channels=16)
        return UnifiedModel(ModelConfig(tokenizer=tokenizer, dim=dim, num_layers=layers, num_heads=2))

    path = ckpt.save_training_state(tmp_path / "a.pt", model=unified(16, 1))
    assert ckpt.read_training_state(path)["model_config"]["dim"] == 16
    with pytest.raises(ValueError, match=r"written for another model: dim 16 vs 32, num_layers 1 vs 2 "
                                         r"\(checkpoint vs this model\)"):
        ckpt.load_training_state(path, model=unified(32, 2))
    same = unified(16, 1)
    same.config = dataclasses.replace(same.config, log_std_min=-2.0)  # a sampling bound is not the size
    ckpt.check_model_config(ckpt.read_training_state(path), same)
    # a checkpoint older than a setting reads it as the default; a checkpoint that set it differently not
    older = ckpt.read_training_state(path)
    del older["model_config"]["privileged_agents"]
    ckpt.check_model_config(older, same)
    privileged = unified(16, 1)
    privileged.config = dataclasses.replace(privileged.config, privileged_agents=True)
    with pytest.raises(ValueError, match=r"privileged_agents False vs True"):
        ckpt.check_model_config(older, privileged)


class _Marker:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):  # unpickling this would write a file
        return (open, (str(self.path), "w"))


def test_a_pickle_of_objects_is_refused_by_name_and_never_unpickled(tmp_path):
    path, marker = tmp_path / "last.pt", tmp_path / "marker"
    torch.save({"format": ckpt.FORMAT, "payload": _Marker(marker)}, path)
    with pytest.raises(ValueError, match=rf"{path}: not a GRPO checkpoint: it holds Python objects "
                                         r"\(io\.open\) other than tensors and plain values, which are "
                                         "never unpickled"):
        ckpt.read_training_state(path)
    assert not marker.exists()


def test_a_full_disk_raises_enospc_naming_the_file_and_keeps_the_previous_checkpoint(small_tmpfs):
    """torch.save on a full disk raised 'enforce fail at inline_container.cc' and left last.pt.tmp."""
    path = small_tmpfs / "checkpoints" / "last.pt"
    small = torch.nn.Linear(2, 2)
    ckpt.save_training_state(path, model=small, position={"step": 1}, include_rng=False)
    big = torch.nn.Linear(1024, 1024)  # 4 MB of float32 weights on a 2 MiB disk
    full = rf"no space left to write the checkpoint {path}: it needs [\d,]+ bytes, [\d,]+ are free"
    with pytest.raises(OSError, match=full) as err:
        ckpt.save_training_state(path, model=big, position={"step": 2}, include_rng=False)
    assert err.value.errno == 28
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.pt"]
    assert ckpt.read_training_state(path)["position"] == {"step": 1}


@pytest.mark.parametrize("data", [b"G\x00", b"J\x01", b"\x80\x02X\x05\x00"])  # found by fuzz_readers.py
def test_bytes_that_trip_the_unpickler_are_named(tmp_path, data):
    """Cut pickles raised struct.error ('unpack requires a buffer of 8 bytes') out of torch.load."""
    path = tmp_path / "last.pt"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=rf"{path}: not a readable training checkpoint"):
        ckpt.read_training_state(path)


def test_a_changed_byte_of_a_stored_tensor_is_refused(tmp_path):
    """torch's archive reader checks no CRC: a flipped bit inside a parameter loaded as another value."""
    model = torch.nn.Linear(4, 4)
    with torch.no_grad():
        model.weight.fill_(1.2345)
    path = ckpt.save_training_state(tmp_path / "last.pt", model=model, position={"step": 1},
                                    include_rng=False)
    data = bytearray(path.read_bytes())
    at = bytes(data).index(np.float32(1.2345).tobytes() * 4)  # the weight's bytes in the archive
    data[at + 5] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{path}: the checkpoint's content differs from what was written"):
        ckpt.read_training_state(path)
