"""Tiny cached factories for the synthetic-world tests."""

from __future__ import annotations

from functools import cache

from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES
from explorevla_rl.scenes.synthetic.world import build_world, generate_scene

SEEDS = (0, 1, 2, 3, 4, 5)
SMALL_HW = (16, 28)


@cache
def world(seed: int, road_type: str) -> dict:
    return build_world(seed=seed, road_type=road_type)


@cache
def scene(seed: int, road_type: str, image_hw: tuple[int, int] = SMALL_HW):
    return generate_scene(seed=seed, road_type=road_type, image_hw=image_hw)


def cases() -> list[tuple[int, str]]:
    return [(s, t) for t in ROAD_TYPES for s in SEEDS]
