"""Fixtures shared by the whole test suite."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(autouse=True, scope="session")
def _private_cache_dir(tmp_path_factory: pytest.TempPathFactory):
    """Point PGFLOW_CACHE_DIR at a temporary folder for the session, so tests never write to the home folder.

    Set in os.environ itself (not monkeypatch, which is function-scoped) so
    that CLI runs in subprocesses inherit it too; restored afterwards.
    """
    previous = os.environ.get("PGFLOW_CACHE_DIR")
    os.environ["PGFLOW_CACHE_DIR"] = str(tmp_path_factory.mktemp("pgflow-cache"))
    yield
    if previous is None:
        os.environ.pop("PGFLOW_CACHE_DIR", None)
    else:
        os.environ["PGFLOW_CACHE_DIR"] = previous
