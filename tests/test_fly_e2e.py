"""`pgflow fly` end to end against a virtual arena, over real UDP on 127.0.0.x only.

The arena (Motive-like NatNet server + fake Tellos) runs in the test process
(:class:`VirtualArena`) or as `pgflow arena`; `pgflow fly` always runs as a
subprocess of the real CLI (real djitellopy, our NatNet client, the shared loop
paced to the wall clock).  Flights are short variants of the paper's scenario 1
(a hexagonal building, two drones crossing past it) written into tmp_path
with fast fake take-offs and landings; one test flies the shipped loopback
twin itself (head-on at the building, out and back).  Verdicts come from exit
codes, the flight log, and what the fakes saw.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.arena import ArenaFaults, Glitch, MocapDrop, Push, VirtualArena
from pgflow_cli.cli import app
from pgflow_cli.logs import read_events, read_log
from pgflow_cli.loop import State
from pgflow_cli.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
TWIN = ROOT / "scenarios" / "paper_s1_hexagon_loopback.yaml"
TAKEOFF_S = 0.3          # fake take-off climb (a real Tello takes ~2 s)
FLY_TIMEOUT_S = 90       # a hung subprocess fails the test instead of the suite
_next_block = iter(range(150, 250, 5))


def addresses() -> dict[str, str]:
    """Fresh loopback addresses for one test: mocap server, mocap local, two Tellos."""
    base = next(_next_block)
    return {"server": f"127.0.0.{base}", "local": f"127.0.0.{base + 1}",
            "red": f"127.0.0.{base + 2}", "blue": f"127.0.0.{base + 3}"}


def free_port(address: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((address, 0))
        return probe.getsockname()[1]


def rehearsal_scenario(path: Path, name: str, ips: dict[str, str], red: str, blue: str, *,
                       fly: str, buildings: tuple[str, ...] = (), stream: str = "multicast: false") -> Path:
    """Write ``path``: a two-drone loopback rehearsal at ``ips`` (server, local, red, blue) in a 6 x 6 m arena.

    red, blue : each drone's ``start: ..., goals: ...``; fly : the fly block after its 0.5 s of
    pre-flight mocap; buildings : their YAML flow mappings; stream : the mocap's multicast settings.
    """
    drones = "\n".join(f"  - {{name: {drone}, {where}, rigid_body: {body},\n"
                        f"     tello: {{ip: {ips[drone]}, command_timeout_s: 0.3}}}}"
                        for body, (drone, where) in enumerate((("red", red), ("blue", blue)), start=1))
    placed = "".join(f"\n  - {building}" for building in buildings)
    path.write_text(f"""
name: {name}
arena:
  bounds: [[-3, -3, 0], [3, 3, 2.5]]
  mocap: {{server: {ips['server']}, local: {ips['local']}, {stream}, up_axis: y}}
guidance: {{rate_hz: 40, speed: 0.8, arrival_radius: 0.15, panel_size: 0.25, ground: true}}
sim: {{land_speed_mps: 2.0}}
fly: {{preflight_mocap_s: 0.5, {fly}}}
{"buildings:" + placed if buildings else ""}
drones:
{drones}
""")
    return path


def short_scenario(tmp_path: Path, ips: dict[str, str], *, multicast: bool = False,
                   round_trip: bool = False, fly: str = "") -> Path:
    """Paper scenario 1 in miniature: two drones crossing 3 m (not 8) past a hexagonal building.

    Red flies east along y = 1, 0.9 m south of a 0.3 m hexagon; blue flies west along y = -1.
    (The head-on meeting at the building is the shipped twin's test.)  Multicast goes to
    Motive's default group on a data port of its own, so no other stream reaches it.
    """
    stream = f"multicast: true, data_port: {free_port(ips['local'])}" if multicast else "multicast: false"
    red_goals = "[[1.5, 1, 1], [-1.5, 1, 1]]" if round_trip else "[[1.5, 1, 1]]"
    blue_goals = "[[-1.5, -1, 1], [1.5, -1, 1]]" if round_trip else "[[-1.5, -1, 1]]"
    return rehearsal_scenario(tmp_path / "short.yaml", "short-hexagon", ips, f"start: [-1.5, 1, 1], goals: {red_goals}",
                              f"start: [1.5, -1, 1], goals: {blue_goals}", stream=stream,
                              fly="lost_landing_s: 1.0, duration_s: 40" + (", " + fly if fly else ""),
                              buildings=("{name: hex, shape: prism, sides: 6, radius: 0.3, height: 1.4, "
                                         "center: [0, 2.2, 0]}",))


def pgflow(*args: str) -> list[str]:
    return [sys.executable, "-m", "pgflow_cli", *args]


def fly(scenario: Path, out: Path, *extra: str, timeout_s: float = FLY_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run(pgflow("fly", str(scenario), "--yes", "--out", str(out), *extra), capture_output=True,
                          text=True, timeout=timeout_s, cwd=ROOT)


def only_log(out: Path) -> Path:
    folders = [p for p in out.iterdir() if p.is_dir()]
    assert len(folders) == 1, folders
    return folders[0]


def replay_exit(folder: Path) -> int:
    return subprocess.run(pgflow("replay", str(folder / "log.csv")), capture_output=True, text=True,
                          timeout=60, cwd=ROOT).returncode


def wait_until(condition, timeout_s: float, poll_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll_s)
    return condition()


def state_codes(flight, name: str) -> np.ndarray:
    return flight.states[:, flight.setup.names.index(name)]


def summary(folder: Path) -> dict:
    return json.loads((folder / "flight.json").read_text())


def report_numbers(label: str, folder: Path, wall_s: float) -> None:
    """Print the measured numbers (pytest -s shows them; they are not asserted)."""
    s = summary(folder)
    print(f"\n[{label}] wall {wall_s:.1f} s, loop {s['loop_rate_hz']} Hz, {s['ticks']} ticks, "
          f"{s['overruns']} overruns (worst {s['late_max_ms']} ms), rc {s['rc_rate_hz']} Hz, "
          f"mocap {s['mocap_rate_hz_mean']} Hz, take-off {s['takeoff_s']} s")


# ------------------------------------------------------------------- success

@pytest.mark.xdist_group("loopback-twin")   # the twin's own addresses: under xdist it flies beside the others
def test_shipped_twin_full_rehearsal_arena_cli_and_fly_cli(tmp_path):
    """`pgflow arena twin` + `pgflow fly twin --yes`: both drones fly out and back and land; the log replays."""
    scenario = load_scenario(TWIN)
    # PYTHONFAULTHANDLER: should the arena not stop on SIGINT, SIGABRT makes it print every thread's stack
    arena = subprocess.Popen(pgflow("arena", str(TWIN), "--takeoff-s", str(TAKEOFF_S), "--duration", "150"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                             env={**os.environ, "PYTHONFAULTHANDLER": "1"})
    lines: queue.Queue[str] = queue.Queue()
    errors: list[str] = []       # drained as it comes: a full stderr pipe would block the arena's writers
    readers = [threading.Thread(target=lambda: [lines.put(line) for line in arena.stdout], daemon=True),
               threading.Thread(target=lambda: errors.extend(arena.stderr), daemon=True)]
    for reader in readers:
        reader.start()
    try:
        seen = []
        while not any("pgflow fly" in line for line in seen):
            seen.append(lines.get(timeout=30))          # the arena says how to fly once it is up
        assert f"pgflow fly {TWIN} --yes" in seen[-1], seen
        started = time.monotonic()
        flown = fly(TWIN, tmp_path, timeout_s=150)
        wall_s = time.monotonic() - started
        # fly counts a drone landed 0.1 m above the floor; the fakes touch down a moment later
        touched = {f"{d.name}: landing -> landed" for d in scenario.drones}
        deadline = time.monotonic() + 5.0
        while touched - {t for t in touched if any(t in line for line in seen)} and time.monotonic() < deadline:
            try:
                seen.append(lines.get(timeout=0.1))
            except queue.Empty:
                pass
    finally:
        arena.send_signal(signal.SIGINT)
        try:
            arena.wait(timeout=60)   # alone it stops in 0.2 s; a loaded 2-core CI once took over 20 s
        except subprocess.TimeoutExpired:
            arena.send_signal(signal.SIGABRT)
            arena.wait(timeout=10)
            for reader in readers:
                reader.join(timeout=5)
            pytest.fail("the arena did not stop within 60 s of SIGINT; its threads:\n" + "".join(errors)[-6000:])
        for reader in readers:
            reader.join(timeout=5)
    arena_out = "".join(seen) + "".join(lines.queue)
    arena_err = "".join(errors)
    assert flown.returncode == 0, flown.stdout + flown.stderr
    folder = only_log(tmp_path)
    flight = read_log(folder)
    assert flight.setup.source == "fly" and flight.warnings == ()
    for i, drone in enumerate(scenario.drones):
        assert flight.goal_index[-1, i] == len(drone.goals) == 2
        assert flight.states[-1, i] == State.LANDED
    assert "flight OK" in flown.stdout
    assert replay_exit(folder) == 0
    assert arena.returncode == 0, arena_err
    assert "red: landing -> landed" in arena_out and "blue: landing -> landed" in arena_out
    assert "arena closed: red landed, blue landed" in arena_out
    report_numbers("twin", folder, wall_s)


def test_short_round_trip_in_natnet_41_completes_and_replays(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips, round_trip=True)
    with VirtualArena(load_scenario(path), natnet_version=(4, 1), takeoff_s=TAKEOFF_S, yaw_deg=120.0) as arena:
        started = time.monotonic()
        flown = fly(path, tmp_path / "logs")
        wall_s = time.monotonic() - started
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert flown.returncode == 0, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    assert np.all(flight.goal_index[-1] == 2) and np.all(flight.states[-1] == State.LANDED)
    for name in ("red", "blue"):
        assert received[name]["takeoff"] == 1 and received[name]["land"] == 1
        assert received[name]["rc"] == summary(folder)["rc_packets"][name] > 100
    kinds = [e.kind for e in read_events(folder)]
    assert kinds[0] == "takeoff" and kinds.count("goal_reached") == 4 and kinds.count("landed") == 2
    assert not {"mocap_stale", "geofence_hold", "land_all"} & set(kinds)
    # off a terminal, fly's live view is one line per event on stderr, as the events happen
    said = [line.split("] ", 1)[1] for line in flown.stderr.splitlines() if line.startswith("[")]
    assert said[0].startswith("red, blue: take-off: airborne after ")
    for name in ("red", "blue"):
        mine = [line for line in said if line.startswith(f"{name}: ")]
        assert mine == [f"{name}: goal reached: goal 1/2", f"{name}: goal reached: goal 2/2",
                        f"{name}: landing: mission complete", mine[-1]], said
        assert mine[-1].startswith(f"{name}: landed: z = ")
    assert replay_exit(folder) == 0
    report_numbers("short round trip", folder, wall_s)


def loopback_multicast_works(ips: dict[str, str]) -> bool:
    """Does a datagram multicast out of the server address reach a member joined on the local address?"""
    group, port = "239.255.42.99", free_port(ips["local"])
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as member, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            member.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            member.bind((group, port))
            member.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                              socket.inet_aton(group) + socket.inet_aton(ips["local"]))
            member.settimeout(0.5)
            sender.bind((ips["server"], 0))
            sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(ips["server"]))
            sender.sendto(b"probe", (group, port))
            member.recvfrom(16)
    except OSError:
        return False
    return True


def test_dry_run_on_a_multicast_stream_flies_nothing(tmp_path):
    ips = addresses()
    if not loopback_multicast_works(ips):
        pytest.skip("multicast on the loopback interface does not work on this machine")
    path = short_scenario(tmp_path, ips, multicast=True)
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S) as arena:
        flown = fly(path, tmp_path / "logs", "--dry-run", "--duration", "1")
        received = {name: fake.received() for name, fake in arena.fakes.items()}
        modes = arena.modes()
    assert flown.returncode == 0, flown.stdout + flown.stderr
    assert modes == {"red": "landed", "blue": "landed"}
    assert all("takeoff" not in r and "rc" not in r and "land" not in r for r in received.values()), received
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    assert flight.setup.source == "fly-dry-run" and len(flight.t) >= 40
    assert "land_all" in [e.kind for e in read_events(folder)]
    assert "dry run complete" in flown.stdout


# -------------------------------------------------------------------- faults

def test_mocap_drop_holds_then_lands_that_drone_and_the_other_finishes(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    faults = ArenaFaults(mocap_drops=(MocapDrop("red", 1.0),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert flown.returncode == 1, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    red = state_codes(flight, "red")
    holding = np.flatnonzero(red == State.HOLDING)
    landing = np.flatnonzero(red == State.LANDING)
    assert len(holding) and len(landing) and holding[0] < holding[-1] < landing[0]
    assert np.all(red[landing[0]:] == State.LANDING)       # never seen down: its mocap is gone
    # the staging follows the logged mocap age: hold once older than 0.2 s, land once older than 1 s
    age = flight.ages[:, 0]
    assert age[holding[0] - 1] <= 0.2 < age[holding[0]]
    assert np.all((age[holding] > 0.2) & (age[holding] <= 1.0))
    assert age[landing[0] - 1] <= 1.0 < age[landing[0]]
    assert flight.goal_index[-1, 0] == 0
    blue = state_codes(flight, "blue")
    assert flight.goal_index[-1, 1] == 1 and blue[-1] == State.LANDED
    red_events = [e.kind for e in read_events(folder) if e.drones == ("red",)]
    assert red_events[:2] == ["mocap_stale", "mocap_lost"]
    assert received["red"]["land"] == 1 and received["blue"]["land"] == 1
    assert "flight FAILED" in flown.stdout and "not finished: red" in flown.stdout


def test_silent_tello_refuses_preflight_and_nothing_takes_off(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=ArenaFaults(silent=frozenset({"blue"}))) \
            as arena:
        flown = fly(path, tmp_path / "logs")
        time.sleep(0.2)
        received = {name: fake.received() for name, fake in arena.fakes.items()}
        modes = arena.modes()
    assert flown.returncode == 2, flown.stdout + flown.stderr
    lines = flown.stderr.strip().splitlines()
    assert lines[-1] == (f"{path}: pre-flight refused: blue: Tello 'command': "
                         f"no reply from {ips['blue']} after 6 x 0.3 s")   # FleetTiming.tries
    assert "Traceback" not in flown.stderr
    assert modes == {"red": "landed", "blue": "landed"}
    assert received["blue"] == {}                         # it heard nothing (powered off)
    assert "takeoff" not in received["red"] and received["red"]["command"] >= 1
    assert list((tmp_path / "logs").iterdir()) == []        # no flight, no log folder


def test_not_confirmed_takes_nothing_off(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S) as arena:
        asked = subprocess.run(pgflow("fly", str(path), "--out", str(tmp_path / "logs")), input="n\n",
                               capture_output=True, text=True, timeout=FLY_TIMEOUT_S, cwd=ROOT)
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert asked.returncode == 2
    assert "Take off 2 drones?" in asked.stdout and "flight plan: short-hexagon" in asked.stdout
    assert asked.stderr.strip().splitlines()[-1] == "not confirmed: nothing took off"
    assert all("takeoff" not in r for r in received.values())
    assert received["red"]["battery?"] == 1 and received["blue"]["battery?"] == 1


def start_fly(path: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(pgflow("fly", str(path), "--yes", "--out", str(out)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)


def test_sigint_mid_flight_lands_every_drone(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S) as arena:
        process = start_fly(path, tmp_path / "logs")
        try:
            assert wait_until(lambda: set(arena.modes().values()) == {"flying"}, 30.0), arena.modes()
            time.sleep(1.0)
            moving = {name: fake.velocity() for name, fake in arena.fakes.items()}
            process.send_signal(signal.SIGINT)
            landing = wait_until(lambda: set(arena.modes().values()) <= {"landing", "landed"}, 2.0)
            out, err = process.communicate(timeout=30)
        finally:
            process.kill()
        modes = arena.modes()
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert all(np.linalg.norm(v[:2]) > 0.2 for v in moving.values()), moving    # mid-flight, not hovering
    assert landing, modes
    assert modes == {"red": "landed", "blue": "landed"}
    assert process.returncode == 1, out + err
    assert all(r["land"] == 1 and "emergency" not in r for r in received.values()), received
    events = read_events(only_log(tmp_path / "logs"))
    land_all = [e for e in events if e.kind == "land_all"]
    assert len(land_all) == 1 and land_all[0].detail == "SIGINT received: landing all"
    flight = read_log(only_log(tmp_path / "logs"))
    assert np.all(flight.states[-1] == State.LANDED) and np.all(flight.goal_index[-1] == 0)


def test_second_sigint_sends_emergency(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S) as arena:
        process = start_fly(path, tmp_path / "logs")
        try:
            assert wait_until(lambda: set(arena.modes().values()) == {"flying"}, 30.0), arena.modes()
            time.sleep(0.5)
            process.send_signal(signal.SIGINT)
            assert wait_until(lambda: all("land" in f.received() for f in arena.fakes.values()), 2.0)
            process.send_signal(signal.SIGINT)
            out, err = process.communicate(timeout=30)
        finally:
            process.kill()
        fell = wait_until(lambda: set(arena.modes().values()) == {"landed"}, 2.0)
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert process.returncode == 1, out + err
    assert fell
    assert all(r.get("emergency", 0) >= 1 for r in received.values()), received
    kinds = [e.kind for e in read_events(only_log(tmp_path / "logs"))]
    assert kinds[-1] == "emergency" and "land_all" in kinds
    assert "flight stopped" in out and "emergency" in out


def test_drone_pushed_out_of_the_geofence_holds_then_lands(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    # blue flies along y = -1; 1 s after take-off it is pushed to y = -2.9: outside the
    # geofence (|y| <= 2.7 with the 0.3 m margin) but inside the arena (|y| <= 3): a real move,
    # accepted by the mocap speed bound after 3 consistent samples; red's one-frame glitch 4 m
    # up is dropped (flown, it would breach the geofence)
    faults = ArenaFaults(pushes=(Push("blue", 1.0, (0.0, -1.9, 0.0)),),
                         glitches=(Glitch("red", 1.0, (0.0, 0.0, 4.0)),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        blue_at, _ = arena.fakes["blue"].pose()
    assert flown.returncode == 1, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    events = [(e.kind, e.drones) for e in read_events(folder) if e.kind.startswith("geofence")]
    assert events == [("geofence_hold", ("blue",)), ("geofence_land", ("blue",))]
    blue = state_codes(flight, "blue")
    assert blue[-1] == State.LANDED and flight.goal_index[-1, 1] == 0
    holding = np.flatnonzero(blue == State.HOLDING)
    # fly.breach_hold_s = 0.5 s of holding at 40 Hz: 20 ticks (the landing tick not counted)
    assert len(holding) == 20
    assert blue_at[1] < -2.7 and blue_at[2] == 0.0
    red = state_codes(flight, "red")
    assert flight.goal_index[-1, 0] == 1 and red[-1] == State.LANDED
    counts = summary(folder)["mocap_packets"]
    # red's glitch, and 1-2 of blue's samples at the new place before the third confirmed it (2 unless the
    # client's reader stalled past the bound's 0.1 s trust window while confirming)
    assert 2 <= counts["jump_samples"] <= 3 and counts["reacquisitions"] == 1, counts
    assert counts["stream_mismatches"] == 0


# ------------------------------------------------------------- bad input

# (in-process: these refuse before any socket is opened)
runner = CliRunner()


def test_arena_refuses_non_loopback_addresses():
    done = runner.invoke(app, ["arena", str(ROOT / "scenarios" / "paper_s1_hexagon.yaml"), "--duration", "0"])
    assert done.exit_code == 2
    assert done.stderr.strip().endswith("arena.mocap.server 192.168.1.240 is not a 127.0.0.x loopback address "
                                        "(and 3 more)"), done.stderr
    assert done.stderr.count("\n") == 1


@pytest.mark.parametrize("fault, message", [
    (("--push", "blue@1:0,1"), "--push 'blue@1:0,1': expected NAME@SECONDS:DX,DY,DZ (metres)"),
    (("--mocap-drop", "red"), "--mocap-drop 'red': expected NAME@SECONDS"),
    (("--silent", "green"), "fault for unknown drone green (drones are red, blue)"),
])
def test_arena_refuses_bad_faults(tmp_path, fault, message):
    path = short_scenario(tmp_path, addresses())
    done = runner.invoke(app, ["arena", str(path), "--duration", "0", *fault])
    assert done.exit_code == 2
    assert done.stderr.strip() == f"{path}: {message}"


def test_fault_flags_parse():
    from pgflow_cli.arena import parse_mocap_drop, parse_push

    assert parse_mocap_drop("red@2.5") == MocapDrop("red", 2.5)
    assert parse_push("blue@0:1.5,-2,0.25") == Push("blue", 0.0, (1.5, -2.0, 0.25))


def test_fly_refuses_a_scenario_without_mocap_and_tellos(tmp_path):
    path = tmp_path / "plain.yaml"
    path.write_text("name: plain\narena: {bounds: [[-2, -2, 0], [2, 2, 2]]}\n"
                    "drones:\n  - {name: red, start: [0, 0, 1], goals: [[1, 0, 1]]}\n")
    done = runner.invoke(app, ["fly", str(path), "--yes", "--out", str(tmp_path / "logs")])
    assert done.exit_code == 2
    assert done.stderr.strip() == (f"{path}: pre-flight refused: arena.mocap is missing: fly needs the "
                                   "motion-capture server's address (and 2 more: red: has no tello: {ip: ...} "
                                   "block; red: has no rigid_body id: fly cannot track it)")


def test_fly_without_a_mocap_server_refuses_in_one_line(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips, fly="mocap_timeout_s: 0.5")
    done = fly(path, tmp_path / "logs")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == (
        f"{path}: pre-flight refused: mocap: no answer from the NatNet server {ips['server']}:1510 (unicast) "
        "within 0.5 s (is Motive running and streaming?)")


def test_shipped_twin_is_loopback_only():
    """The shipped twin names only 127.0.0.x addresses (what `pgflow arena` impersonates)."""
    from pgflow_cli.arena import loopback_problems

    assert loopback_problems(load_scenario(TWIN)) == []
