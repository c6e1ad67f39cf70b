"""The dead-man's switch (issue 13 item 4): fly killed mid-flight, every drone hovers and lands.

The switch alone against UDP listeners on 127.0.0.149; then `pgflow fly` SIGKILLed in a rehearsal
against a virtual arena on 127.0.0.145-148 (this file's own addresses).
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from pgflow_cli.arena import VirtualArena
from pgflow_cli.deadman import DeadMan
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import ROOT, TAKEOFF_S, pgflow, short_scenario, wait_until

LISTENER = "127.0.0.149"
IPS = {"server": "127.0.0.145", "local": "127.0.0.146", "red": "127.0.0.147", "blue": "127.0.0.148"}


def listeners(count: int) -> list[socket.socket]:
    socks = []
    for _ in range(count):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((LISTENER, 0))
        sock.settimeout(0.05)
        socks.append(sock)
    return socks


def heard(sock: socket.socket, within_s: float, count: int | None = None) -> list[bytes]:
    """Every datagram ``sock`` gets within ``within_s`` (or its first ``count``)."""
    got, deadline = [], time.monotonic() + within_s
    while time.monotonic() < deadline and len(got) != count:
        try:
            got.append(sock.recv(64))
        except socket.timeout:
            pass
    return got


def switch_processes(marker: str) -> list[int]:
    """Live dead-man's switch processes whose command line names ``marker`` (an address of this file)."""
    pids = []
    for entry in Path("/proc").iterdir():
        try:
            command = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"pgflow_cli.deadman" in command and any(marker.encode() in part for part in command):
            pids.append(int(entry.name))
    return pids


@pytest.fixture
def drones():
    socks = listeners(2)
    yield socks
    for sock in socks:
        sock.close()


def test_a_disarmed_switch_exits_and_sends_nothing(drones):
    switch = DeadMan([sock.getsockname() for sock in drones], silence_s=0.3).start()
    process = switch.process
    for _ in range(5):
        switch.beat()
        time.sleep(0.02)
    switch.disarm()
    assert process.returncode == 0
    assert [heard(sock, 0.6) for sock in drones] == [[], []]


def test_fly_gone_hovers_then_lands_every_drone(drones):
    # the pipe closed without a word: what the kernel does for a SIGKILLed fly
    switch = DeadMan([sock.getsockname() for sock in drones], silence_s=5.0).start()
    started = time.monotonic()
    switch.process.stdin.close()
    got = [heard(sock, 2.0, count=6) for sock in drones]
    assert time.monotonic() - started < 1.0           # the switch sends all it sends in about 0.1 s
    assert switch.process.wait(timeout=5) == 1
    assert got == [[b"rc 0 0 0 0"] * 3 + [b"land"] * 3] * 2
    assert [heard(sock, 0.2) for sock in drones] == [[], []]


def test_a_loop_that_stops_ticking_counts_as_gone_and_take_off_does_not(drones):
    switch = DeadMan([sock.getsockname() for sock in drones], silence_s=0.3).start()
    try:
        assert heard(drones[0], 0.6) == []       # no beat yet (a take-off blocks the loop): the pipe alone counts
        for _ in range(10):
            switch.beat()
            time.sleep(0.05)
        assert heard(drones[0], 0.1) == []
        got = heard(drones[0], 1.0)              # beats stop: 0.3 s later the switch acts
        assert got[0] == b"rc 0 0 0 0" and got[-1] == b"land"
        assert switch.process.wait(timeout=5) == 1
    finally:
        switch.disarm()


def test_sigkill_of_fly_mid_flight_lands_every_drone_inside_the_arena(tmp_path):
    path = short_scenario(tmp_path, IPS)
    scenario = load_scenario(path)
    bounds = np.array(scenario.arena.bounds)
    with VirtualArena(scenario, takeoff_s=TAKEOFF_S) as arena:
        fly = subprocess.Popen(pgflow("fly", str(path), "--yes", "--out", str(tmp_path / "logs")),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            assert wait_until(lambda: set(arena.modes().values()) == {"flying"}, 60.0), arena.modes()
            assert switch_processes(IPS["red"]), "fly flies without a dead-man's switch"
            time.sleep(1.5)                                     # well under way, rc flowing
            fly.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            fly.wait(timeout=10)
            assert wait_until(lambda: set(arena.modes().values()) <= {"landing", "landed"}, 1.5), arena.modes()
            landing_s = time.monotonic() - killed
            assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 3.0), arena.modes()
            down_s = time.monotonic() - killed
            positions = np.array([arena.fakes[name].pose()[0] for name in ("red", "blue")])
            received = {name: fake.received() for name, fake in arena.fakes.items()}
        finally:
            if fly.poll() is None:
                fly.kill()
    assert (positions >= bounds[0] - 1e-9).all() and (positions <= bounds[1] + 1e-9).all(), positions
    for name in ("red", "blue"):
        assert received[name]["land"] >= 1, received[name]
    assert wait_until(lambda: switch_processes(IPS["red"]) == [], 5.0), "the switch outlived its work"
    print(f"\n[SIGKILL] landing {landing_s:.2f} s after the kill, down after {down_s:.2f} s")
