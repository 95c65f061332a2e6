"""``scenes generate`` and ``scenes render``: the synthetic world's two subcommands.

`explorevla_rl.scenes.commands` adds them to the ``scenes`` command group.

Example:
    >>> import argparse
    >>> from explorevla_rl.scenes.synthetic.cli import add_generate_parser, add_render_parser
    >>> sub = argparse.ArgumentParser().add_subparsers()
    >>> args = add_generate_parser(sub).parse_args(["--out", "d", "--num-scenes", "4", "--seed", "1"])
    >>> args.num_scenes, args.image_size, args.test_fraction
    (4, [64, 112], 0.2)
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from explorevla_rl import defaults


def _run_generate(args: argparse.Namespace) -> int:
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    if args.num_scenes < 1:
        raise SystemExit(f"--num-scenes must be >= 1, got {args.num_scenes}")
    h, w = args.image_size
    if h < 1 or w < 1:
        raise SystemExit(f"--image-size must be two positive integers H W, got {h} {w}")
    start = time.perf_counter()
    for flag, value in (("--extra-train-scenes", args.extra_train_scenes),
                        ("--extra-test-scenes", args.extra_test_scenes)):
        if value < 0:
            raise SystemExit(f"{flag} must be >= 0, got {value}")
    out = generate_dataset(args.out, num_scenes=args.num_scenes, seed=args.seed,
                           test_fraction=args.test_fraction, extra_train_scenes=args.extra_train_scenes,
                           extra_test_scenes=args.extra_test_scenes, image_hw=(h, w), workers=args.workers,
                           progress=not args.quiet, past_frames=args.past_frames)
    took = time.perf_counter() - start
    total = args.num_scenes + args.extra_train_scenes + args.extra_test_scenes
    print(f"wrote {total} synthetic scenes to {out} in {took:.1f} s "
          f"({total / took:.1f} scenes/s, {args.workers} worker(s))")
    return 0


def add_generate_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``generate --out DIR --num-scenes N --seed S [--test-fraction F --image-size H W --past-frames P
    --workers K]``."""
    p = subparsers.add_parser("generate", help="write a train and a test split of synthetic scenes",
                              description="Generate procedural driving scenes (straight roads, curves, "
                                          "intersections, merges) and write them as MCAP logs.")
    p.add_argument("--out", required=True, help="output dataset directory")
    p.add_argument("--num-scenes", type=int, required=True, help="number of scenes (both splits)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (same seed -> identical files)")
    p.add_argument("--test-fraction", type=float, default=0.2, help="share of scenes in the test split")
    p.add_argument("--extra-train-scenes", type=int, default=0,
                   help="more training scenes after the --num-scenes (the test split stays as it is)")
    p.add_argument("--extra-test-scenes", type=int, default=0,
                   help="more test scenes after those (the other scenes stay as they are)")
    p.add_argument("--image-size", type=int, nargs=2, default=[64, 112], metavar=("H", "W"),
                   help="camera image height and width (default 64 112)")
    p.add_argument("--past-frames", type=int, default=defaults.NUM_PAST_FRAMES,
                   help="camera frames before the current one, 0.5 s apart (up to 3: t0 - 1.5 s); the "
                        "rest of each scene does not depend on it")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (the files do not depend on it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_generate)
    return p


def _run_render(args: argparse.Namespace) -> int:
    from explorevla_rl.scenes.dataset import SceneDataset
    from explorevla_rl.scenes.render_bev import render_bev

    dataset = SceneDataset(args.scenes)
    if args.token not in set(dataset.tokens):
        raise SystemExit(f"no scene with token {args.token!r} in {args.scenes}; "
                         f"`explorevla-rl scenes info {args.scenes}` lists what is there")
    out = render_bev(dataset[args.token], Path(args.out))
    print(f"wrote {out}")
    return 0


def add_render_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``render TOKEN --scenes DIR --out FILE.png``."""
    p = subparsers.add_parser("render", help="bird's-eye picture of one scene beside its camera and depth")
    p.add_argument("token", help="scene token")
    p.add_argument("--scenes", required=True, help="dataset directory")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.set_defaults(func=_run_render)
    return p
