"""The ``convert`` command group: ``convert navsim`` and ``convert nuscenes``.

Each converter module defines ``add_parser(subparsers)``, which adds its subcommand with
``set_defaults(func=...)``.

Example:
    >>> import argparse
    >>> from explorevla_rl.convert.commands import register
    >>> register(argparse.ArgumentParser().add_subparsers())
"""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from explorevla_rl.convert import navsim_cli, nuscenes_cli

    parser = subparsers.add_parser(
        "convert", help="convert real logs (NAVSIM/OpenScene, nuScenes) into an MCAP scene dataset",
        description="Convert real driving logs into the library's scene dataset (MCAP logs + index.json), "
        "which SceneDataset, the env and every command read like the synthetic one.")
    sources = parser.add_subparsers(dest="source", metavar="SOURCE", required=True)
    navsim_cli.add_parser(sources)
    nuscenes_cli.add_parser(sources)
