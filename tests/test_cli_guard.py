"""The one net under every command (cli.errors.guarded): no input and no full stdout ends in a traceback.

Run through the real entry point in a subprocess, as a user's shell runs it: stdout on /dev/full, stdout a
pipe closed at once, a library error that reaches the top, a bug, Python warnings.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pgflow_cli.cli.errors import EXIT_BAD_INPUT, EXIT_INTERNAL, guarded

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_s1_hexagon.yaml"
ENTRY = "import sys; from pgflow_cli.cli import main; sys.argv[0] = 'pgflow'; main()"


def _pgflow(*args: str, stdout=subprocess.PIPE, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", ENTRY, *args], stdout=stdout, stderr=subprocess.PIPE, text=True,
                          timeout=120, env={**os.environ, **(env or {})})


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full here")
@pytest.mark.parametrize("args", [("schema",), ("check", str(SCENARIO))])
def test_a_full_stdout_is_one_line_and_exit_2(args):
    with open("/dev/full", "w") as full:
        result = _pgflow(*args, stdout=full)
    assert result.returncode == EXIT_BAD_INPUT, result.stderr
    assert result.stderr.splitlines() == ["pgflow: cannot write the output: No space left on device"], result.stderr


def test_a_closed_pipe_is_quiet():
    process = subprocess.Popen([sys.executable, "-c", ENTRY, "schema"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    process.stdout.close()             # as `pgflow schema | head -0` does
    _, stderr = process.communicate(timeout=60)
    assert process.returncode != 0     # click answers a closed pipe itself, quietly, with 1
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr


def _guarded_exit(run, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as stop:
        guarded(run)
    return stop.value.code, capsys.readouterr().err


def test_a_library_refusal_that_reaches_the_top_is_its_own_line(capsys, tmp_path):
    from pgflow_cli.logs import LogError

    def run():
        raise LogError(f"{tmp_path}/meta.json: not JSON")

    assert _guarded_exit(run, capsys) == (EXIT_BAD_INPUT, f"{tmp_path}/meta.json: not JSON\n")


def test_a_bug_is_one_line_naming_it_and_exit_70(capsys, monkeypatch):
    monkeypatch.delenv("PGFLOW_DEBUG", raising=False)

    def run():
        raise TypeError("unsupported operand")

    code, err = _guarded_exit(run, capsys)
    assert code == EXIT_INTERNAL
    assert err.splitlines() == ["pgflow: internal error, a bug in pgflow (TypeError: unsupported operand); "
                                "PGFLOW_DEBUG=1 shows where"]


def test_the_traceback_of_a_bug_with_pgflow_debug(capsys, monkeypatch):
    monkeypatch.setenv("PGFLOW_DEBUG", "1")

    def run():
        raise TypeError("unsupported operand")

    code, err = _guarded_exit(run, capsys)
    assert code == EXIT_INTERNAL and "Traceback" in err


def test_memory_exhausted_is_one_line(capsys):
    def run():
        raise MemoryError()

    code, err = _guarded_exit(run, capsys)
    assert code == EXIT_BAD_INPUT and len(err.splitlines()) == 1


def test_python_warnings_do_not_reach_the_terminal():
    code = ("import warnings, numpy as np; from pgflow_cli.cli.errors import guarded; "
            "guarded(lambda: (np.float64(0) / np.float64(0), warnings.warn('raw warning')))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                            env={k: v for k, v in os.environ.items() if k != "PGFLOW_DEBUG"})
    assert result.returncode == 0 and result.stderr == "", result.stderr
    shown = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                           env={**os.environ, "PGFLOW_DEBUG": "1"})
    assert "RuntimeWarning" in shown.stderr and "raw warning" in shown.stderr
