import csv
import json
import pathlib

import pytest
import torch
from safetensors.torch import load_file

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.world_model.checkpoint import load_checkpoint, load_normalizers, read_extra
from explorevla_rl.world_model.config import Stage1Config
from explorevla_rl.world_model.data import SceneArrays, tokenize_arrays
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.stage1 import stage1_loss, train_stage1

from .conftest import tiny_config


def tiny_arrays(n: int = 8, seed: int = 0) -> SceneArrays:
    g = torch.Generator().manual_seed(seed)
    scenes = []
    for i in range(n):
        s = Scene.blank(image_hw=(16, 32), token=f"s{i}")
        s.camera_image = torch.randint(0, 256, (2, 3, 16, 32), generator=g, dtype=torch.uint8)
        s.camera_depth_m = torch.rand(2, 16, 32, generator=g) * 30 + 1
        s.future_image = torch.randint(0, 256, (1, 3, 16, 32), generator=g, dtype=torch.uint8)
        s.future_depth_m = torch.rand(1, 16, 32, generator=g) * 30 + 1
        speed = 2.0 + 8.0 * float(torch.rand((), generator=g))
        s.expert_poses = torch.stack(
            [torch.arange(1, 9.0) * speed * 0.5, torch.zeros(8), torch.zeros(8)], -1
        ).double()
        s.ego_velocity_mps = torch.tensor([[speed, 0.0]] * 4, dtype=torch.float64)
        s.command = torch.tensor(i % 4)
        s.scene_type = "straight" if i % 2 == 0 else "curve"
        scenes.append(s)
    return SceneArrays.from_scenes(stack_scenes(scenes))


def _config(tmp_path, **kw):
    values = dict(
        scenes=tmp_path / "unused",
        out=tmp_path / "ckpt",
        model=tiny_config(),
        tokenizer_steps=2,
        pretrain_steps=3,
        sft_steps=3,
        batch_size=4,
        checkpoint_every=2,
        log_every=1,
        calibration_scenes=4,
        progress=False,
    )
    values.update(kw)
    return Stage1Config(**values)


def test_loss_decreases_on_a_fixed_batch():
    torch.manual_seed(0)
    model = UnifiedModel(tiny_config()).train()
    batch = tokenize_arrays(model.tokenizer, tiny_arrays())
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(8):
        out = stage1_loss(model, batch, train_trajectory=True, generator=torch.Generator().manual_seed(1))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(float(out["loss"].detach()))
    assert losses[-1] < losses[0] - 0.5
    assert {"rgb_loss", "depth_loss", "traj_nll", "traj_l1", "plan_ade_m"} <= set(out)


def test_pretraining_trains_no_trajectory_loss():
    model = UnifiedModel(tiny_config())
    batch = tokenize_arrays(model.tokenizer, tiny_arrays(4))
    out = stage1_loss(model, batch, train_trajectory=False, generator=torch.Generator().manual_seed(0))
    out["loss"].backward()
    assert "traj_nll" not in out
    assert model.traj_head[0].weight.grad is None  # the plan head is untouched in pre-training


@pytest.mark.filterwarnings("ignore:calibration gave high bound")  # a 6-step model is not calibratable
def test_train_stage1_runs_logs_and_resumes(tmp_path):
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    out = train_stage1(_config(tmp_path), train_arrays=train, test_arrays=test)
    _, normalizer = load_checkpoint(out)
    assert normalizer is not None and normalizer.calibrated and normalizer.signal == "entropy"
    assert load_normalizers(out)["entropy_gain"].calibrated
    extra = read_extra(out)
    assert extra["complete"] and extra["step"] == 6 and "test_future_ce" in extra
    assert (out / "tokenizer" / "config.json").is_file()
    assert json.loads((out / "trainer_state.json").read_text())["step"] == 6
    assert not (out / "trainer_state.pt").exists()  # no pickle is written
    # resume with two more SFT steps: it continues at step 6 instead of starting over
    train_stage1(_config(tmp_path, sft_steps=5, resume=True), train_arrays=train, test_arrays=test)
    assert read_extra(out)["step"] == 8
    with open(out / "logs" / "stage1" / "scalars" / "loss.csv") as fh:
        steps = [int(row[0]) for row in csv.reader(fh)]
    assert steps == list(range(8))


class _Payload:
    """Unpickling this writes a marker file: what a crafted trainer state could do."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.write_text, (self.marker, "payload ran"))


class _Killed(BaseException):
    """A kill at a chosen instant (a BaseException: nothing on the way catches it)."""


def _weights(out):
    return load_file(str(out / "model.safetensors"))


@pytest.mark.filterwarnings("ignore:calibration gave high bound")
def test_resume_never_unpickles_a_trainer_state(tmp_path):
    """A crafted ``trainer_state.pt`` in a stage-1 directory is refused by name, never unpickled."""
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    out = train_stage1(_config(tmp_path, sft_steps=1), train_arrays=train, test_arrays=test)
    for name in ("trainer_state.json", "trainer_state.safetensors"):
        (out / name).unlink(missing_ok=True)
    marker = tmp_path / "marker"
    torch.save({"step": 2, "optimizer": _Payload(marker), "scheduler": {}}, out / "trainer_state.pt")
    with pytest.raises(ValueError, match=r"trainer_state\.pt is a pickle .* not loaded"):
        train_stage1(_config(tmp_path, sft_steps=3, resume=True), train_arrays=train, test_arrays=test)
    assert not marker.exists()


@pytest.mark.filterwarnings("ignore:calibration gave high bound")
def test_a_kill_between_model_and_trainer_state_is_refused_on_resume(tmp_path, monkeypatch):
    """Killed after the step-4 model was written but before its trainer state: the directory holds a step-4
    model and a step-2 optimizer; resuming would mix them, so it is refused naming both steps."""
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    calls = {"n": 0}
    original = torch.optim.AdamW.state_dict

    def state_dict_then_killed(self):  # the trainer state is read right after the model is saved
        calls["n"] += 1
        if calls["n"] == 2:  # the checkpoint of step 4
            raise _Killed
        return original(self)

    monkeypatch.setattr(torch.optim.AdamW, "state_dict", state_dict_then_killed)
    with pytest.raises(_Killed):
        train_stage1(_config(tmp_path), train_arrays=train, test_arrays=test)
    monkeypatch.setattr(torch.optim.AdamW, "state_dict", original)
    assert read_extra(tmp_path / "ckpt")["step"] == 4
    with pytest.raises(ValueError, match=r"not one unit: trainer_state\.json was written at step 2, "
                                         r"config\.json says step 4.*model\.safetensors, config\.json"):
        train_stage1(_config(tmp_path, resume=True), train_arrays=train, test_arrays=test)


@pytest.mark.filterwarnings("ignore:calibration gave high bound")
def test_resume_after_a_clean_kill_ends_with_the_uninterrupted_weights(tmp_path, monkeypatch):
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    whole = train_stage1(_config(tmp_path / "whole"), train_arrays=train, test_arrays=test)
    original = torch.optim.AdamW.step
    steps = {"n": 0}

    def step_then_killed(self, *args, **kwargs):  # killed in step 5, after the step-4 checkpoint
        steps["n"] += 1
        if steps["n"] == 5:
            raise _Killed
        return original(self, *args, **kwargs)

    monkeypatch.setattr(torch.optim.AdamW, "step", step_then_killed)
    with pytest.raises(_Killed):
        train_stage1(_config(tmp_path / "cut"), train_arrays=train, test_arrays=test)
    monkeypatch.setattr(torch.optim.AdamW, "step", original)
    cut = train_stage1(_config(tmp_path / "cut", resume=True), train_arrays=train, test_arrays=test)
    a, b = _weights(whole), _weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.filterwarnings("ignore:calibration gave high bound")
def test_an_edited_model_file_is_refused_on_resume(tmp_path):
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    out = train_stage1(_config(tmp_path), train_arrays=train, test_arrays=test)
    data = bytearray((out / "model.safetensors").read_bytes())
    data[-1] ^= 0x01  # same size, one bit of one weight
    (out / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"changed since the manifest: model\.safetensors \("):
        train_stage1(_config(tmp_path, sft_steps=4, resume=True), train_arrays=train, test_arrays=test)
