"""``explorevla-rl convert nuscenes``: a nuScenes release (read by nuscenes-devkit) -> an MCAP scene dataset.

Example:
    >>> import argparse
    >>> from explorevla_rl.convert.nuscenes_cli import add_parser
    >>> parser = argparse.ArgumentParser(prog="convert")
    >>> add_parser(parser.add_subparsers(dest="source"))
    >>> args = parser.parse_args(["nuscenes", "--dataroot", "data/nuscenes", "--version", "v1.0-mini",
    ...                           "--out", "out", "--image-size", "128", "224", "--max-scenes", "2"])
    >>> args.version, args.image_size, args.max_scenes
    ('v1.0-mini', [128, 224], 2)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from explorevla_rl import defaults

VERSIONS = ("v1.0-mini", "v1.0-trainval")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``nuscenes`` to the ``convert`` sources."""
    parser = subparsers.add_parser(
        "nuscenes",
        help="convert a nuScenes release (front camera, 2 Hz keyframes) into a scene dataset",
        description="Convert the keyframes of a nuScenes release into scenes: CAM_FRONT images, ego history "
        "and 8 expert poses at 0.5 s from ego_pose, agents from sample_annotation (interpolated to 10 Hz), "
        "the ST-P3/UniAD driving command, the map expansion's polygons when it is installed. Splits follow "
        "nuscenes-devkit's create_splits_scenes (train/val, or mini_train/mini_val for v1.0-mini).",
    )
    parser.add_argument("--dataroot", required=True, type=Path,
                        help="nuScenes root: holds samples/, sweeps/, maps/ and the VERSION/ table folder")
    parser.add_argument("--version", required=True, choices=VERSIONS, help="which release's tables to read")
    parser.add_argument("--out", required=True, type=Path,
                        help="output dataset directory (logs/ + index.json)")
    parser.add_argument("--depth", type=Path, default=None, metavar="DIR",
                        help="root of per-image depth maps (layout in docs/depth_maps.md); depth is all "
                        "zeros without it")
    parser.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"),
                        default=list(defaults.IMAGE_HW_SMALL),
                        help="camera frames are resized to H x W (default %(default)s, the CPU-scale size; "
                        "256 448 is the paper's, 900 1600 the files' own)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N",
                        help="convert only the first N nuScenes scenes of each split (a quick look)")
    parser.add_argument("--splits", nargs="+", default=None, metavar="SPLIT", choices=("train", "val"),
                        help="which output splits to write (default: train val)")
    parser.add_argument("--max-keyframe-gap-s", type=float, default=None, metavar="S",
                        help="drop keyframes whose window has keyframes more than S seconds apart (default: "
                        "convert.nuscenes.MAX_KEYFRAME_GAP_S, 1.5 x the 0.5 s between nuScenes keyframes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from explorevla_rl.convert.nuscenes import MAX_KEYFRAME_GAP_S, ConversionError, convert_nuscenes

    if args.max_scenes is not None and args.max_scenes < 1:
        print(f"error: --max-scenes must be >= 1, got {args.max_scenes}", file=sys.stderr)
        return 2
    if min(args.image_size) < 1:
        print(f"error: --image-size H W must be positive, got {args.image_size}", file=sys.stderr)
        return 2
    try:
        summary = convert_nuscenes(
            args.dataroot, version=args.version, out_dir=args.out, depth_root=args.depth,
            image_hw=(int(args.image_size[0]), int(args.image_size[1])), max_scenes=args.max_scenes,
            splits=args.splits, progress=not args.no_progress,
            max_keyframe_gap_s=(MAX_KEYFRAME_GAP_S if args.max_keyframe_gap_s is None
                                else args.max_keyframe_gap_s),
        )
    except ConversionError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    counts = ", ".join(f"{split}: {n}" for split, n in summary.scenes_per_split.items())
    print(f"wrote {summary.num_scenes} scenes ({counts}) from {summary.num_nuscenes_scenes} nuScenes scenes "
          f"to {args.out}")
    for note in summary.notes:
        print(f"note: {note}")
    return 0
