import csv

import pytest
import torch

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.world_model.checkpoint import load_checkpoint, load_normalizers, read_extra
from explorevla_rl.world_model.config import Stage1Config
from explorevla_rl.world_model.data import SceneArrays, tokenize_arrays
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.stage1 import TRAINER_STATE, stage1_loss, train_stage1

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
    assert torch.load(out / TRAINER_STATE, weights_only=False)["step"] == 6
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
def test_stage1_loads_the_shipped_tokenizer_for_its_config(tmp_path, monkeypatch):
    import explorevla_rl.world_model.stage1 as stage1_module
    from explorevla_rl.world_model.checkpoint import save_tokenizer
    from explorevla_rl.world_model.tokenizer import ImageTokenizer

    torch.manual_seed(5)
    shipped = ImageTokenizer(tiny_config().tokenizer)
    save_tokenizer(tmp_path / "shipped", shipped)
    monkeypatch.setattr(stage1_module, "shipped_tokenizer_dir",
                        lambda config: tmp_path / "shipped" if config == tiny_config().tokenizer else None)
    train, test = tiny_arrays(8, seed=0), tiny_arrays(4, seed=1)
    out = train_stage1(_config(tmp_path, pretrain_steps=1, sft_steps=1), train_arrays=train, test_arrays=test)
    model, _ = load_checkpoint(out)
    assert read_extra(out)["tokenizer_source"] == "shipped" and not (out / "tokenizer").exists()
    for name, value in shipped.state_dict().items():
        torch.testing.assert_close(model.tokenizer.state_dict()[name], value)
    again = train_stage1(_config(tmp_path, out=tmp_path / "retrained", pretrain_steps=1, sft_steps=1,
                                 retrain_tokenizer=True), train_arrays=train, test_arrays=test)
    assert read_extra(again)["tokenizer_source"] == "trained" and (again / "tokenizer").is_dir()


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
