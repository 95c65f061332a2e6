import pytest
import torch

from explorevla_rl.world_model.model import UnifiedModel, _add_warp

from .conftest import tiny_config, tiny_inputs


def test_plan_shapes_and_log_std_bounds(tiny_model):
    image, state, command, _ = tiny_inputs(B=3)
    loc, log_std = tiny_model.plan(image, state, command)
    assert loc.shape == (3, 8, 3) and log_std.shape == (3, 8, 3)
    c = tiny_model.config
    assert (log_std >= c.log_std_min).all() and (log_std <= c.log_std_max).all()


def test_future_logits_shapes_and_trajectory_dependence(tiny_model):
    image, state, command, traj = tiny_inputs(B=2, G=3)
    rgb, depth = tiny_model.future_logits(image, state, command, traj)
    K, M = 16, 8
    assert rgb.shape == (2, 3, M, K) and depth.shape == (2, 3, M, K)
    assert not torch.allclose(rgb[:, 0], rgb[:, 1])  # conditioned on the trajectory


def test_prefix_shared_logits_equal_full_forward(tiny_model):
    image, state, command, traj = tiny_inputs(B=2, G=4)
    with torch.no_grad():
        rgb, depth = tiny_model.future_logits(image, state, command, traj)
        codes = tiny_model.frame_codes(image).repeat_interleave(4, 0)
        rgb_ref, depth_ref = tiny_model.full_sequence_logits(
            codes, state.repeat_interleave(4, 0), command.repeat_interleave(4, 0), traj.flatten(0, 1)
        )
    assert torch.allclose(rgb.flatten(0, 1), rgb_ref, atol=1e-5)
    assert torch.allclose(depth.flatten(0, 1), depth_ref, atol=1e-5)


def test_lora_targets_are_linear_layers(tiny_model):
    names = tiny_model.lora_target_modules()
    found = {n.rsplit(".", 1)[-1] for n, m in tiny_model.named_modules() if isinstance(m, torch.nn.Linear)}
    assert set(names) <= found


def test_tokenizer_is_frozen_and_stays_eval(tiny_model):
    tiny_model.train()
    assert not tiny_model.tokenizer.training
    assert not any(p.requires_grad for p in tiny_model.tokenizer.parameters())


def test_input_errors(tiny_model):
    image, state, command, traj = tiny_inputs(B=2)
    with pytest.raises(ValueError, match="'image' has shape"):
        tiny_model.plan(image[:, :1], state, command)
    with pytest.raises(ValueError, match="'state' has shape"):
        tiny_model.plan(image, state[:, :5], command)
    with pytest.raises(ValueError, match=r"schema\.Command"):
        tiny_model.plan(image, state, torch.tensor([0, 7]))
    with pytest.raises(ValueError, match="'trajectories' has shape"):
        tiny_model.future_logits(image, state, command, traj[:, :, :5])
    with pytest.raises(ValueError, match="text_len=1 is too short"):
        UnifiedModel(tiny_config(text_len=1))


def test_peft_lora_wraps_the_model(tiny_model):
    from peft import LoraConfig, get_peft_model

    image, state, command, _ = tiny_inputs(B=1)
    ref = tiny_model.plan(image, state, command)[0]
    peft_model = get_peft_model(
        tiny_model, LoraConfig(r=4, lora_alpha=8, target_modules=tiny_model.lora_target_modules())
    )
    with torch.no_grad():
        out = peft_model.base_model.model.plan(image, state, command)[0]
    assert torch.allclose(ref, out, atol=1e-6)  # LoRA B = 0 at init


def _warp_model() -> UnifiedModel:
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

    torch.manual_seed(0)
    return UnifiedModel(tiny_config(future_warp_camera=SYNTHETIC_CAMERA)).eval()


def test_a_warp_model_reads_the_current_frame_warped_to_the_trajectory():
    model = _warp_model()
    image, state, command, traj = tiny_inputs(B=2, G=4)
    with torch.no_grad():
        # standing still at the future frame's time: the warp is the current frame itself
        still = torch.zeros(2, 1, 8, 3)
        assert torch.equal(model.warp_codes(image[:, -1], still)[:, 0], model.frame_codes(image)[:, -1])
        rgb, depth = model.future_logits(image, state, command, traj)
        codes = model.frame_codes(image).repeat_interleave(4, 0)
        rgb_ref, depth_ref = model.full_sequence_logits(
            codes, state.repeat_interleave(4, 0), command.repeat_interleave(4, 0), traj.flatten(0, 1),
            current_image=image[:, -1].repeat_interleave(4, 0),
        )
        assert torch.allclose(rgb.flatten(0, 1), rgb_ref, atol=1e-5)
        assert torch.allclose(depth.flatten(0, 1), depth_ref, atol=1e-5)
        # the warp embedding enters: zeroing it changes the logits, and only those of the future frames
        model.warp_embed.weight.zero_()
        rgb_off, _ = model.future_logits(image, state, command, traj)
    assert not torch.allclose(rgb, rgb_off)
    assert model.warps_future and not UnifiedModel(tiny_config()).warps_future


def test_a_warp_model_without_the_current_frame_says_how_to_give_it():
    model = _warp_model()
    image, state, command, traj = tiny_inputs(B=2, G=2)
    prefix = model.prefix(model.frame_codes(image), state, command)
    with pytest.raises(ValueError, match=r"no current_image: build it with model.scene_prefix"):
        model.future_logits_from_prefix(prefix, traj)
    with pytest.raises(ValueError, match="current_image"):
        model.warp_codes(image[:, -1, :, :8], traj)  # wrong size
    with pytest.raises(ValueError, match=r"needs ModelConfig\.future_warp_camera"):
        UnifiedModel(tiny_config()).warp_codes(image[:, -1], traj)
    loc, _ = model.plan_from_prefix(prefix)  # planning does not need it
    assert loc.shape == (2, 8, 3)


@pytest.mark.parametrize(
    ("camera", "match"),
    [
        ((64.0, 1.6), r"future_warp_camera must be None or \(hfov deg, forward m, height m\)"),
        ((200.0, 1.6, 1.6), r"future_warp_camera \(hfov deg\)"),
        ((64.0, 1.6, -1.0), r"future_warp_camera \(height m\)"),
        ((64.0, "ahead", 1.6), r"future_warp_camera \(forward m\)"),
    ],
)
def test_a_bad_warp_camera_is_named(camera, match):
    with pytest.raises(ValueError, match=match):
        tiny_config(future_warp_camera=camera)


def test_the_warp_embedding_is_added_at_both_future_frames_only():
    x = torch.zeros(2, 3 + 2 * 4, 5)  # [R, L, D]: 3 positions before the future, then RGB M = 4, depth M = 4
    warp = torch.arange(2 * 4 * 5, dtype=torch.float32).view(2, 4, 5)  # [R, M, D]
    out = _add_warp(x, warp, future_start=3)
    assert torch.equal(out[:, :3], x[:, :3])
    assert torch.equal(out[:, 3:7], warp)  # the future RGB positions
    assert torch.equal(out[:, 7:], warp)  # the future depth positions
    assert _add_warp(x, None, future_start=3) is x


def test_the_model_reads_the_latest_frames_of_a_longer_history(tiny_model):
    image, state, command, _ = tiny_inputs(B=2)  # [2, 2, 3, H, W]
    older = torch.randint(0, 256, image[:, :2].shape, dtype=torch.uint8)
    longer = torch.cat([older, image], dim=1)  # [2, 4, 3, H, W]: two more frames before
    with torch.no_grad():
        assert torch.equal(tiny_model.frame_codes(longer), tiny_model.frame_codes(image))
        loc, _ = tiny_model.plan(longer, state, command)
        torch.testing.assert_close(loc, tiny_model.plan(image, state, command)[0])
    with pytest.raises(ValueError, match=r"1 frames, the model reads the latest 2 .*--past-frames"):
        tiny_model.frame_codes(image[:, 1:])
