"""A seeded fuzzer of everything pgflow reads: scenario files, sweep files, log folders, NatNet packets (issue 14).

Mutants are derived from the shipped scenarios, from log folders that ``pgflow sim`` writes of them, and
from the real Motive captures.  Each scenario or log-folder mutant runs the real command (``pgflow check``
or ``pgflow replay``) in a child forked from a parent that has already imported pgflow, so a run costs the
command's own work, not Python's start-up.  A run passes when it exits 0 (1 for a failed flight) or 2 with
exactly one line on stderr, in under :data:`TIME_LIMIT_S` and :data:`MEMORY_LIMIT_BYTES` of peak resident
memory (the parent's pages the child shares count too, so the bound is conservative); a traceback, an
internal error (exit 70), a signal, a second line of stderr (a warning flood), a hang or a memory blow-up
fails it.  NatNet packets are decoded in-process: they may raise only ``NatNetDecodeError``.

The short run is ``tests/test_fuzz.py`` (in CI); the long run is this file as a script::

    .venv/bin/python tests/fuzzing.py --scenarios 2000 --logs 500 --sweeps 500 --packets 20000 --workers 2
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import random
import resource
import shutil
import signal
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import yaml

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("*.yaml"))
NATNET = ROOT / "tests" / "fixtures" / "natnet"

TIME_LIMIT_S = 20.0
"""A run over this is a hang (the child is killed)."""
MEMORY_LIMIT_BYTES = 1 << 30
"""A run whose peak resident memory is over this fails."""
ADDRESS_SPACE_CAP = 6 << 30
"""The child's address space is capped here, so that a blow-up fails the run, not the machine."""

# Values that broke or might break a loader: the extremes of each type, the wrong types, the hostile texts.
HOSTILE_NUMBERS = [0, -1, 1e-300, -1e-300, 1e308, -1e308, 1e6, 1e-6, 10**30, -10**30, 3.5, 2**63, 0.001, 1000.0,
                   float("nan"), float("inf")]
HOSTILE_VALUES = [None, True, "", "x" * 5000, "\uD800", "a\x00b", "../../../etc/passwd", "1e3", [], {}, [[[[]]]],
                  {"a": {"b": {"c": 1}}}, "\t", "0.0.0.0", "255.255.255.255", "239.255.42.99", "::1"]
FACTORS = [0.0, 0.001, 0.01, 0.1, 0.5, 2.0, 10.0, 100.0, 1000.0, -1.0]


# ------------------------------------------------------------------ outcomes

@dataclass
class Outcome:
    """One run: what it was, how it ended, and whether that is within the contract."""

    what: str
    code: int | None          # exit status; None when killed by a signal or for the time limit
    wall_s: float
    peak_bytes: int
    stderr: str
    problem: str = ""         # empty: passed

    @property
    def passed(self) -> bool:
        return not self.problem


def judge(outcome: Outcome, allowed: tuple[int, ...]) -> Outcome:
    """Set ``outcome.problem`` unless the run kept the contract."""
    lines = outcome.stderr.splitlines()
    if outcome.code is None:
        outcome.problem = "hang" if outcome.wall_s >= TIME_LIMIT_S else "killed by a signal"
    elif "Traceback" in outcome.stderr:
        outcome.problem = "traceback"
    elif outcome.code == 70:
        outcome.problem = "internal error"
    elif outcome.code not in allowed:
        outcome.problem = f"exit {outcome.code}"
    elif outcome.code == 2 and len(lines) != 1:
        outcome.problem = f"exit 2 with {len(lines)} lines on stderr"
    elif outcome.peak_bytes > MEMORY_LIMIT_BYTES:
        outcome.problem = f"peak memory {outcome.peak_bytes / 2**20:.0f} MiB"
    return outcome


def run_forked(what: str, argv: list[str] | Callable[[], object], allowed: tuple[int, ...], workdir: Path) -> Outcome:
    """``pgflow ARGV`` (or a call) in a forked child under the CLI's net (stdout discarded, stderr kept), judged."""
    from pgflow_cli.cli import app
    from pgflow_cli.cli.errors import guarded

    call = argv if callable(argv) else (lambda: app(argv, prog_name="pgflow"))

    stderr_path = workdir / "stderr.txt"
    started = time.perf_counter()
    pid = os.fork()
    if pid == 0:   # the child: never returns
        code = 99
        try:
            resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE_CAP, ADDRESS_SPACE_CAP))
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            err = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.dup2(err, 2)
            sys.stdout = open(1, "w", closefd=False)
            sys.stderr = open(2, "w", closefd=False)
            os.chdir(workdir)
            try:
                guarded(call)
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            sys.stderr.flush()
        finally:
            os._exit(code)
    deadline = started + TIME_LIMIT_S
    while True:
        done, status, usage = os.wait4(pid, os.WNOHANG)
        if done:
            break
        if time.perf_counter() > deadline:
            os.kill(pid, signal.SIGKILL)
            _, status, usage = os.wait4(pid, 0)
            break
        time.sleep(0.01)
    wall = time.perf_counter() - started
    code = os.waitstatus_to_exitcode(status)
    stderr = stderr_path.read_text(errors="replace") if stderr_path.exists() else ""
    outcome = Outcome(what, code if code >= 0 else None, wall, usage.ru_maxrss * 1024, stderr[:4000])
    if wall > TIME_LIMIT_S:
        outcome.code = None
    return judge(outcome, allowed)


# ------------------------------------------------------------ data mutation

def _paths(node, prefix=()) -> Iterator[tuple]:
    """Every key path in a YAML/JSON tree, containers included."""
    yield prefix
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _paths(value, (*prefix, index))


def _get(node, path):
    for part in path:
        node = node[part]
    return node


def _set(node, path, value):
    if not path:
        return value
    _get(node, path[:-1])[path[-1]] = value
    return node


def mutate_data(data, rng: random.Random):
    """One structural mutation of a YAML/JSON tree (a copy)."""
    data = copy.deepcopy(data)
    path = rng.choice(list(_paths(data)))
    target = _get(data, path)
    kind = rng.randrange(9)
    if kind == 0 and isinstance(target, (int, float)) and not isinstance(target, bool):
        return _set(data, path, target * rng.choice(FACTORS))
    if kind == 1:
        return _set(data, path, rng.choice(HOSTILE_NUMBERS))
    if kind == 2:
        return _set(data, path, copy.deepcopy(rng.choice(HOSTILE_VALUES)))
    if kind == 3 and path:
        parent = _get(data, path[:-1])
        del parent[path[-1]]
        return data
    if kind == 4 and isinstance(target, list) and target:
        item = rng.choice(target)
        target.extend(copy.deepcopy(item) for _ in range(rng.choice([1, 10, 300, 3000])))
        return data
    if kind == 5 and isinstance(target, dict):
        target[rng.choice(["extra", "sped", "name", "shape", "kind", "base_dir"])] = rng.choice(HOSTILE_NUMBERS)
        return data
    if kind == 6 and isinstance(target, list):
        return _set(data, path, target[: rng.randrange(len(target) + 1)])
    if kind == 7 and isinstance(target, dict) and "shape" in target:
        target["shape"] = rng.choice(["box", "prism", "cylinder", "gate", "torus", "tunnel", "mesh", "sphere"])
        return data
    return _set(data, path, rng.choice(HOSTILE_NUMBERS + HOSTILE_VALUES))


def mutate_text(text: str, rng: random.Random) -> str:
    """One textual mutation of a file: cut, spliced bytes, tabs, an alias bomb, deep nesting, a long line."""
    kind = rng.randrange(8)
    at = rng.randrange(len(text) + 1)
    if kind == 0:
        return text[:at]
    if kind == 1:
        return text[:at] + "".join(chr(rng.randrange(0, 0x110000)) for _ in range(rng.randrange(1, 8))) + text[at:]
    if kind == 2:
        return text[:at] + "\t" + text[at:]
    if kind == 3:
        lines = ["bomb:", "  a0: &a0 [x]"] + [f"  a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 10)]
        return text + "\n".join(lines) + "\n"
    if kind == 4:
        depth = rng.choice([63, 65, 1000, 50_000])
        return text + "deep: " + "[" * depth + "]" * depth + "\n"
    if kind == 5:
        return text + "extra: &r [*r]\n"
    if kind == 6:
        return text.replace(":", ": " + "9" * rng.choice([400, 5000]), 1)
    return text[:at] + text[at:][::-1]


def _dump(data) -> str:
    return yaml.safe_dump(data, sort_keys=False, allow_unicode=True, width=1_000_000)


def scenario_mutants(count: int, seed: int) -> Iterator[tuple[str, str]]:
    """``count`` (name, text) mutants of the shipped scenarios, 1 to 3 mutations each."""
    rng = random.Random(seed)
    bases = [(path.stem, yaml.safe_load(path.read_text())) for path in SCENARIOS]
    for i in range(count):
        stem, data = rng.choice(bases)
        for _ in range(rng.randint(1, 3)):
            data = mutate_data(data, rng) if rng.random() < 0.75 else data
        text = _dump(data) if isinstance(data, (dict, list)) else str(data)
        if rng.random() < 0.25:
            text = mutate_text(text, rng)
        yield f"scenario {i} ({stem})", text


# ---------------------------------------------------------- log folder damage

def _zip_bomb(path: Path) -> None:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("vertices_0.npy", "w", force_zip64=True) as member:
            zeros = bytes(1 << 20)
            for _ in range(300):
                member.write(zeros)


def damage_folder(folder: Path, rng: random.Random, bomb: Path) -> str:
    """Damage one file of a copied log folder; says what was done."""
    import numpy as np

    name = rng.choice(["meta.json", "log.csv", "log.csv", "events.csv", "meshes.npz", "scenario.yaml", "ticks.csv"])
    path = folder / name
    kind = rng.randrange(6)
    if not path.is_file() or path.is_symlink():   # damaged already (a FIFO, a link to /dev/zero): leave it
        return f"{name}: as it was"
    if kind == 0:
        path.unlink(missing_ok=True)
        if rng.random() < 0.5 and hasattr(os, "mkfifo"):
            os.mkfifo(path)
            return f"{name}: a FIFO"
        if rng.random() < 0.5:
            path.symlink_to("/dev/zero")
            return f"{name}: /dev/zero"
        return f"{name}: deleted"
    raw = path.read_bytes()
    if kind == 1:
        path.write_bytes(raw[: rng.randrange(len(raw) + 1)])
        return f"{name}: cut"
    if kind == 2:
        at = rng.randrange(len(raw) + 1)
        path.write_bytes(raw[:at] + os.urandom(rng.randrange(1, 64)) + raw[at:])
        return f"{name}: bytes spliced"
    if name == "meta.json" and kind in (3, 4):
        try:
            meta = json.loads(raw)
        except (ValueError, RecursionError):
            meta = {}
        meta = mutate_data(meta, rng)
        path.write_text(json.dumps(meta, allow_nan=True) if kind == 3 else "[" * 50_000 + "]" * 50_000)
        return f"{name}: mutated"
    if name == "scenario.yaml" and kind in (3, 4):
        try:
            data = yaml.safe_load(raw.decode("utf-8", "replace")) or {}
        except (yaml.YAMLError, RecursionError):
            data = {}
        path.write_text(_dump(mutate_data(data, rng)) if kind == 3 else mutate_text(raw.decode(), rng))
        return f"{name}: mutated"
    if name == "meshes.npz" and kind in (3, 4, 5):
        if kind == 3:
            shutil.copy(bomb, path)
            return f"{name}: zip bomb"
        vertices = rng.choice([np.zeros((3, 3)), np.full((3, 3), np.nan), np.zeros((3, 2)), np.zeros((0, 3)),
                               np.zeros((4, 3), dtype=np.int8)])
        faces = rng.choice([np.array([[0, 1, 2]]), np.array([[0, 1, 9]]), np.array([[-1, 0, 1]]),
                            np.zeros((0, 3), dtype=int), np.array([[0.5, 1, 2]]), np.array([[2**62, 0, 1]])])
        np.savez(path, names=np.array(["x"]), vertices_0=vertices, faces_0=faces)
        return f"{name}: arrays replaced"
    if name.endswith(".csv"):
        lines = raw.decode("utf-8", "replace").split("\n")
        if len(lines) > 2:
            k = rng.randrange(1, len(lines))
            fields = lines[k].split(",")
            j = rng.randrange(len(fields))
            fields[j] = str(rng.choice(["nan", "inf", "-1", "1" + "0" * 30, "9" * 5000, "", "\x00", "red;blue",
                                        '"', "1e309"]))
            lines[k] = ",".join(fields)
            if rng.random() < 0.3:
                lines.insert(rng.randrange(1, len(lines)), lines[k])
        path.write_text("\n".join(lines))
        return f"{name}: a field replaced"
    path.write_bytes(raw[::-1])
    return f"{name}: reversed"


def base_folders(out: Path, stems: tuple[str, ...] = ("paper_s1_hexagon", "paper_s2_gate",
                                                      "paper_s4_moving_target")) -> list[Path]:
    """A short ``pgflow sim`` log folder of each shipped scenario named (made once; the solver cache warms too)."""
    from typer.testing import CliRunner

    from pgflow_cli.cli import app

    folders = []
    for stem in stems:
        result = CliRunner().invoke(app, ["sim", str(ROOT / "scenarios" / f"{stem}.yaml"), "--duration", "4",
                                          "--out", str(out / stem)])
        if result.exit_code not in (0, 1):
            raise RuntimeError(f"sim {stem}: {result.output}")
        folders.extend((out / stem).iterdir())
    return folders


# ---------------------------------------------------------------- NatNet

def packet_mutants(count: int, seed: int) -> Iterator[bytes]:
    """``count`` mutants of the real Motive packets: bit flips, cuts, splices, counts set huge."""
    rng = random.Random(seed)
    packets = [path.read_bytes() for path in sorted((NATNET / "v3-motive-2.1").glob("*.bin"))]
    for _ in range(count):
        data = bytearray(rng.choice(packets))
        for _ in range(rng.randint(1, 4)):
            kind = rng.randrange(4)
            if kind == 0 and data:
                data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            elif kind == 1:
                data = data[: rng.randrange(len(data) + 1)]
            elif kind == 2 and len(data) >= 8:
                at = rng.randrange(4, len(data) - 3)
                data[at:at + 4] = rng.choice([b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80", b"\xff\xff\xff\xff"])
            else:
                at = rng.randrange(len(data) + 1)
                data[at:at] = os.urandom(rng.randrange(1, 32))
        yield bytes(data)


def decode_packets(count: int, seed: int) -> tuple[int, list[str]]:
    """Decode ``count`` mutants as NatNet 3.0 and 4.1; (decoded or refused, problems: any other exception)."""
    from pgflow_cli.natnet import NatNetDecodeError, decode_message

    problems = []
    fine = 0
    for i, packet in enumerate(packet_mutants(count, seed)):
        for version in ((3, 0), (4, 1)):
            try:
                decode_message(packet, version)
            except NatNetDecodeError:
                pass
            except Exception as exc:   # noqa: BLE001 - what the fuzzer is looking for
                problems.append(f"packet {i} as {version}: {type(exc).__name__}: {exc}")
                continue
            fine += 1
    return fine, problems


# ------------------------------------------------------------------ campaigns

@dataclass
class Campaign:
    """The outcomes of one fuzz run, and its figures."""

    outcomes: list[Outcome] = field(default_factory=list)

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if not o.passed]

    def summary(self, label: str) -> str:
        if not self.outcomes:
            return f"{label}: none"
        codes: dict[int | None, int] = {}
        for outcome in self.outcomes:
            codes[outcome.code] = codes.get(outcome.code, 0) + 1
        walls = sorted(o.wall_s for o in self.outcomes)
        peaks = sorted(o.peak_bytes for o in self.outcomes)
        shown = ", ".join(f"exit {code}: {n}" for code, n in sorted(codes.items(), key=lambda kv: str(kv[0])))
        return (f"{label}: {len(self.outcomes)} runs ({shown}); {len(self.failures())} failed; "
                f"wall median {walls[len(walls) // 2]:.2f} s, max {walls[-1]:.2f} s; "
                f"peak RSS median {peaks[len(peaks) // 2] / 2**20:.0f} MiB, max {peaks[-1] / 2**20:.0f} MiB")


def fuzz_scenarios(count: int, seed: int, workdir: Path, on_outcome: Callable[[Outcome], None] = lambda o: None,
                   start: int = 0, step: int = 1) -> Campaign:
    campaign = Campaign()
    for index, (name, text) in enumerate(scenario_mutants(count, seed)):
        if index % step != start:
            continue
        case = workdir / f"s{index}"
        case.mkdir()
        (case / "s.yaml").write_text(text, encoding="utf-8", errors="surrogatepass")
        outcome = run_forked(name, ["check", "s.yaml"], (0, 2), case)
        campaign.outcomes.append(outcome)
        on_outcome(outcome)
        if outcome.passed:
            shutil.rmtree(case, ignore_errors=True)
    return campaign


SWEEP = """\
scenario: scene.yaml
runs: 3
seed: 1
duration_s: 20
vary:
  guidance.speed: [0.3, 0.5]
  sim.noise_std_m: {uniform: [0, 0.02]}
  sim.mocap_latency_s: {choice: [0, 0.05]}
  drones[*].start: {jitter_m: 0.2}
"""


def sweep_mutants(count: int, seed: int) -> Iterator[tuple[str, str]]:
    """``count`` (name, text) mutants of a sweep file over the paper's first scenario, and of the family form."""
    rng = random.Random(seed)
    bases = [yaml.safe_load(SWEEP), {**yaml.safe_load(SWEEP), "scenario": None,
                                     "family": {"name": "fair", "buildings": [1, 7], "drones": [2, 8]}}]
    for i in range(count):
        data = rng.choice(bases)
        data = {k: v for k, v in data.items() if v is not None}
        for _ in range(rng.randint(1, 3)):
            data = mutate_data(data, rng)
        text = _dump(data) if isinstance(data, (dict, list)) else str(data)
        if rng.random() < 0.25:
            text = mutate_text(text, rng)
        yield f"sweep {i}", text


def _load_sweep(path: Path) -> None:
    """What ``pgflow sweep`` does with the file before it flies: load, check and plan every run."""
    from pgflow_cli.sweep.campaign import load_campaign

    load_campaign(path)


def fuzz_sweeps(count: int, seed: int, workdir: Path, on_outcome: Callable[[Outcome], None] = lambda o: None,
                start: int = 0, step: int = 1) -> Campaign:
    campaign = Campaign()
    for index, (name, text) in enumerate(sweep_mutants(count, seed)):
        if index % step != start:
            continue
        case = workdir / f"w{index}"
        case.mkdir()
        shutil.copy(ROOT / "scenarios" / "paper_s1_hexagon.yaml", case / "scene.yaml")
        (case / "sweep.yaml").write_text(text, encoding="utf-8", errors="surrogatepass")
        outcome = run_forked(name, lambda: _load_sweep(case / "sweep.yaml"), (0, 2), case)
        campaign.outcomes.append(outcome)
        on_outcome(outcome)
        if outcome.passed:
            shutil.rmtree(case, ignore_errors=True)
    return campaign


def fuzz_logs(count: int, seed: int, workdir: Path, bases: list[Path],
              on_outcome: Callable[[Outcome], None] = lambda o: None, start: int = 0, step: int = 1) -> Campaign:
    campaign = Campaign()
    rng = random.Random(seed)
    bomb = workdir / "bomb.npz"
    if not bomb.exists():
        _zip_bomb(bomb)
    for index in range(count):
        base = rng.choice(bases)
        damages = [rng.random() for _ in range(3)]
        if index % step != start:
            continue
        case = workdir / f"l{index}"
        folder = case / base.name
        shutil.copytree(base, folder, symlinks=True)
        local = random.Random(seed * 1_000_003 + index)
        done = [damage_folder(folder, local, bomb) for _ in range(1 + (damages[0] < 0.3))]
        options = ["--resimulate"] if damages[1] < 0.15 else (["--plot", "p.png"] if damages[2] < 0.05 else [])
        outcome = run_forked(f"log {index} ({base.name}: {'; '.join(done)})", ["replay", str(folder), *options],
                             (0, 2), case)
        campaign.outcomes.append(outcome)
        on_outcome(outcome)
        if outcome.passed:
            shutil.rmtree(case, ignore_errors=True)
    return campaign


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", type=int, default=2000)
    parser.add_argument("--logs", type=int, default=500)
    parser.add_argument("--packets", type=int, default=20000)
    parser.add_argument("--sweeps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=14)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--keep", type=Path, default=None, help="keep failing cases here")
    args = parser.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    workdir = Path(tempfile.mkdtemp(prefix="pgflow-fuzz-")) if args.keep is None else args.keep
    os.environ["PGFLOW_CACHE_DIR"] = str(workdir / "cache")
    import pgflow_cli.cli  # noqa: F401 - imported once, before the children fork
    import pgflow_cli.scenario  # noqa: F401
    import pgflow_cli.geometry  # noqa: F401
    import pgflow_cli.report  # noqa: F401
    import pgflow_cli.sweep.campaign  # noqa: F401 - dask takes seconds to import on a loaded machine

    started = time.perf_counter()
    bases = base_folders(workdir / "bases")
    fine, problems = decode_packets(args.packets, args.seed)
    print(f"natnet: {args.packets} packets x 2 versions: {fine} decoded or refused, {len(problems)} other exceptions",
          flush=True)
    for problem in problems[:20]:
        print("  ", problem)

    def report(outcome: Outcome) -> None:
        if not outcome.passed:
            print(f"FAIL {outcome.what}: {outcome.problem}: {outcome.stderr.strip()[-300:]}", flush=True)

    children = []
    for worker in range(args.workers):
        pid = os.fork()
        if pid == 0:
            try:
                part = workdir / f"w{worker}"
                part.mkdir(exist_ok=True)
                scen = fuzz_scenarios(args.scenarios, args.seed, part, report, worker, args.workers)
                logs = fuzz_logs(args.logs, args.seed, part, bases, report, worker, args.workers)
                sweeps = fuzz_sweeps(args.sweeps, args.seed, part, report, worker, args.workers)
                (part / "outcomes.json").write_text(json.dumps(
                    {"scenarios": [o.__dict__ for o in scen.outcomes], "logs": [o.__dict__ for o in logs.outcomes],
                     "sweeps": [o.__dict__ for o in sweeps.outcomes]}))
            except BaseException:
                import traceback

                traceback.print_exc()   # the fuzzer's own failure: say so, not silently lose the worker
                os._exit(3)
            finally:
                os._exit(0)
        children.append(pid)
    for pid in children:
        os.waitpid(pid, 0)
    scen, logs, sweeps = Campaign(), Campaign(), Campaign()
    for worker in range(args.workers):
        data = json.loads((workdir / f"w{worker}" / "outcomes.json").read_text())
        scen.outcomes += [Outcome(**o) for o in data["scenarios"]]
        logs.outcomes += [Outcome(**o) for o in data["logs"]]
        sweeps.outcomes += [Outcome(**o) for o in data["sweeps"]]
    print(scen.summary("pgflow check on scenario mutants"))
    print(logs.summary("pgflow replay on damaged log folders"))
    print(sweeps.summary("sweep files loaded and planned"))
    print(f"total {time.perf_counter() - started:.0f} s, {args.workers} workers; cases kept in {workdir}")
    sys.exit(1 if scen.failures() or logs.failures() or sweeps.failures() or problems else 0)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
