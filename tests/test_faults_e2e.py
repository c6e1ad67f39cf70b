"""Faults and hostile traffic in a rehearsed flight (issue 13): `pgflow fly` against a virtual arena.

The flights are test_fly_e2e's short variants of the paper's scenario 1 on loopback addresses of this
file's own (127.0.0.100 to .139); the verdicts come from the exit code, the flight log and flight.json.
"""

from __future__ import annotations

import numpy as np
import pytest

from pgflow_cli.arena import ArenaFaults, NanPose, VirtualArena
from pgflow_cli.logs import read_events, read_log
from pgflow_cli.loop import State
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import TAKEOFF_S, fly, only_log, replay_exit, short_scenario, state_codes, summary, wait_until

_next_block = iter(range(115, 140, 5))


def addresses() -> dict[str, str]:
    """Fresh loopback addresses for one test: mocap server, mocap local, two Tellos."""
    base = next(_next_block)
    return {"server": f"127.0.0.{base}", "local": f"127.0.0.{base + 1}",
            "red": f"127.0.0.{base + 2}", "blue": f"127.0.0.{base + 3}"}


def test_a_nan_pose_for_one_drone_holds_and_lands_only_that_drone(tmp_path):
    ips = addresses()
    path = short_scenario(tmp_path, ips)
    faults = ArenaFaults(nan_poses=(NanPose("red", 1.0),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
    assert flown.returncode == 1, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    assert np.isfinite(flight.positions).all() and np.isfinite(flight.commands).all()
    red, blue = state_codes(flight, "red"), state_codes(flight, "blue")
    assert State.HOLDING in red and red[-1] == State.LANDING      # stale, then landed on its own
    assert blue[-1] == State.LANDED and flight.goal_index[-1, 1] == 1   # (a loaded host may hold it on stale mocap)
    kinds = [(e.kind, e.drones) for e in read_events(folder)]
    assert [k for k, drones in kinds if drones == ("red",)][:2] == ["mocap_stale", "mocap_lost"]
    assert not [k for k, _ in kinds if k.startswith(("geofence", "guidance_invalid"))], kinds
    assert summary(folder)["mocap_packets"]["invalid_samples"] > 0
    assert replay_exit(folder) == 0


def test_the_nan_pose_flag_parses():
    from pgflow_cli.arena import ArenaError, parse_nan_pose

    assert parse_nan_pose("red@2.5") == NanPose("red", 2.5)
    with pytest.raises(ArenaError, match="--nan-pose 'red:1': expected NAME@SECONDS"):
        parse_nan_pose("red:1")
