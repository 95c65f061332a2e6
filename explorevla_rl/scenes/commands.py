"""``explorevla-rl scenes ...``: ``info``, ``check [--salvage OUT]``, and the synthetic world's ``generate``
and ``render`` (added by `explorevla_rl.scenes.synthetic.cli` when that module is installed).

Example:
    >>> import argparse
    >>> from explorevla_rl.scenes.commands import register
    >>> parser = argparse.ArgumentParser(prog="explorevla-rl")
    >>> register(parser.add_subparsers(dest="command"))
    >>> args = parser.parse_args(["scenes", "check", "some/dir", "--salvage", "out"])
    >>> args.path, args.salvage
    ('some/dir', 'out')
"""

from __future__ import annotations

import argparse
import importlib
import json
import shutil
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from explorevla_rl.scenes.errors import SceneFormatError

if TYPE_CHECKING:
    from explorevla_rl.scenes.mcap_check import Problem

# the dataset, MCAP and checking modules (torch, tensordict) are imported by the functions that use them,
# so that building the command line parser stays light

_SYNTHETIC_CLI = "explorevla_rl.scenes.synthetic.cli"


def register(subparsers) -> None:
    """Add the ``scenes`` command group to the top-level ``explorevla-rl`` parser."""
    scenes = subparsers.add_parser(
        "scenes",
        help="scene datasets and MCAP scene logs",
        description="Inspect, check, salvage (and generate, render) scene datasets.",
    )
    sub = scenes.add_subparsers(dest="scenes_command", metavar="SUBCOMMAND")
    scenes.set_defaults(func=lambda args: (scenes.print_help(), 2)[1])

    info = sub.add_parser(
        "info",
        help="counts by split, scene type and source",
        description="Print what a dataset directory (or one .mcap log) holds.",
    )
    info.add_argument("path", help="dataset directory (with index.json) or one .mcap log")
    info.add_argument("--json", action="store_true", help="print the counts as JSON")
    info.set_defaults(func=_info)

    check = sub.add_parser(
        "check",
        help="validate every file (CRCs, records, scenes); exit 1 on damage",
        description="Validate every log of a dataset (or one log): every record, every CRC, "
        "every scene. Reports the first damaged record of each file by byte "
        "offset and exits 1 if anything is damaged.",
    )
    check.add_argument("path", help="dataset directory (with index.json) or one .mcap log")
    check.add_argument(
        "--salvage",
        metavar="OUT",
        default=None,
        help="write the intact chunks of damaged files to OUT (for a dataset: a full dataset "
        "with the intact logs copied and the index rewritten)",
    )
    check.set_defaults(func=_check)

    try:
        synthetic = importlib.import_module(_SYNTHETIC_CLI)
    except ModuleNotFoundError as err:
        if err.name != _SYNTHETIC_CLI:  # the module exists but something it imports is missing: surface it
            raise
        return
    synthetic.add_generate_parser(sub)
    synthetic.add_render_parser(sub)


# --------------------------------------------------------------------------------------------------
def summarize(path: str | Path) -> dict:
    """Counts of a dataset directory or one log: scenes, by split, by scene type, by source, files."""
    from explorevla_rl.scenes.dataset import SceneDataset
    from explorevla_rl.scenes.mcap_io import LogReader

    path = Path(path)
    if path.is_file():
        with LogReader(path) as reader:
            scenes = reader.read_all()
        entries = [{"split": s.data_split, "scene_type": s.scene_type, "source": s.source} for s in scenes]
        files = 1
    else:
        ds = SceneDataset(path, cache=False)
        entries = [
            {"split": a, "scene_type": b, "source": c}
            for a, b, c in zip(ds.splits, ds.scene_types, ds.sources)
        ]
        files = len(set(ds.files))
    out = {"path": str(path), "scenes": len(entries), "files": files}
    for key in ("split", "scene_type", "source"):
        out[f"by_{key}"] = dict(sorted(Counter(e[key] or "(none)" for e in entries).items()))
    if path.is_dir():
        out["sizes"] = ds.sizes
    return out


def _info(args: argparse.Namespace) -> int:
    try:
        summary = summarize(args.path)
    except (FileNotFoundError, SceneFormatError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{summary['path']}: {summary['scenes']} scenes in {summary['files']} file(s)")
    for key in ("split", "scene_type", "source"):
        counts = ", ".join(f"{k} {v}" for k, v in summary[f"by_{key}"].items())
        print(f"  by {key.replace('_', ' ')}: {counts}")
    if "sizes" in summary:
        print("  padded sizes: " + ", ".join(f"{k}={v}" for k, v in summary["sizes"].items()))
    return 0


# --------------------------------------------------------------------------------------------------
def check_dataset(root: str | Path) -> dict[str, list[Problem]]:
    """Problems of every log of a dataset (relative file -> problems), plus index/log mismatches."""
    from explorevla_rl.scenes.dataset import INDEX_FILE, LOGS_DIR, load_index
    from explorevla_rl.scenes.mcap_check import Problem, check_log
    from explorevla_rl.scenes.mcap_io import LogReader

    root = Path(root)
    index = load_index(root)
    listed: dict[str, set[str]] = {}
    for entry in index["scenes"]:
        listed.setdefault(entry["file"], set()).add(entry["token"])
    on_disk = {f"{LOGS_DIR}/{p.name}" for p in (root / LOGS_DIR).glob("*.mcap")}
    out: dict[str, list[Problem]] = {}
    for file in sorted(set(listed) | on_disk):
        full = root / file
        if not full.is_file():
            out[file] = [Problem(str(full), None, "file", f"listed in {INDEX_FILE} but missing")]
            continue
        problems = check_log(full)
        if not problems and file in listed:
            with LogReader(full) as reader:
                absent = sorted(listed[file] - set(reader.tokens))
            if absent:
                problems = [
                    Problem(
                        str(full),
                        None,
                        "scene index",
                        f"{len(absent)} scene(s) of {INDEX_FILE} are not in the file, e.g. {absent[:3]}",
                    )
                ]
        out[file] = problems
    return out


def salvage_dataset(root: str | Path, out: str | Path, problems: dict[str, list[Problem]]) -> list[str]:
    """Write a dataset at ``out``: intact logs copied, damaged ones salvaged, the index of what survived."""
    from explorevla_rl.scenes.dataset import INDEX_FILE, LOGS_DIR, load_index
    from explorevla_rl.scenes.mcap_check import salvage_log
    from explorevla_rl.scenes.mcap_io import LogReader

    root, out = Path(root), Path(out)
    if out.resolve() == root.resolve():
        raise ValueError(f"--salvage OUT must differ from the dataset itself ({root})")
    (out / LOGS_DIR).mkdir(parents=True, exist_ok=True)
    lines, kept_tokens = [], {}
    for file, found in problems.items():
        source, target = root / file, out / file
        if not source.is_file():
            lines.append(f"{file}: missing, nothing to salvage")
            continue
        if found:
            report = salvage_log(source, target)
            lines.append(
                f"{file}: kept {report.chunks_kept}/{report.chunks_total} chunks, {report.scenes_kept}"
                f"/{report.scenes_expected if report.scenes_expected is not None else '?'} scenes -> "
                f"{target}"
            )
        else:
            shutil.copy2(source, target)
        with LogReader(target) as reader:
            kept_tokens[file] = set(reader.tokens)
    index = load_index(root)
    index["scenes"] = [e for e in index["scenes"] if e["token"] in kept_tokens.get(e["file"], ())]
    tmp = out / (INDEX_FILE + ".partial")
    tmp.write_text(json.dumps(index, indent=1, sort_keys=True) + "\n")
    tmp.replace(out / INDEX_FILE)
    lines.append(f"{out}: dataset of {len(index['scenes'])} scenes written")
    return lines


def _salvage(path: Path, target: Path, problems: dict[str, list[Problem]]) -> list[str]:
    """Salvage the dataset or log ``path`` into ``target``; the lines to print."""
    from explorevla_rl.scenes.mcap_check import salvage_log

    if path.is_dir():
        return salvage_dataset(path, target, problems)
    target = target / path.name if target.is_dir() or not target.suffix else target
    target.parent.mkdir(parents=True, exist_ok=True)
    report = salvage_log(path, target)
    lines = [
        f"{path}: kept {report.chunks_kept}/{report.chunks_total} chunks, {report.scenes_kept} "
        f"scenes -> {target}"
    ]
    found = {str(p) for p in problems.get(path.name, [])}
    return lines + [str(p) for p in report.problems if str(p) not in found]


def _check(args: argparse.Namespace) -> int:
    from explorevla_rl.scenes.mcap_check import check_log

    path = Path(args.path)
    try:
        if path.is_dir():
            problems = check_dataset(path)
        elif path.is_file():
            problems = {path.name: check_log(path)}
        else:
            raise FileNotFoundError(f"nothing to check at {path}: give a dataset directory or a .mcap log")
    except (FileNotFoundError, SceneFormatError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    damaged = {file: found for file, found in problems.items() if found}
    for file, found in problems.items():
        if found:
            more = f" (+{len(found) - 1} more problem(s))" if len(found) > 1 else ""
            print(f"DAMAGED {found[0]}{more}")
        else:
            print(f"ok      {path / file if path.is_dir() else path}")
    print(f"{len(problems) - len(damaged)} of {len(problems)} file(s) ok, {len(damaged)} damaged")
    if damaged and args.salvage:
        try:
            lines = _salvage(path, Path(args.salvage), problems)
        except SceneFormatError as err:  # e.g. a log of a newer format version: nothing this library can copy
            print(f"error: cannot salvage: {err}", file=sys.stderr)
            return 1
        print("\n".join(f"salvage {line}" for line in lines))
    elif damaged:
        print(f"to recover the intact chunks: explorevla-rl scenes check {path} --salvage OUT")
    return 1 if damaged else 0
