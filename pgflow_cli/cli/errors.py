"""Exit codes, and the one way a command turns a refusal into a line on stderr.

A command never shows a traceback for input it refuses: the library raises
its own error (``ScenarioError``, ``LogError``, ``ArenaError``,
``PreflightRefused``, ``TelloError``, an ``OSError`` on a file or a socket),
and the command wraps the call in :func:`exit_on`, naming the errors it
expects there and the context the user needs (which file, which option).  :func:`fail` is the same
line for a refusal the command finds itself.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Iterator, NoReturn

import typer

EXIT_OK, EXIT_FLIGHT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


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
