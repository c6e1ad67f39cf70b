"""The short fuzz run (issue 14): seeded mutants of everything pgflow reads keep the one-line contract.

``tests/fuzzing.py`` has the mutators and the judge; run as a script it is the long campaign whose figures
the README gives.  Here: 40 scenario mutants through ``pgflow check``, 25 damaged log folders through
``pgflow replay``, 30 sweep files loaded and planned, 2000 NatNet packets through the decoder, each run bounded in time and memory.  A failing
case names its seed index, so ``fuzzing.scenario_mutants(…)`` rebuilds it.
"""

from __future__ import annotations

import os

import pytest

import fuzzing

SEED = 14


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, monkeypatch_module):
    path = tmp_path_factory.mktemp("fuzz")
    monkeypatch_module.setenv("PGFLOW_CACHE_DIR", str(path / "cache"))
    return path


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as patch:
        yield patch


def _explain(campaign: fuzzing.Campaign) -> str:
    return "\n".join(f"{o.what}: {o.problem}: {o.stderr.strip()[-400:]}" for o in campaign.failures())


def test_the_judge_fails_what_breaks_the_contract():
    ok = fuzzing.Outcome("a", 2, 0.1, 1 << 20, "s.yaml:3: name: must not be empty\n")
    assert fuzzing.judge(ok, (0, 2)).passed
    cases = {"traceback": fuzzing.Outcome("b", 1, 0.1, 0, "Traceback (most recent call last):\n  ...\n"),
             "exit 2 with 3 lines on stderr": fuzzing.Outcome("c", 2, 0.1, 0, "w\nw\ns.yaml: bad\n"),
             "hang": fuzzing.Outcome("d", None, fuzzing.TIME_LIMIT_S + 1, 0, ""),
             "internal error": fuzzing.Outcome("e", 70, 0.1, 0, "pgflow: internal error ...\n"),
             "peak memory 2048 MiB": fuzzing.Outcome("f", 0, 0.1, 2 << 30, "")}
    for problem, outcome in cases.items():
        assert fuzzing.judge(outcome, (0, 2)).problem == problem


def test_the_forked_runner_kills_a_hang(tmp_path, monkeypatch):
    # the runner itself: a child that outlives the time limit is killed and counted as a hang
    monkeypatch.setattr(fuzzing, "TIME_LIMIT_S", 1.0)

    def hang(argv, prog_name):
        import time
        time.sleep(30)

    monkeypatch.setattr("pgflow_cli.cli.app", hang, raising=False)
    outcome = fuzzing.run_forked("hang", ["check", "x.yaml"], (0, 2), tmp_path)
    assert outcome.problem == "hang", outcome


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the fuzzer forks")
def test_scenario_mutants_keep_the_contract(workdir):
    campaign = fuzzing.fuzz_scenarios(40, SEED, workdir)
    assert len(campaign.outcomes) == 40
    assert {o.code for o in campaign.outcomes} >= {2}, "the mutants should mostly be refused"
    assert not campaign.failures(), _explain(campaign)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the fuzzer forks")
def test_damaged_log_folders_keep_the_contract(workdir):
    bases = fuzzing.base_folders(workdir / "bases", ("paper_s1_hexagon",))
    campaign = fuzzing.fuzz_logs(25, SEED, workdir, bases)
    assert len(campaign.outcomes) == 25
    assert not campaign.failures(), _explain(campaign)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="the fuzzer forks")
def test_sweep_file_mutants_keep_the_contract(workdir):
    import pgflow_cli.sweep.campaign  # noqa: F401 - imported before the children fork, as the script does

    campaign = fuzzing.fuzz_sweeps(30, SEED, workdir)
    assert len(campaign.outcomes) == 30
    assert not campaign.failures(), _explain(campaign)


def test_natnet_packet_mutants_raise_only_decode_errors():
    fine, problems = fuzzing.decode_packets(2000, SEED)
    assert not problems, problems[:10]
    assert fine == 4000
