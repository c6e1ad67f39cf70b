"""Exit codes, and the one way a command turns a refusal into a line on stderr.

A command never shows a traceback for input it refuses: the library raises
its own error (``ScenarioError``, ``LogError``, ``ArenaError``,
``PreflightRefused``, ``TelloError``, an ``OSError`` on a file or a socket),
and the command wraps the call in :func:`exit_on`, naming the errors it
expects there and the context the user needs (which file, which option).  :func:`fail` is the same
line for a refusal the command finds itself.
"""

from __future__ import annotations

import errno
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, NoReturn

import typer

EXIT_OK, EXIT_FLIGHT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
EXIT_INTERNAL = 70   # EX_SOFTWARE: a bug of ours, never an answer to the input
EXIT_INTERRUPTED = 130   # 128 + SIGINT, as shells report a Ctrl-C
DEBUG_VAR = "PGFLOW_DEBUG"
"""Set to 1 to see Python warnings and the traceback of an internal error."""


def reason(exc: BaseException) -> str:
    """What went wrong, in the user's words: an OS error's own text ("No such file or directory"), else the message."""
    return str(getattr(exc, "strerror", None) or exc)


def fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    """Print ``message`` as one line on stderr and exit with ``code``."""
    typer.echo(message, err=True)
    raise typer.Exit(code) from None


@contextmanager
def exit_on(errors: type[BaseException] | tuple[type[BaseException], ...], prefix: str = "", suffix: str = "",
            *, code: int = EXIT_BAD_INPUT,
            describe: Callable[[BaseException], str] = reason) -> Iterator[None]:
    """Turn ``errors`` raised in the block into ``prefix + describe(error) + suffix`` on stderr and exit ``code``.

    The exit of an inner :func:`exit_on` or :func:`fail` passes through, so the
    blocks nest: the inner one answers first, which lets a subclass (a
    ``ScenarioError`` is a ``ValueError``) get its own line.
    """
    try:
        yield
    except typer.Exit:
        raise
    except errors as exc:
        fail(f"{prefix}{describe(exc)}{suffix}", code)


def located(path: Path, exc: BaseException) -> str:
    """The error's line, prefixed with ``path`` unless it already starts with it."""
    text = reason(exc)
    return text if text.startswith(f"{path}") else f"{path}: {text}"


def _input_error(exc: BaseException) -> bool:
    """One of the library's refusals of an input (their lines name the file): the net under every command."""
    from pgflow_cli.geometry.solid import GeometryError
    from pgflow_cli.logs import LogError
    from pgflow_cli.reading import InputFileError
    from pgflow_cli.scenario.load import ScenarioError

    return isinstance(exc, (ScenarioError, LogError, GeometryError, InputFileError))


def _silence_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's own flush at exit finds nothing it cannot write."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def guarded(run: Callable[[], object]) -> NoReturn:
    """Run the app so that no input, and no full or closed stdout, ever ends in a traceback.

    The commands answer the errors they expect with their own context (:func:`exit_on`); this is the
    one place that answers what reaches the top: the library's input errors (one line, exit 2), stdout
    that cannot be written (a full disk: one line, exit 2; a closed pipe, as in ``| head``: quietly, as
    click itself answers it, with 1),
    memory exhausted (one line, exit 2), Ctrl-C (exit 130), and anything else (a bug: one line naming
    it, exit 70, the traceback with ``PGFLOW_DEBUG=1``).  Python warnings (numpy's RuntimeWarnings,
    trimesh's) are not shown unless ``PGFLOW_DEBUG=1``: the commands report what they mean.
    """
    import warnings

    debug = os.environ.get(DEBUG_VAR, "") not in ("", "0")
    if not debug:
        warnings.simplefilter("ignore")
    code: object = EXIT_OK
    try:
        run()
    except SystemExit as exc:
        code = exc.code
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        code = EXIT_INTERRUPTED
    except OSError as exc:
        if exc.errno == errno.EPIPE:
            _silence_stdout()
            code = EXIT_BAD_INPUT
        elif exc.errno == errno.ENOSPC or _input_error(exc):
            typer.echo(f"pgflow: cannot write the output: {reason(exc)}", err=True)
            _silence_stdout()
            code = EXIT_BAD_INPUT
        else:
            code = _internal(exc, debug)
    except MemoryError:
        typer.echo("pgflow: out of memory: the input asks for more than this machine has", err=True)
        code = EXIT_BAD_INPUT
    except Exception as exc:   # noqa: BLE001 - the last net: one line, never a traceback
        if _input_error(exc):
            typer.echo(reason(exc), err=True)
            code = EXIT_BAD_INPUT
        else:
            code = _internal(exc, debug)
    try:
        sys.stdout.flush()
    except OSError as exc:
        if exc.errno != errno.EPIPE:
            typer.echo(f"pgflow: cannot write the output: {reason(exc)}", err=True)
        _silence_stdout()
        code = EXIT_BAD_INPUT if code in (EXIT_OK, None) else code
    sys.exit(code)


def _internal(exc: BaseException, debug: bool) -> int:
    if debug:
        import traceback

        traceback.print_exception(exc)
    message = str(exc).splitlines()[0][:300] if str(exc) else ""
    typer.echo(f"pgflow: internal error, a bug in pgflow ({type(exc).__name__}: {message}); "
               f"{DEBUG_VAR}=1 shows where", err=True)
    return EXIT_INTERNAL
