"""The stage-1 trainer state: safetensors + JSON round trip, and the refusals that name their cause."""

import json
import math

import pytest
import torch

from explorevla_rl.training.stage1_checkpoint import (
    TRAINER_MANIFEST,
    TRAINER_TENSORS,
    read_trainer_state,
    write_trainer_state,
)


def _unit(tmp_path, step=5):
    (tmp_path / "model.safetensors").write_bytes(b"weights")
    (tmp_path / "config.json").write_text(json.dumps({"extra": {"step": step}}))
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.Linear(2, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=0.01, betas=(0.9, 0.98), weight_decay=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 ** s)
    for _ in range(3):
        model(torch.randn(4, 3)).sum().backward()
        opt.step()
        sched.step()
    return model, opt, sched


def test_optimizer_and_scheduler_round_trip_exactly(tmp_path):
    model, opt, sched = _unit(tmp_path)
    extra = {"inf": math.inf, "pair": (1, "a"), 3: [None, True]}
    write_trainer_state(tmp_path, step=5, optimizer=opt.state_dict(), scheduler={**sched.state_dict(), **{
        "x": extra}})
    state = read_trainer_state(tmp_path)
    assert state["step"] == 5
    assert state["scheduler"]["x"] == extra
    fresh = torch.optim.AdamW(model.parameters(), lr=0.01, betas=(0.9, 0.98), weight_decay=0.1)
    fresh.load_state_dict(state["optimizer"])
    want, got = opt.state_dict(), fresh.state_dict()
    assert got["param_groups"] == want["param_groups"]  # betas stay a tuple
    for pid, entry in want["state"].items():
        for key, value in entry.items():
            assert torch.equal(got["state"][pid][key], value)


def test_a_truncated_tensor_file_is_refused_by_name(tmp_path):
    _, opt, sched = _unit(tmp_path)
    write_trainer_state(tmp_path, step=5, optimizer=opt.state_dict(), scheduler=sched.state_dict())
    data = (tmp_path / TRAINER_TENSORS).read_bytes()
    (tmp_path / TRAINER_TENSORS).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"changed since the manifest: trainer_state\.safetensors"):
        read_trainer_state(tmp_path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{not json", r"trainer_state\.json: not valid JSON"),
        ("[" * 100_000 + "]" * 100_000, r"trainer_state\.json: not valid JSON \(RecursionError"),
        (json.dumps({"format": "other"}), r"not a stage-1 trainer state"),
        (json.dumps({"format": "explorevla-rl/stage1-trainer-state", "format_version": 1, "step": "5"}),
         r"step and sha256 entries are missing or malformed"),
    ],
)
def test_a_damaged_manifest_is_refused_by_name(tmp_path, text, match):
    _, opt, sched = _unit(tmp_path)
    write_trainer_state(tmp_path, step=5, optimizer=opt.state_dict(), scheduler=sched.state_dict())
    (tmp_path / TRAINER_MANIFEST).write_text(text)
    with pytest.raises(ValueError, match=match):
        read_trainer_state(tmp_path)


def test_a_value_json_cannot_hold_is_refused_when_writing(tmp_path):
    _unit(tmp_path)
    with pytest.raises(TypeError, match=r"scheduler\.lr_lambdas\[0\] is a function"):
        write_trainer_state(tmp_path, step=1, optimizer={}, scheduler={"lr_lambdas": [lambda s: s]})


def test_an_edited_optimizer_entry_is_refused(tmp_path):
    """The JSON half of the trainer state has a hash of its own: a changed learning rate is caught."""
    _, opt, sched = _unit(tmp_path)
    write_trainer_state(tmp_path, step=5, optimizer=opt.state_dict(), scheduler=sched.state_dict())
    manifest = json.loads((tmp_path / TRAINER_MANIFEST).read_text())
    manifest["optimizer"]["param_groups"][0]["lr"] = 1.0
    (tmp_path / TRAINER_MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match=r"trainer_state\.json: its optimizer and scheduler entries were"):
        read_trainer_state(tmp_path)
