"""The Scene field table: complete, true to the tensors, shown by help() and in docs/keys.md."""

import dataclasses
import pydoc
from pathlib import Path

import torch

from explorevla_rl.scenes.scene import SCENE_FIELDS, Scene

KEYS_MD = Path(__file__).resolve().parents[2] / "docs" / "keys.md"


def test_the_table_lists_every_field_in_order():
    assert list(SCENE_FIELDS) == [f.name for f in dataclasses.fields(Scene)]


def test_the_table_gives_each_fields_dtype_and_number_of_axes():
    scene = Scene.blank(num_agents=2, num_polygons=3, num_lights=1, image_hw=(4, 6))
    for name, (kind, _) in SCENE_FIELDS.items():
        value = getattr(scene, name)
        dtype, _, shape = kind.partition(" ")
        if dtype == "str":
            assert isinstance(value, str) if not shape else isinstance(value, list), name
            continue
        assert value.dtype == getattr(torch, dtype), name
        axes = [a for a in shape.strip("[]").split(",") if a.strip()]
        assert value.ndim == len(axes), (name, kind, tuple(value.shape))
        for size, axis in zip(value.shape, axes):
            if axis.strip().isdigit():
                assert size == int(axis), (name, kind, tuple(value.shape))


def test_help_shows_the_field_table():
    text = pydoc.render_doc(Scene, renderer=pydoc.plaintext)
    for name, (_, meaning) in SCENE_FIELDS.items():
        assert name in text and meaning in text, name
    assert "Example:" in text


def test_docs_keys_has_every_field():
    text = KEYS_MD.read_text(encoding="utf-8")
    for name, (kind, meaning) in SCENE_FIELDS.items():
        assert f"| `{name}` | {kind} | {meaning} |" in text, name
