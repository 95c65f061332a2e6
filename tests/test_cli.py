"""The command line as a whole: light to build, every flag explained, errors as one line."""

import argparse
import subprocess
import sys

import pytest

from explorevla_rl import cli

HEAVY = ("torch", "tensordict", "torchrl", "matplotlib", "scipy", "transformers", "gymnasium")


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command path, parser) for every command and nested subcommand."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from _commands(sub, (*prefix, name))


def test_building_the_parser_imports_no_heavy_module():
    code = ("import sys\nfrom explorevla_rl.cli import build_parser\nbuild_parser()\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_importing_the_package_imports_no_subpackage_and_no_gymnasium():
    code = ("import sys\nimport explorevla_rl\n"
            "print(sorted(m for m in sys.modules if m.startswith('explorevla_rl.') or m in "
            f"{HEAVY!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    code = "import gymnasium\nfrom explorevla_rl.envs import GYM_ID\nprint(GYM_ID in gymnasium.registry)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


def test_every_flag_of_every_command_has_help():
    missing = []
    for path, parser in _commands(cli.build_parser()):
        for action in parser._actions:
            if action.option_strings and action.help in (None, "", argparse.SUPPRESS):
                missing.append(f"{' '.join(path)} {action.option_strings[0]}")
            if not action.option_strings and not isinstance(action, argparse._SubParsersAction) \
                    and not action.help:
                missing.append(f"{' '.join(path)} <{action.dest}>")
    assert not missing, missing


def test_every_command_is_listed():
    names = {path for path, _ in _commands(cli.build_parser())}
    assert {("train-tokenizer",), ("sample-futures",), ("score-cases",), ("grpo",), ("eval",),
            ("scenes", "render"), ("convert", "navsim")} <= names


def test_a_refused_value_prints_one_error_line_and_exits_2(capsys):
    assert cli.main(["grpo", "--group-size", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: group_size=1: a group of one trajectory has zero advantage")
    assert "Traceback" not in err and "--debug" in err


@pytest.mark.parametrize("argv", [["--debug", "grpo", "--group-size", "1"], ["grpo", "--group-size", "1",
                                                                               "--debug"]])
def test_debug_shows_the_traceback(argv):
    with pytest.raises(ValueError, match="group_size=1"):
        cli.main(argv)


def test_a_missing_file_is_an_error_line(tmp_path, capsys):
    argv = ["eval", "--scenes", str(tmp_path), "--checkpoint", str(tmp_path / "none.pt"), "--device", "cpu"]
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.startswith(f"error: no checkpoint at {tmp_path / 'none.pt'}")


def test_error_message_of_a_key_error_has_no_quotes():
    assert cli.error_message(KeyError("no split 'x'")) == "no split 'x'"
    assert cli.error_message(ValueError("bad")) == "bad"
