"""Write a synthetic dataset: a train and a test split of procedural scenes, grouped into logs.

Each scene's seed is derived from ``(seed, index)`` with `numpy.random.SeedSequence`, so the same
arguments give byte-identical files whatever the number of worker processes.

Example:
    >>> import tempfile
    >>> from explorevla_rl.scenes.synthetic.generate import generate_dataset, plan_dataset
    >>> [(p.split, p.road_type, p.log_name) for p in plan_dataset(num_scenes=3, seed=7, test_fraction=0.34)]
    ... # doctest: +NORMALIZE_WHITESPACE
    [('train', 'straight', 'synthetic-s7-train-000'), ('train', 'curve', 'synthetic-s7-train-000'),
     ('test', 'intersection', 'synthetic-s7-test-000')]
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from explorevla_rl import defaults
from explorevla_rl.scenes.dataset import DatasetWriter, load_index, write_dataset
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scenes.synthetic.render import check_past_frames
from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES
from explorevla_rl.scenes.synthetic.world import BASE_TIME_US, generate_scene

SCENES_PER_LOG = 20
SCENE_SPACING_US = 20_000_000  # scenes of a log are 20 s apart (never "adjacent" frames)


@dataclass(frozen=True)
class ScenePlan:
    """What to generate for one dataset index.

    Example:
        >>> plan = plan_dataset(num_scenes=1, seed=0, test_fraction=0.0)[0]
        >>> plan.road_type, plan.split, len(plan.token)
        ('straight', 'train', 16)
    """

    index: int
    seed: int
    road_type: str
    split: str
    log_name: str
    timestamp_us: int
    token: str


def scene_seed(seed: int, index: int) -> int:
    """The per-scene seed derived from the dataset seed and the scene index."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint64)[0] >> 1)


def plan_dataset(*, num_scenes: int, seed: int, test_fraction: float = 0.2,
                 extra_train_scenes: int = 0, extra_test_scenes: int = 0) -> list[ScenePlan]:
    """The per-scene plan: road types cycle through `ROAD_TYPES`; the last scenes form the test split.

    ``extra_train_scenes`` more training scenes follow the ``num_scenes`` (indices ``num_scenes ..``),
    then ``extra_test_scenes`` more test scenes, so that a larger training or test split leaves the splits
    of ``(num_scenes, seed, test_fraction)`` as they are, scene for scene (the extra test scenes come after
    the others in the test split).
    """
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    for name, value in (("extra_train_scenes", extra_train_scenes), ("extra_test_scenes", extra_test_scenes)):
        if value < 0:
            raise ValueError(f"{name} must be >= 0, got {value}")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    n_test = round(num_scenes * test_fraction)
    if test_fraction > 0 and num_scenes >= 2:
        n_test = min(max(n_test, 1), num_scenes - 1)
    plans = []
    first_extra_test = num_scenes + extra_train_scenes
    for i in range(first_extra_test + extra_test_scenes):
        if i >= first_extra_test:  # an extra test scene: after the test split's own
            split, j = "test", n_test + i - first_extra_test
        elif i < num_scenes - n_test or i >= num_scenes:
            split, j = "train", (i if i < num_scenes else i - n_test)
        else:
            split, j = "test", i - (num_scenes - n_test)
        log = j // SCENES_PER_LOG
        token = _scene_token(seed, i)
        plans.append(ScenePlan(index=i, seed=scene_seed(seed, i), road_type=ROAD_TYPES[i % len(ROAD_TYPES)],
                               split=split, log_name=f"synthetic-s{seed}-{split}-{log:03d}",
                               timestamp_us=BASE_TIME_US + (j % SCENES_PER_LOG) * SCENE_SPACING_US,
                               token=token))
    return plans


def _scene_token(seed: int, index: int) -> str:
    return hashlib.sha1(f"explorevla-synthetic:{seed}:{index}".encode()).hexdigest()[:16]


_LOG_NAME = re.compile(r"^synthetic-s(-?\d+)-")


def plans_of_dataset(path: str | os.PathLike, split: str | None = None) -> list[ScenePlan]:
    """The `ScenePlan` of every scene of a dataset written by `generate_dataset` (one split, or all), in
    the dataset's order: what rebuilds each scene's world (its seed and road type) from its token.

    The dataset seed is read from the log names (``synthetic-s<seed>-...``) and every token matched to its
    scene index; a dataset that is not the synthetic world's raises a ``ValueError`` naming the scene."""

    entries = load_index(path)["scenes"]
    if split is not None:
        available = sorted({e["split"] for e in entries})
        chosen = [e for e in entries if e["split"] == split]
        if not chosen:
            raise ValueError(f"no split {split!r} in the dataset at {path}: it has {available}")
    else:
        chosen = entries
    plans = []
    cache: dict[int, dict[str, int]] = {}
    for e in chosen:
        match = _LOG_NAME.match(str(e.get("log_name", "")))
        if e.get("source") != "synthetic" or match is None:
            raise ValueError(f"scene {e.get('token')!r} of {path} (log {e.get('log_name')!r}, source "
                             f"{e.get('source')!r}) is not a scene of `scenes generate`: only synthetic "
                             "datasets can be rebuilt as closed-loop worlds")
        seed = int(match.group(1))
        if seed not in cache:
            cache[seed] = {_scene_token(seed, i): i for i in range(len(entries))}
        index = cache[seed].get(e["token"])
        if index is None or ROAD_TYPES[index % len(ROAD_TYPES)] != e.get("scene_type"):
            raise ValueError(f"scene {e['token']!r} of {path} matches no scene of dataset seed {seed} with "
                             f"{len(entries)} scenes; was the dataset edited after `scenes generate`?")
        plans.append(ScenePlan(index=index, seed=scene_seed(seed, index), road_type=e["scene_type"],
                               split=e["split"], log_name=e["log_name"],
                               timestamp_us=int(e["start_ns"]) // 1000, token=e["token"]))
    return plans


def _make(args: tuple[ScenePlan, tuple[int, int], int]) -> Scene:
    plan, image_hw, past_frames = args
    return generate_scene(seed=plan.seed, road_type=plan.road_type, image_hw=image_hw, split=plan.split,
                          log_name=plan.log_name, timestamp_us=plan.timestamp_us, token=plan.token,
                          past_frames=past_frames)


def _make_pickled(args: tuple[ScenePlan, tuple[int, int], int]) -> bytes:
    # plain pickle bytes: torch's multiprocessing pickler would pass every tensor as a shared-memory file
    # descriptor and run out of them on large datasets
    return pickle.dumps(_make(args), protocol=pickle.HIGHEST_PROTOCOL)


def generate_scenes(plans: list[ScenePlan], *, image_hw: tuple[int, int] = (64, 112), workers: int = 1,
                    progress: bool = False, past_frames: int = defaults.NUM_PAST_FRAMES) -> list[Scene]:
    """Generate the planned scenes (in plan order), with ``workers`` processes and ``past_frames`` camera
    frames before each current one (`generate_scene`)."""
    check_past_frames(past_frames)  # here, not once per worker
    jobs = [(p, tuple(image_hw), past_frames) for p in plans]
    if workers <= 1:
        return [_make(j) for j in tqdm(jobs, disable=not progress, desc="scenes", unit="scene")]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return [pickle.loads(b) for b in tqdm(pool.map(_make_pickled, jobs, chunksize=4), total=len(jobs),
                                              disable=not progress, desc="scenes", unit="scene")]


def generate_dataset(out_dir: str | os.PathLike, *, num_scenes: int, seed: int, test_fraction: float = 0.2,
                     extra_train_scenes: int = 0, extra_test_scenes: int = 0,
                     image_hw: tuple[int, int] = (64, 112), workers: int = 1, progress: bool = False,
                     past_frames: int = defaults.NUM_PAST_FRAMES) -> Path:
    """Generate ``num_scenes`` scenes (and ``extra_train_scenes`` / ``extra_test_scenes`` more training /
    test scenes, `plan_dataset`), each with ``past_frames`` camera frames before its current one, and write
    them with `explorevla_rl.scenes.dataset.write_dataset`."""

    check_past_frames(past_frames)  # before anything is written
    plans = plan_dataset(num_scenes=num_scenes, seed=seed, test_fraction=test_fraction,
                         extra_train_scenes=extra_train_scenes, extra_test_scenes=extra_test_scenes)
    DatasetWriter(out_dir).check_free()  # before minutes of generation, not after
    scenes = generate_scenes(plans, image_hw=image_hw, workers=workers, progress=progress,
                             past_frames=past_frames)
    by_split: dict[str, list[Scene]] = {"train": [], "test": []}
    for plan, scene in zip(plans, scenes):
        by_split[plan.split].append(scene)
    return write_dataset(out_dir, {k: v for k, v in by_split.items() if v})
