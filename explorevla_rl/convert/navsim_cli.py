"""``explorevla-rl convert navsim``: NAVSIM/OpenScene pickles + sensor blobs + nuPlan maps -> MCAP scenes.

Example:
    >>> import argparse
    >>> from explorevla_rl.convert.navsim_cli import add_parser
    >>> parser = argparse.ArgumentParser(prog="convert")
    >>> add_parser(parser.add_subparsers(dest="source"))
    >>> args = parser.parse_args(["navsim", "--logs", "L", "--sensors", "S", "--maps", "M",
    ...                           "--split", "navmini", "--out", "O"])
    >>> args.split, args.image_size, args.reference, args.max_scenes
    ('navmini', [64, 112], 'pdm-closed', None)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from explorevla_rl import defaults

SPLITS = ("navtrain", "navtest", "navmini", "trainval", "test", "mini")
REFERENCES = ("pdm-closed", "human")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``navsim`` subcommand (its ``func`` returns an int exit code)."""
    parser = subparsers.add_parser(
        "navsim",
        help="convert NAVSIM/OpenScene logs (pickles, CAM_F0 images, nuPlan maps) into scenes",
        description="Read OpenScene frame pickles (LOGS/<log>.pkl, i.e. meta_datas/<split>), window them "
        "as NAVSIM's scene filter does (4 history + 10 future frames at 2 Hz), and write one scene per "
        "window: ego history, front camera frames resized to --image-size, depth (from --depth or "
        "zeros), the 8-pose expert trajectory, agents at 10 Hz, the map excerpt, route and traffic "
        "lights from the nuPlan maps, and a reference trajectory. See docs/navsim.md. The logs are Python "
        "pickles, and unpickling a file can run any code it holds: convert only logs from a trusted source "
        "(the official OpenScene download); see docs/security.md.",
    )
    parser.add_argument("--logs", required=True, metavar="DIR",
                        help="folder of OpenScene log pickles (openscene-v1.1/meta_datas/<split>); they "
                        "are unpickled, so they must come from a trusted source")
    parser.add_argument("--sensors", required=True, metavar="DIR",
                        help="sensor blob root (openscene-v1.1/sensor_blobs/<split>); camera data_path "
                        "entries are relative to it")
    parser.add_argument("--maps", required=True, metavar="DIR",
                        help="nuPlan maps root (holds nuplan-maps-v1.0.json and "
                        "<map_name>/<version>/map.gpkg)")
    parser.add_argument("--split", required=True, choices=SPLITS,
                        help="scene split: NAVSIM's scene filter of that name (navtrain/navtest: "
                        "overlapping windows; navmini, trainval, test, mini: non-overlapping windows)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output dataset directory")
    parser.add_argument("--depth", default=None, metavar="DIR",
                        help="depth-map root mirroring the sensor tree (docs/depth_maps.md); "
                        "without it depth is all zeros")
    parser.add_argument("--image-size", nargs=2, type=int, default=list(defaults.IMAGE_HW_SMALL),
                        metavar=("H", "W"),
                        help="camera frames are resized to H x W (default %(default)s, the CPU-scale "
                        "size of the synthetic world; 256 448 is the paper's)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N",
                        help="stop after N scenes (in log order)")
    parser.add_argument("--reference", choices=REFERENCES, default="pdm-closed",
                        help="reference trajectory: PDM-Closed's plan (default) or the logged human "
                        "trajectory")
    parser.add_argument("--split-name", default=None, metavar="NAME",
                        help="dataset split name written to the index (default: --split)")
    parser.add_argument("--tokens", default=None, metavar="FILE",
                        help="keep only the scene tokens listed in FILE (one per line, or a NAVSIM "
                        "scene-filter yaml's 'tokens:' list items), e.g. navtrain's explicit token list")
    parser.add_argument("--max-frame-gap-s", type=float, default=None, metavar="S",
                        help="leave out windows whose frames are more than S seconds apart somewhere "
                        "(windows spanning frames OpenScene dropped); default: keep them, as NAVSIM does")
    parser.add_argument("--velocity-frame", choices=("ego", "lidar"), default="ego",
                        help="read the boxes' gt_velocity_3d as ego-frame (NAVSIM's reading, default) or "
                        "as the lidar frame the OpenScene producer wrote (rotated by lidar2ego)")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="convert N logs at once in worker processes (default 1: this process)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_run)


def read_tokens(path: str | Path) -> frozenset[str]:
    """Scene tokens from a text file: one per line, or a NAVSIM scene-filter yaml whose ``tokens:`` key
    lists them as ``- token`` items (its other keys, such as ``log_names:``, are skipped); ``#`` starts a
    comment."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"token list {path} does not exist: pass a file with one scene token a line")
    lines = [line.split("#", 1)[0].rstrip() for line in path.read_text().splitlines()]
    is_yaml = any(line.strip() == "tokens:" for line in lines)
    tokens, section = set(), None
    for line in lines:
        text = line.strip()
        if text.endswith(":") and not text.startswith("-"):
            section = text[:-1]
            continue
        if is_yaml and section != "tokens":
            continue
        text = text[1:].strip() if text.startswith("-") else text
        if text and ":" not in text:
            tokens.add(text.strip("'\""))
    if not tokens:
        raise ValueError(
            f"token list {path} holds no token (one scene token a line, or a yaml 'tokens:' list)")
    return frozenset(tokens)


def _run(args: argparse.Namespace) -> int:
    from explorevla_rl.convert.navsim import ConvertOptions, convert_navsim

    for bad, text in (
        (args.max_scenes is not None and args.max_scenes < 1,
         f"--max-scenes must be >= 1, got {args.max_scenes}"),
        (min(args.image_size) < 1, f"--image-size H W must be positive, got {args.image_size}"),
        (args.workers < 1, f"--workers must be >= 1, got {args.workers}"),
        (args.max_frame_gap_s is not None and args.max_frame_gap_s < 0,
         f"--max-frame-gap-s must be >= 0, got {args.max_frame_gap_s}"),
    ):
        if bad:
            print(f"error: {text}", file=sys.stderr)
            return 2
    try:
        options = ConvertOptions(
            split=args.split,
            image_hw=(int(args.image_size[0]), int(args.image_size[1])),
            reference=args.reference,
            max_scenes=args.max_scenes,
            depth_root=args.depth,
            tokens=None if args.tokens is None else read_tokens(args.tokens),
            max_frame_gap_us=None if args.max_frame_gap_s is None else round(args.max_frame_gap_s * 1e6),
            velocity_frame=args.velocity_frame,
        )
        summary = convert_navsim(logs_dir=args.logs, sensors_dir=args.sensors, maps_root=args.maps,
                                 out_dir=args.out, options=options, split_name=args.split_name,
                                 workers=args.workers, progress=not args.quiet)
    except (FileNotFoundError, ValueError) as err:  # OpenSceneFormatError and MapFormatError are ValueErrors
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(summary.describe())
    return 0
