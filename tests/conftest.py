"""Fixtures shared by the whole test suite."""

from __future__ import annotations

import os

import pytest


#: Under pytest-xdist (README: ``-n auto --dist loadgroup``) each test file is one group, run whole by one
#: worker (each network test file has 127.0.0.x addresses of its own, tests/test_suite_setup.py checks),
#: unless a test names a group of its own.  These groups are handed out first, in this order: the e2e
#: flights run on the wall clock (the twin's rehearsal about a minute, the others two together), the
#: shipped scenarios are the longest computation; started last, any would leave one worker finishing alone.
FIRST = ("loopback-twin", "test_fly_e2e.py", "test_faults_e2e.py", "test_sim_scenarios.py")


@pytest.hookimpl(optionalhook=True)        # a hook of pytest-xdist's: without it, never called
def pytest_xdist_auto_num_workers(config: pytest.Config) -> int | None:
    """``-n auto``: one worker per core the process may use, and one more, as the e2e flights mostly wait on
    the wall clock (on 2 cores 3 workers take about 2 minutes, 2 workers nearly 3); PYTEST_XDIST_AUTO_NUM_WORKERS
    still decides where set."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return cores + 1


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist, in the controller: keep the order of the groups as collected (xdist would sort
    them by their number of tests), one BLAS thread per process, and compile numba's kernels (or load them
    from its cache) once before the workers start: on a fresh install they would all compile at once and
    race to write the same cache files (beside pgflow_cli/flow/compiled.py); then each worker only loads them."""
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    config.option.loadscopereorder = False
    # a worker per core already: BLAS threads of each would only contend (OpenBLAS spins while it waits,
    # half again the CPU time for the same tests); the workers and the CLI runs they start inherit this
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    from pgflow_cli.flow.jit import compiled_kernels

    compiled_kernels()


@pytest.hookimpl(tryfirst=True)            # before xdist reads the groups (older releases do it in this hook)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A test without an xdist_group is in its file's group; under pytest-xdist FIRST's groups go first."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    if hasattr(config, "workerinput"):
        group = {item: item.get_closest_marker("xdist_group").args[0] for item in items}
        items.sort(key=lambda item: FIRST.index(group[item]) if group[item] in FIRST else len(FIRST))


@pytest.fixture(autouse=True, scope="session")
def _private_cache_dir(tmp_path_factory: pytest.TempPathFactory):
    """Point PGFLOW_CACHE_DIR at a temporary folder for the session, so tests never write to the home folder.

    Set in os.environ itself (not monkeypatch, which is function-scoped) so
    that CLI runs in subprocesses inherit it too; restored afterwards.  Under
    pytest-xdist each worker is its own session with its own temporary
    folder, so each gets a private cache of its own.
    """
    previous = os.environ.get("PGFLOW_CACHE_DIR")
    os.environ["PGFLOW_CACHE_DIR"] = str(tmp_path_factory.mktemp("pgflow-cache"))
    yield
    if previous is None:
        os.environ.pop("PGFLOW_CACHE_DIR", None)
    else:
        os.environ["PGFLOW_CACHE_DIR"] = previous


@pytest.fixture(scope="session")
def block_and_target_scenario():
    """Make the scenario of the MCAP and live-view tests under a folder: red flies past a block, blue follows the
    waypoint target star (stopped at 3.4 s): every kind of channel and an event within a few seconds."""
    from pgflow_cli.scenario import Scenario

    def make(base_dir):
        return Scenario.model_validate({
            "name": "viztest", "arena": {"bounds": [[-3, -3, 0], [3, 3, 2.5]]},
            "guidance": {"panel_size": 0.4},
            "buildings": [{"name": "block", "shape": "box", "size": [0.8, 0.8, 1.5], "center": [0, 0, 0]}],
            "drones": [{"name": "red", "start": [-1.6, 0.3, 1], "goals": [[1.6, 0.3, 1]]},
                       {"name": "blue", "start": [2, -2, 1], "follow": "star"}],
            "targets": [{"name": "star", "kind": "waypoints", "points": [[2, -2, 1], [1, -2, 1.2]], "speed": 0.3}],
            "base_dir": base_dir})

    return make
