"""What a new user reads: every command's help and the README's command list."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pgflow_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = typer.main.get_command(app).commands
runner = CliRunner()
ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _help(*args: str, width: int = 80) -> str:
    result = runner.invoke(app, [*args], env={"COLUMNS": str(width)})
    assert result.exit_code == 0, result.output
    return ANSI.sub("", result.stdout)


def test_the_command_list_is_the_one_the_readme_documents():
    assert list(COMMANDS) == ["check", "schema", "sim", "replay", "fly", "mocap", "arena", "bench"]


def test_dash_h_is_help_for_the_app_and_every_command():
    assert "Usage: pgflow [OPTIONS] COMMAND" in _help("-h")
    for name in COMMANDS:
        text = _help(name, "-h")
        assert f"Usage: pgflow {name} [OPTIONS]" in text and text == _help(name, "--help")
    out = subprocess.run([sys.executable, "-m", "pgflow_cli", "sim", "-h"], capture_output=True, text=True)
    assert out.returncode == 0 and "sim [OPTIONS] SCENARIO" in ANSI.sub("", out.stdout)


@pytest.mark.parametrize("name", ["", *COMMANDS])
def test_help_has_no_type_labels_on_flags_and_plain_usage(name):
    text = _help(*filter(None, [name]), "--help")
    assert "<bool>" not in text
    usage = next(line for line in text.splitlines() if "Usage:" in line)
    assert "{" not in usage and "[[" not in usage, usage
    if name in ("check", "sim", "fly", "arena"):
        assert usage.strip().endswith("[OPTIONS] SCENARIO")
    if name == "mocap":
        assert usage.strip().endswith("[OPTIONS] [SCENARIO]")


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_paragraphs_wrap_at_the_terminal_not_at_the_source_line_breaks(name):
    text = _help(name, "--help", width=400)
    for paragraph in inspect.cleandoc(COMMANDS[name].callback.__doc__).split("\n\n"):
        assert " ".join(paragraph.split()) in text, paragraph          # one line at 400 columns


def test_fly_help_at_80_columns_breaks_a_line_only_where_the_next_word_would_not_fit():
    prose = [line.strip() for line in _help("fly", "--help").split("╭")[0].splitlines()[3:]]
    assert "In flight, Ctrl-C once lands every drone" in " ".join(prose)
    for line, following in zip(prose, prose[1:]):
        if line and following:                                       # within a paragraph
            assert len(line) + 1 + len(following.split()[0]) > 76, (line, following)


def test_sim_help_says_what_duration_and_seed_default_to():
    text = _help("sim", "--help", width=200)
    assert "(default: the scenario's sim.duration_s)" in text
    assert "(default: the scenario's sim.seed)" in text


def _readme_commands() -> dict[str, str]:
    """The README's command list, one chunk of text per command (usage and description)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Commands\n", 1)[1].split("\n## ", 1)[0]
    chunks: dict[str, str] = {}
    name = None
    for line in block.splitlines():
        start = re.match(r" {4}pgflow (\S+)", line)
        if start:
            name = start.group(1)
            chunks[name] = ""
        if name is not None and line.startswith("    "):
            chunks[name] += line + "\n"
    return chunks


def test_readme_lists_every_option_of_every_command_and_no_other():
    chunks = _readme_commands()
    assert "--version" in chunks
    for name, command in COMMANDS.items():
        chunk = chunks[name]
        documented = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", chunk))
        options = set()
        for param in command.params:
            if isinstance(param, typer.core.TyperArgument):
                assert param.metavar in chunk, (name, param.metavar)
                continue
            longs = [opt for opt in [*param.opts, *param.secondary_opts] if opt.startswith("--")]
            options.update(longs)
            if param.is_flag:
                assert "/".join(longs) in chunk, (name, longs)
            else:
                assert f"{longs[0]} {param.metavar}" in chunk, (name, longs[0], param.metavar)
            for short in (opt for opt in param.opts if not opt.startswith("--")):
                assert short in chunk, (name, short)
        assert documented == options, name
