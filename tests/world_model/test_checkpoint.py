import json

import pytest
import torch

from explorevla_rl.world_model.checkpoint import (
    load_checkpoint,
    load_normalizers,
    load_tokenizer,
    save_checkpoint,
    save_tokenizer,
)
from explorevla_rl.world_model.entropy import token_entropy
from explorevla_rl.world_model.normalizer import EntropyNormalizer

from .conftest import tiny_inputs


def test_round_trip_gives_identical_outputs(tiny_model, tmp_path):
    norm = EntropyNormalizer()
    norm.calibrate(torch.tensor([1.0, 1.2]), torch.tensor([2.0, 2.5]))
    gain = EntropyNormalizer(signal="entropy_gain")
    gain.calibrate(torch.tensor([0.0]), torch.tensor([0.5]))
    save_checkpoint(
        tmp_path / "ckpt", tiny_model, norm, extra={"step": 3}, extra_normalizers={"entropy_gain": gain}
    )
    model, loaded_norm = load_checkpoint(tmp_path / "ckpt")
    image, state, command, traj = tiny_inputs()
    assert torch.equal(tiny_model.plan(image, state, command)[0], model.plan(image, state, command)[0])
    h0 = token_entropy(tiny_model, image, state, command, traj)
    h1 = token_entropy(model, image, state, command, traj)
    assert torch.equal(h0, h1)
    assert loaded_norm.state_dict() == norm.state_dict()
    both = load_normalizers(tmp_path / "ckpt")
    assert set(both) == {"entropy", "entropy_gain"} and both["entropy_gain"].high == 0.5
    assert not list(tmp_path.glob("ckpt/*.tmp"))  # atomic writes leave no temporaries


def test_tokenizer_round_trip(tiny_model, tmp_path):
    save_tokenizer(tmp_path / "tok", tiny_model.tokenizer)
    tok = load_tokenizer(tmp_path / "tok")
    image = tiny_inputs()[0][:, 0]
    assert torch.equal(tok.encode_rgb(image), tiny_model.tokenizer.encode_rgb(image))


def test_clear_errors(tiny_model, tmp_path):
    with pytest.raises(FileNotFoundError, match="not a unified_model checkpoint"):
        load_checkpoint(tmp_path)
    save_tokenizer(tmp_path / "tok", tiny_model.tokenizer)
    with pytest.raises(ValueError, match="holds a 'tokenizer' checkpoint"):
        load_checkpoint(tmp_path / "tok")
    (tmp_path / "tok" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="invalid JSON at line 1"):
        load_tokenizer(tmp_path / "tok")
    save_checkpoint(tmp_path / "c", tiny_model)
    meta = json.loads((tmp_path / "c" / "config.json").read_text())
    meta["format_version"] = 99
    (tmp_path / "c" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format_version 99"):
        load_checkpoint(tmp_path / "c")


def test_weights_of_another_model_size_name_the_tensors(tiny_model, tmp_path):
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    meta = json.loads((path / "config.json").read_text())
    meta["model"]["dim"] = 16  # config.json now describes a narrower model than the weights
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"holds weights of another model size than .*config.json "
                                         r"describes \(config: dim 16, num_layers 2, num_heads 4\): "
                                         r".* \(32,\) vs \(16,\)"):
        load_checkpoint(path)


@pytest.mark.parametrize("keep", [0.5, 5])  # half the file; 5 bytes (the header length cut)
def test_a_truncated_weights_file_is_refused_by_name(tiny_model, tmp_path, keep):
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: int(len(data) * keep) if keep < 1 else keep])
    with pytest.raises(ValueError, match=rf"{weights}: not a readable safetensors file \(.*\): it was cut "
                                         "short or damaged"):
        load_checkpoint(path)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("dim", 65536, r"holds weights of another model size than .*\(config: dim 65536"),  # a 17 GB model
        ("num_layers", 10**9, r"not a valid ModelConfig \(ModelConfig.num_layers must be an integer in "
                              r"\[1, 1024\], got 1000000000"),
        ("num_layers", 1000, r"asks for 1000 transformer layers, but .* holds only \d+ tensors"),
        ("num_frames", 10**9, r"ModelConfig.num_frames must be an integer in \[1, 256\]"),  # looped over
        ("tokenizer", 1.5, r"ModelConfig.tokenizer must be a TokenizerConfig or its dict, got 1.5"),
        ("mlp_ratio", float("nan"), r"not a valid ModelConfig \(ModelConfig.mlp_ratio must be > 0"),
        ("no_such_field", 1, r"not a valid ModelConfig \(.*unexpected keyword argument 'no_such_field'"),
    ],
)
def test_a_crafted_config_is_refused_before_its_model_is_allocated(tiny_model, tmp_path, field, value, match):
    """The config is checked against the weights' header (model built on the meta device) first: a
    crafted dim of 65536 allocated 17 GB before the weights were compared."""
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    meta = json.loads((path / "config.json").read_text())
    meta["model"][field] = value
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=match):
        load_checkpoint(path)


def test_a_crafted_tokenizer_config_is_refused_naming_the_tensors(tiny_model, tmp_path):
    path = save_tokenizer(tmp_path / "tok", tiny_model.tokenizer)
    meta = json.loads((path / "config.json").read_text())
    meta["tokenizer"]["max_channels"] *= 64
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"holds weights of another model size .* \(file vs config\)"):
        load_tokenizer(path)


@pytest.mark.parametrize(  # found by benchmarks/fuzz_readers.py
    ("key", "value", "match"),
    [
        ("normalizer", 0, r"'normalizer' must be a normalizer state object, got int"),
        ("normalizer", {"mode": "x"}, r"'normalizer' is not a normalizer state"),
        ("normalizers", {"entropy_gain": []}, r"'normalizers.entropy_gain' must be a normalizer state"),
    ],
)
def test_a_damaged_normalizer_entry_is_named(tiny_model, tmp_path, key, value, match):
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    meta = json.loads((path / "config.json").read_text())
    meta[key] = value
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=rf"{path / 'config.json'}: {match}"):
        load_checkpoint(path) if key == "normalizer" else load_normalizers(path)


def test_a_size_that_overflows_even_on_the_meta_device_is_named(tiny_model, tmp_path):
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    meta = json.loads((path / "config.json").read_text())
    meta["model"].update(mlp_ratio=1e30)  # an MLP of 1e30 x dim: torch's size computation overflows
    (path / "config.json").write_text(json.dumps(meta))
    one_line = r"config.json: not a valid model config \(TypeError: .*Overflow[^\n]*\)$"
    with pytest.raises(ValueError, match=one_line):
        load_checkpoint(path)


def test_a_changed_weight_byte_is_refused_by_the_recorded_hash(tiny_model, tmp_path):
    """A flipped bit inside a tensor loaded as other weights without a word."""
    path = save_checkpoint(tmp_path / "ckpt", tiny_model)
    weights = path / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0x10
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"model.safetensors is not the file .*config.json was written with"):
        load_checkpoint(path)


def test_a_warp_model_round_trips_with_its_camera(tmp_path):
    from explorevla_rl.world_model.model import UnifiedModel
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

    from .conftest import tiny_config

    model = UnifiedModel(tiny_config(future_warp_camera=list(SYNTHETIC_CAMERA))).eval()
    assert model.config.future_warp_camera == SYNTHETIC_CAMERA  # a list (as in JSON) becomes the tuple
    save_checkpoint(tmp_path / "ckpt", model, EntropyNormalizer())
    loaded, _ = load_checkpoint(tmp_path / "ckpt")
    image, state, command, traj = tiny_inputs()
    assert loaded.config.future_warp_camera == SYNTHETIC_CAMERA
    assert torch.equal(token_entropy(model, image, state, command, traj),
                       token_entropy(loaded, image, state, command, traj))
