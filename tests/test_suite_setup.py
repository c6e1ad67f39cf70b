"""How the suite runs: CI runs the README's test command, that command runs the files in parallel
(pytest-xdist, a file's tests on one worker, see conftest.py), and so no two test files may share a
loopback address."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: loopback hosts named as f-strings: 127.0.0.{base + i} for the e2e blocks, 127.0.0.{67 + k} for k < 3
BLOCKS = re.compile(r"iter\(range\((\d+), (\d+), \d+\)\)")
OFFSETS = re.compile(r"127\.0\.0\.\{(\d+) \+ k\}.*\n.*for k in range\((\d+)\)")


def readme_test_command() -> str:
    after = (ROOT / "README.md").read_text().split("and to run the tests", 1)[1]
    return re.search(r"```bash\n(.+)\n```", after).group(1)


def loopback_hosts(path: Path) -> set[int]:
    """The last bytes of the 127.0.0.x addresses a file names (127.0.0.1 left out: tests bind it to ephemeral
    ports only); ValueError for an address made at run time in a way not recognised here."""
    text = path.read_text()
    hosts = {int(h) for h in re.findall(r"127\.0\.0\.(\d{1,3})\b", text)} - {1}
    made = set(re.findall(r"127\.0\.0\.\{(\w+)", text))      # what a run-time address starts from
    for start, stop in BLOCKS.findall(text):
        hosts |= set(range(int(start), int(stop)))
        made.discard("base")
    for start, count in OFFSETS.findall(text):
        hosts |= set(range(int(start), int(start) + int(count)))
        made.discard(start)
    if made:
        raise ValueError(f"{path.name}: 127.0.0.x addresses made from {sorted(made)}, which this test cannot follow")
    return hosts


def test_ci_runs_exactly_the_readme_test_command():
    lines = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert lines[-1] == readme_test_command()


def test_the_readme_command_runs_whole_files_on_xdist_workers_from_the_test_extra():
    command = readme_test_command().split()
    assert command[:4] == [".venv/bin/python", "-m", "pytest", "-q"]
    assert "-n" in command and command[command.index("--dist") + 1] == "loadgroup"
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]["test"]
    assert [r for r in extra if re.match(r"pytest-xdist\b", r)]


def test_the_suite_still_runs_without_pytest_xdist():
    # a venv installed before xdist joined the test extra, or `-p no:xdist`: conftest's xdist hooks stay optional
    done = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:xdist", "-p", "no:cacheprovider", "-q",
                           "tests/test_logs.py"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_a_group_of_tests_never_spans_two_files_and_only_the_twin_rehearsal_leaves_its_file(request):
    groups: dict[str, set[str]] = {}
    for item in request.session.items:
        groups.setdefault(item.get_closest_marker("xdist_group").args[0], set()).add(item.path.name)
    assert {group: files for group, files in groups.items() if len(files) > 1} == {}
    elsewhere = {group: min(files) for group, files in groups.items() if {group} != files}
    assert elsewhere in ({}, {"loopback-twin": "test_fly_e2e.py"})       # {} when run without that file


def test_no_two_test_files_share_a_loopback_address():
    here = Path(__file__).name                    # this file names addresses only as examples
    users = {path.name: loopback_hosts(path) for path in sorted((ROOT / "tests").glob("*.py")) if path.name != here}
    users["the loopback twin"] = loopback_hosts(ROOT / "scenarios" / "paper_s1_hexagon_loopback.yaml")
    assert users["test_fly_e2e.py"] >= set(range(150, 250)) and users["test_tello.py"] >= {67, 68, 69}
    shared = {(a, b): sorted(users[a] & users[b]) for a in users for b in users if a < b and users[a] & users[b]}
    assert shared == {}


def test_an_address_made_in_an_unknown_way_is_not_let_through(tmp_path):
    odd = tmp_path / "test_odd.py"
    odd.write_text('HOST = f"127.0.0.{40 + worker}"\n')
    with pytest.raises(ValueError, match=r"test_odd.py: .* made from \['40'\]"):
        loopback_hosts(odd)
