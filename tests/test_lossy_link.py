"""Lossy Wi-Fi (issue 13 item 7): at 20 % datagram loss each way, flights still start and finish.

Ten short flights of `pgflow fly` against a virtual arena whose fake Tellos lose 20 % of the commands
they get, the replies they send and their state packets (seeded, loopback 127.0.0.84-87, this file's
own addresses, one flight at a time).  Before the retries a lost `takeoff` or its `ok` ended a
flight, and `command` / `battery?` failed after 3 tries: 1 flight of 5 started.
"""

from __future__ import annotations

import json
from pathlib import Path

from pgflow_cli.arena import ArenaFaults, VirtualArena
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import TAKEOFF_S, fly, rehearsal_scenario, wait_until

IPS = {"server": "127.0.0.84", "local": "127.0.0.85", "red": "127.0.0.86", "blue": "127.0.0.87"}
FLIGHTS, LOSS = 10, 0.2


def hop_scenario(folder: Path) -> Path:
    """Two drones, one 1.2 m hop each, no building: the link is what is tested."""
    folder.mkdir(parents=True, exist_ok=True)
    return rehearsal_scenario(folder / "hop.yaml", "lossy-hop", IPS, "start: [-0.6, 1, 1], goals: [[0.6, 1, 1]]",
                              "start: [0.6, -1, 1], goals: [[-0.6, -1, 1]]", fly="lost_landing_s: 2.0, duration_s: 30")


def test_at_20_percent_loss_nine_of_ten_flights_start_and_finish(tmp_path):
    outcomes, sends = [], []
    for flight in range(FLIGHTS):
        path = hop_scenario(tmp_path / f"f{flight}")
        with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S,
                          faults=ArenaFaults(tello_loss=LOSS, seed=flight)) as arena:
            flown = fly(path, tmp_path / f"f{flight}" / "logs", timeout_s=120)
            down = wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0)
        outcomes.append((flown.returncode, down, flown.stderr.strip().splitlines()[-1:] if flown.returncode else ""))
        logs = [p for p in (tmp_path / f"f{flight}" / "logs").glob("*/flight.json")]
        if logs:
            sends.append(json.loads(logs[0].read_text())["tello_sends"])
    finished = [code == 0 and down for code, down, _ in outcomes]
    resent = sum(counts[word] - 1 for flight in sends for counts in flight.values() for word in counts)
    print(f"\n[20 % loss] {sum(finished)} of {FLIGHTS} flights finished; takeoff and land sent again {resent} times")
    assert sum(finished) >= 9, outcomes
    assert all(down for _, down, _ in outcomes), outcomes          # whatever happened, every drone came down
    assert resent > 0          # the losses did reach takeoff and land (40 of them at 20 %: 0.8^40 = 1e-4 to miss)
