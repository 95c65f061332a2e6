"""Rebuild ``benchmarks/RESULTS.md`` from ``benchmarks/results/*.md``.

Each benchmark script's results live in one file under ``results/`` (written when it is rerun);
``RESULTS.md`` is ``results/headline.md`` (the intro and the headline table, edited by hand) followed by
every area's file in the order of `SECTIONS`, each under a ``## <area>: <its title>`` heading. Files that
are not listed come last, in name order, so nothing measured is left out.

Usage: ``python benchmarks/make_results.py`` (prints the sections it wrote).
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"

#: (file stem, area name) in reading order
SECTIONS = (
    ("scenes_io", "Scenes: MCAP read, cache"),
    ("synthetic", "Synthetic world"),
    ("simulation", "Scoring: simulation"),
    ("pdm", "Scoring: PDM scorer"),
    ("nuplan_map", "Real logs: nuPlan map reader"),
    ("navsim", "Real logs: NAVSIM conversion"),
    ("pdm_closed", "Real logs: PDM-Closed reference planner"),
    ("nuscenes", "Real logs: nuScenes planning metrics"),
    ("env", "Env and rewards"),
    ("world_model", "World model"),
    ("grpo", "GRPO step memory"),
    ("training", "GRPO training"),
    ("closed_loop", "Closed loop"),
    ("scale", "Scale-out"),
    ("soak", "Soak test"),
    ("fuzz", "Fuzzing the readers"),
)


def section(path: Path, area: str) -> str:
    """The file's text under one heading ``## <area>: <title>``; its own headings move down a level."""
    lines = path.read_text().strip().splitlines()
    title = lines[0].lstrip("#").strip() if lines and lines[0].startswith("#") else path.stem
    body = [("#" + line) if line.startswith("## ") else line for line in lines[1:]]
    return "\n".join([f"## {area}: {title}", *body]).rstrip() + "\n"


def main() -> None:
    listed = {stem for stem, _ in SECTIONS}
    parts = [(RESULTS / "headline.md").read_text().rstrip() + "\n"]
    written = []
    for stem, area in SECTIONS:
        path = RESULTS / f"{stem}.md"
        if path.exists():
            parts.append(section(path, area))
            written.append(stem)
    for path in sorted(RESULTS.glob("*.md")):
        if path.stem not in listed and path.stem != "headline":
            parts.append(section(path, path.stem.replace("_", " ").capitalize()))
            written.append(path.stem)
    (HERE / "RESULTS.md").write_text("\n".join(parts))
    print("RESULTS.md:", ", ".join(written))


if __name__ == "__main__":
    main()
