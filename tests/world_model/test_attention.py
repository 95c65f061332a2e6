import pytest
import torch

from explorevla_rl.world_model.attention import Segment, SequenceLayout
from explorevla_rl.world_model.layers import Attention

from .conftest import tiny_config


def _layout(joint=False):
    from explorevla_rl.world_model.model import UnifiedModel

    return UnifiedModel(tiny_config(joint_future_block=joint)).layout


def test_text_and_ego_are_causal():
    layout = _layout()
    ok = layout.allowed()
    text, ego = layout.slice("text"), layout.slice("ego")
    t = ok[text, text]
    assert torch.equal(t, torch.tril(torch.ones_like(t)))
    # text never sees ego or anything later; ego sees all text, not later positions
    assert not ok[text, ego.start :].any()
    assert ok[ego.start, : ego.start + 1].all() and not ok[ego.start, ego.start + 1 :].any()


def test_image_blocks_full_inside_and_causal_between():
    layout = _layout()
    ok = layout.allowed()
    f0, f1 = layout.slice("frame0"), layout.slice("frame1")
    assert ok[f0, f0].all() and ok[f1, f1].all()
    assert ok[f1, f0].all() and not ok[f0, f1].any()  # the current frame sees the past one, not vice versa
    assert ok[f0, : f0.start].all()  # frames see text and ego
    rgb, depth, traj = layout.slice("future_rgb"), layout.slice("future_depth"), layout.slice("trajectory")
    assert ok[traj, traj].all() and ok[rgb, traj].all()
    assert ok[depth, rgb].all() and not ok[rgb, depth].any()  # one block per image (Show-o convention)
    # nothing in the prefix attends to the trajectory or future blocks (what makes the prefix cacheable)
    assert not ok[: traj.start, traj.start :].any()


def test_joint_future_block_flag():
    layout = _layout(joint=True)
    ok = layout.allowed()
    fut = layout.slice("future")
    assert ok[fut, fut].all()


def test_padding_keys_blocked_except_diagonal():
    layout = SequenceLayout((Segment("text", 3), Segment("img", 2, full=True)))
    pad = torch.tensor([[False, False, True, False, False]])
    ok = layout.allowed(key_padding=pad)[0]
    assert not ok[3:, 2].any() and ok[2, 2]
    assert ok[3, :2].all() and ok[3, 3:].all()


def test_additive_mask_values_and_rows():
    layout = SequenceLayout((Segment("a", 2), Segment("b", 2, full=True)))
    mask = layout.additive_mask(rows=slice(2, 4))
    assert mask.shape == (1, 1, 2, 4)
    assert (mask == 0).all()  # block b sees a (earlier) and itself (full)
    full = layout.additive_mask()
    assert full[0, 0, 0, 1] == torch.finfo(torch.float32).min


@pytest.mark.parametrize("impl", ["eager", "sdpa"])
def test_mask_is_respected_by_eager_and_sdpa(impl):
    torch.manual_seed(0)
    layout = SequenceLayout((Segment("text", 3), Segment("img", 3, full=True)))
    att = Attention(dim=8, num_heads=2, implementation=impl).eval()
    x = torch.randn(1, 6, 8)
    mask = layout.additive_mask()
    y = att(x, mask=mask)[0]
    x2 = x.clone()
    x2[:, 5] += 10.0  # change the last image token
    y2 = att(x2, mask=mask)[0]
    assert torch.allclose(y[:, :3], y2[:, :3], atol=1e-6)  # text rows do not see the image
    assert not torch.allclose(y[:, 3], y2[:, 3])  # the first image token sees the last (full block)


def test_eager_equals_sdpa():
    torch.manual_seed(0)
    a = Attention(dim=8, num_heads=2, implementation="eager").eval()
    b = Attention(dim=8, num_heads=2, implementation="sdpa").eval()
    b.load_state_dict(a.state_dict())
    mask = _layout().additive_mask()[..., :10, :10]
    x = torch.randn(2, 10, 8)
    assert torch.allclose(a(x, mask=mask)[0], b(x, mask=mask)[0], atol=1e-5)


def test_layout_errors():
    with pytest.raises(ValueError, match="unique"):
        SequenceLayout((Segment("a", 1), Segment("a", 2)))
    with pytest.raises(ValueError, match="length > 0"):
        Segment("a", 0)
    with pytest.raises(KeyError, match="no segment 'zz'"):
        SequenceLayout((Segment("a", 1),)).slice("zz")
