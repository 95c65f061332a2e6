"""The reference check: every output of all 200 public cases against the official NAVSIM numbers."""

import gzip
import json

import pytest

from explorevla_rl.cli import main
from explorevla_rl.scoring.commands import check_cases, format_table


@pytest.fixture(scope="module")
def rows(public_cases):
    return check_cases(public_cases)


def test_all_public_cases_match_official_navsim(rows):
    bad = [r for r in rows if r.mismatches]
    assert not bad, "\n" + format_table(bad)
    names = {r.metric for r in rows}
    for required in (
        "v1/score",
        "v1/ego_areas",
        "v1/comfort_flags",
        "v2/epdms",
        "v2/ec",
        "v2_hf/epdms",
        "v2/prev_sim_states",
        "v1/sim_states",
        "v2/ttc_time_idx",
    ):
        assert required in names
    assert all(r.cases == 200 and r.values == 1600 for r in rows)


def _write(path, cases):
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        for c in cases:
            fh.write(json.dumps(c) + "\n")


def test_command_passes_and_writes_json(public_cases, tmp_path, capsys):
    path = tmp_path / "few.jsonl.gz"
    _write(path, public_cases[:3])
    out_json = tmp_path / "out.json"
    assert main(["score-cases", str(path), "--repeat", "2", "--json", str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert report["mismatches"] == 0
    assert report["v1"]["proposals"] == 48 and report["v1"]["proposals_per_s"] > 0
    assert report["v2"]["proposals_per_s"] > 0
    assert report["v1"]["prepared_proposals_per_s"] > 0 and report["v2"]["prepare_seconds"] > 0
    text = capsys.readouterr().out
    assert "v2_hf/epdms" in text and "every value matches" in text


@pytest.mark.parametrize("parallel", ["processes", "threads"])
def test_command_with_two_workers_matches_single_scoring(public_cases, tmp_path, capsys, monkeypatch,
                                                         parallel):
    monkeypatch.setattr("explorevla_rl.scoring.scorer.MIN_ROWS_PER_WORKER", 1)  # split at this size
    monkeypatch.setattr("explorevla_rl.scoring.scorer.MIN_ROWS_PER_PROCESS", 1)
    path = tmp_path / "few.jsonl.gz"
    _write(path, public_cases[:3])
    out_json = tmp_path / "out.json"
    args = ["score-cases", str(path), "--repeat", "2", "--workers", "2", "--parallel", parallel]
    assert main([*args, "--json", str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert report["mismatches"] == 0 and report["v1"]["proposals"] == 48
    assert report["v2"]["proposals_per_s"] > 0
    assert "every value matches" in capsys.readouterr().out


def test_command_fails_on_a_changed_reference(public_cases, tmp_path, capsys):
    case = json.loads(json.dumps(public_cases[0]))
    case["proposals"][2]["v1"]["nc"] = 0.5 if case["proposals"][2]["v1"]["nc"] != 0.5 else 1.0
    path = tmp_path / "bad.jsonl.gz"
    _write(path, [case])
    assert main(["score-cases", str(path)]) == 1
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("v1/nc "))
    assert line.split()[3] == "1"  # one mismatch


def _moved(case: dict, dx_m: float, dy_m: float) -> dict:
    """``case`` with every global x, y moved by (dx_m, dy_m): ego states, map, agents and every simulated
    state; poses in the ego frame (proposals, reference, human, previous frame) stay as they are."""
    case = json.loads(json.dumps(case))

    def xy(row):  # [x, y, ...] in place
        row[0] += dx_m
        row[1] += dy_m

    for state in [case["ego"], case.get("prev_ego"), *case["ego_past"]]:
        if state is not None:
            state["x"] += dx_m
            state["y"] += dy_m
    for polygon in case["map"]["polygons"]:
        for row in polygon["exterior"]:
            xy(row)
    for row in case["map"]["centerline"]:
        xy(row)
    for agent in case["agents"]:
        for row in agent["poses"]:
            xy(row)
    rows = [*case["reference"]["sim_states"], *((case.get("human") or {}).get("sim_states") or [])]
    for proposal in case["proposals"]:
        rows += [*proposal["sim_states"], *proposal["interp_states"]]
        rows += proposal["v2"]["prev_sim_states"] or []
    for row in rows:
        xy(row)
    return case


def test_cases_moved_to_utm_scale_still_match_official_navsim(public_cases):
    """Translation to UTM-scale coordinates (x ~ 6.5e5 m, y ~ 4.9e6 m, as nuPlan's maps) changes no score:
    every output still matches the official numbers of the unmoved case."""
    moved = [_moved(case, 6.5e5, 4.9e6) for case in public_cases[::4]]
    assert moved[0]["ego"]["x"] > 6e5 and moved[0]["proposals"][0]["sim_states"][0][1] > 4.8e6
    rows = check_cases(moved)
    bad = [r for r in rows if r.mismatches]
    assert not bad, "\n" + format_table(bad)
    assert all(r.cases == 50 for r in rows)
