import csv
import dataclasses
import json
import pathlib

import pytest
import torch
from safetensors.torch import load_file

from explorevla_rl.training import stage1 as stage1_module
from explorevla_rl.training.stage1 import counterfactual_token_weights, stage1_loss, train_stage1
from explorevla_rl.world_model.checkpoint import load_checkpoint, load_normalizers, read_extra
from explorevla_rl.world_model.config import Stage1Config
from explorevla_rl.world_model.data import tokenize_arrays
from explorevla_rl.world_model.model import UnifiedModel
from tests.world_model.conftest import tiny_arrays, tiny_config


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


def test_generation_weights_drop_their_objective():
    torch.manual_seed(0)
    model = UnifiedModel(tiny_config())
    batch = tokenize_arrays(model.tokenizer, tiny_arrays(4))
    gen = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    both = stage1_loss(model, batch, train_trajectory=True, generator=gen())
    rgb_only = stage1_loss(model, batch, train_trajectory=True, generator=gen(), depth_loss_weight=0.0)
    torch.testing.assert_close(rgb_only["image_loss"], 0.5 * both["rgb_loss"])
    torch.testing.assert_close(rgb_only["loss"] - both["loss"], -0.5 * both["depth_loss"])
    none = stage1_loss(model, batch, train_trajectory=True, generator=gen(), rgb_loss_weight=0.0,
                       depth_loss_weight=0.0)
    assert "rgb_loss" not in none  # the future frames are not run at all
    traj = both["loss"] - both["image_loss"]
    torch.testing.assert_close(none["loss"], traj)
    none["loss"].backward()
    assert model.rgb_head.weight.grad is None and model.traj_head[0].weight.grad is not None
    with pytest.raises(ValueError, match="needs train_trajectory=True"):
        stage1_loss(model, batch, train_trajectory=False, generator=gen(), image_loss_weight=0.0)


def test_planning_only_config_needs_no_pretraining(tmp_path):
    with pytest.raises(ValueError, match="nothing to pre-train"):
        _config(tmp_path, rgb_loss_weight=0.0, depth_loss_weight=0.0)
    cfg = _config(tmp_path, rgb_loss_weight=0.0, depth_loss_weight=0.0, pretrain_steps=0)
    assert not cfg.trains_generation and _config(tmp_path, depth_loss_weight=0.0).trains_generation
    with pytest.raises(ValueError, match="must be >= 0"):
        _config(tmp_path, counterfactual_max_shift_m=-1.0)


@pytest.mark.filterwarnings("ignore:calibration gave high bound")  # a 2-step model is not calibratable
def test_stage1_starts_from_a_given_tokenizer_checkpoint(tmp_path):
    from explorevla_rl.world_model.checkpoint import save_tokenizer
    from explorevla_rl.world_model.tokenizer import ImageTokenizer

    torch.manual_seed(5)
    given = ImageTokenizer(tiny_config().tokenizer)
    save_tokenizer(tmp_path / "tok", given)
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    config = _config(tmp_path, pretrain_steps=1, sft_steps=1, tokenizer_checkpoint=tmp_path / "tok")
    out = train_stage1(config, train_arrays=train, test_arrays=test)
    model, _ = load_checkpoint(out)
    assert read_extra(out)["tokenizer_source"] == "given" and not (out / "tokenizer").exists()
    for name, value in given.state_dict().items():  # the tokenizer is used as it is, not trained further
        torch.testing.assert_close(model.tokenizer.state_dict()[name], value)
    trained = train_stage1(_config(tmp_path, out=tmp_path / "trained", pretrain_steps=1, sft_steps=1),
                           train_arrays=train, test_arrays=test)
    assert read_extra(trained)["tokenizer_source"] == "trained" and (trained / "tokenizer").is_dir()


def test_a_tokenizer_checkpoint_of_another_config_is_refused_naming_the_fields(tmp_path):
    from explorevla_rl.world_model.checkpoint import save_tokenizer
    from explorevla_rl.world_model.tokenizer import ImageTokenizer

    other = dataclasses.replace(tiny_config().tokenizer, codebook_size=32)
    save_tokenizer(tmp_path / "tok", ImageTokenizer(other))
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    with pytest.raises(ValueError, match=r"tok: the tokenizer's config differs from ModelConfig.tokenizer in "
                                         r"codebook_size \(tokenizer 32, model 16\); build the model"):
        train_stage1(_config(tmp_path, sft_steps=1, tokenizer_checkpoint=tmp_path / "tok"),
                     train_arrays=train, test_arrays=test)
    assert not (tmp_path / "ckpt").exists()  # refused before anything is written


def test_image_rows_limit_the_image_loss_to_the_first_rows():
    torch.manual_seed(0)
    model = UnifiedModel(tiny_config())
    batch = tokenize_arrays(model.tokenizer, tiny_arrays(6))
    other = tokenize_arrays(model.tokenizer, tiny_arrays(6))
    other.future_rgb[2:] = (other.future_rgb[2:] + 1) % 16  # other future targets for rows 2-5 only
    other.future_depth[2:] = (other.future_depth[2:] + 3) % 16

    def loss(data, rows):
        return stage1_loss(model, data, train_trajectory=True, generator=torch.Generator().manual_seed(4),
                           image_rows=rows)

    torch.testing.assert_close(loss(batch, 2)["rgb_loss"], loss(other, 2)["rgb_loss"])  # rows 2-5 unused
    torch.testing.assert_close(loss(batch, 2)["depth_loss"], loss(other, 2)["depth_loss"])
    assert not torch.allclose(loss(batch, None)["rgb_loss"], loss(other, None)["rgb_loss"])
    torch.testing.assert_close(loss(batch, 6)["loss"], loss(batch, None)["loss"])
    torch.testing.assert_close(loss(batch, 2)["traj_nll"], loss(batch, None)["traj_nll"])  # every row
    with pytest.raises(ValueError, match="sft_image_rows must be in"):
        Stage1Config(scenes="a", out="b", sft_image_rows=17)


def test_counterfactual_token_weights_pay_for_the_changed_tokens():
    model = UnifiedModel(tiny_config())
    logged = tokenize_arrays(model.tokenizer, tiny_arrays(6))
    mixed = dataclasses.replace(logged, future_rgb=logged.future_rgb.clone(),
                                future_depth=logged.future_depth.clone())
    mixed.future_rgb[1, :3] = (mixed.future_rgb[1, :3] + 1) % 16  # row 1 took a counterfactual future
    mixed.future_depth[1, 5] = (mixed.future_depth[1, 5] + 1) % 16
    rgb, depth = counterfactual_token_weights(mixed, logged, 4.0)
    expected = torch.ones_like(rgb)
    expected[1, :3] = 5.0
    torch.testing.assert_close(rgb, expected)
    assert float(depth.sum()) == depth.numel() + 4.0 and float(depth[1, 5]) == 5.0

    def loss(**kw):
        return stage1_loss(model, logged, train_trajectory=False, generator=torch.Generator().manual_seed(3),
                           **kw)

    ones = (torch.ones_like(rgb), torch.ones_like(depth))
    torch.testing.assert_close(loss(token_weights=ones)["rgb_loss"], loss()["rgb_loss"])
    first_two = torch.zeros_like(rgb)
    first_two[:2] = 1.0  # weight 0 on rows 2-5: the loss of the first two rows, as image_rows=2 gives
    torch.testing.assert_close(loss(token_weights=(first_two, first_two))["rgb_loss"],
                               loss(image_rows=2)["rgb_loss"])


@pytest.mark.filterwarnings("ignore:calibration gave high bound")  # a 6-step model is not calibratable
def test_stage1_weights_the_tokens_a_counterfactual_changes(tmp_path, monkeypatch):
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)

    def fake_render(scenes, trajectories):  # [N, k, P, 3] -> other frames for every counterfactual
        g = torch.Generator().manual_seed(5)
        n, k = trajectories.shape[:2]
        return (torch.randint(0, 256, (n, k, 3, 16, 32), generator=g, dtype=torch.uint8),
                torch.rand(n, k, 16, 32, generator=g) * 30 + 1)

    seen = []

    def spy(mixed, logged, change_weight):
        out = counterfactual_token_weights(mixed, logged, change_weight)
        seen.append((change_weight, float(out[0].max())))
        return out

    monkeypatch.setattr(stage1_module, "render_counterfactuals", fake_render)
    monkeypatch.setattr(stage1_module, "counterfactual_token_weights", spy)
    config = _config(tmp_path, counterfactuals_per_scene=2, counterfactual_fraction=1.0,
                     counterfactual_change_weight=3.0)
    train_stage1(config, train_arrays=train, test_arrays=test, train_scenes=[None] * 8)
    assert len(seen) == 6 and {w for w, _ in seen} == {3.0}
    assert max(top for _, top in seen) == 4.0  # every row took another future: changed tokens weigh 1 + 3
    with pytest.raises(ValueError, match="counterfactual_change_weight"):
        _config(tmp_path, counterfactual_change_weight=-1.0)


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


def test_the_cached_warp_codes_give_the_loss_of_warping_in_the_step():
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

    torch.manual_seed(0)
    model = UnifiedModel(tiny_config(future_warp_camera=SYNTHETIC_CAMERA))
    arrays = tiny_arrays(6)
    cached = tokenize_arrays(model.tokenizer, arrays, warp_camera=SYNTHETIC_CAMERA)
    assert cached.warp_codes.shape == (6, model.tokens_per_frame)
    assert torch.equal(cached.warp_codes, model.warp_codes(arrays.image[:, -1], arrays.expert[:, None])[:, 0])
    on_the_fly = dataclasses.replace(cached, warp_codes=None)  # the model warps cached.current_image
    loss = stage1_loss(model, cached, train_trajectory=True, generator=torch.Generator().manual_seed(0))
    again = stage1_loss(model, on_the_fly, train_trajectory=True, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loss["loss"], again["loss"])
    # another current frame changes the loss: the rows read their own frame
    other = dataclasses.replace(on_the_fly, current_image=on_the_fly.current_image.flip(0))
    moved = stage1_loss(model, other, train_trajectory=True, generator=torch.Generator().manual_seed(0))
    assert float(moved["loss"].detach()) != float(loss["loss"].detach())


@pytest.mark.filterwarnings("ignore:calibration gave high bound")
def test_stage1_trains_a_warp_model_and_caches_the_counterfactuals_warps(tmp_path, monkeypatch):
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA, warped_codes

    def fake_render(scenes, trajectories):
        n, k = trajectories.shape[:2]
        g = torch.Generator().manual_seed(5)
        return (torch.randint(0, 256, (n, k, 3, 16, 32), generator=g, dtype=torch.uint8),
                torch.rand(n, k, 16, 32, generator=g) * 30 + 1)

    monkeypatch.setattr(stage1_module, "render_counterfactuals", fake_render)
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    config = _config(tmp_path, model=tiny_config(future_warp_camera=SYNTHETIC_CAMERA),
                     counterfactuals_per_scene=2, counterfactual_max_shift_m=2.0)
    out = train_stage1(config, train_arrays=train, test_arrays=test, train_scenes=[None] * 8)
    model, _ = load_checkpoint(out)
    assert model.warps_future and read_extra(out)["complete"]
    cf = torch.load(out / stage1_module.COUNTERFACTUALS, weights_only=True)
    assert cf["warp"].shape == (8, 2, model.tokens_per_frame)
    expected = warped_codes(model.tokenizer, train.image[:, -1], cf["trajectory"], camera=SYNTHETIC_CAMERA)
    assert torch.equal(cf["warp"], expected)
    # a cache written without the warps (by a model without a camera) gets them on resume
    torch.save({k: v for k, v in cf.items() if k != "warp"}, out / stage1_module.COUNTERFACTUALS)
    train_stage1(dataclasses.replace(config, sft_steps=4, resume=True), train_arrays=train,
                 test_arrays=test, train_scenes=[None] * 8)
    again = torch.load(out / stage1_module.COUNTERFACTUALS, weights_only=True)
    assert torch.equal(again["warp"], expected)
