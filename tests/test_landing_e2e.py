"""Safe landings in a rehearsed flight (issue 13 items 5 and 6): `pgflow fly` against a virtual arena.

The shipped loopback twin's drones cross over its 1.4 m hexagon head-on; a Ctrl-C while both are above
the roof must move them off and land them beside it (the issue: both landed on it, collision_building).
Red heads for the middle of a low hexagonal roof (0.5 m): a mocap loss there lands it straight down (it
cannot be guided blind).
A lost drone presumed down no longer repels the others from the air: blue flies over red's last pose.
Loopback addresses of this file's own: 127.0.0.100 to .109 and .114 to .118.
"""

from __future__ import annotations

import itertools
import re
import signal
import subprocess
from pathlib import Path

import numpy as np

from pgflow_cli.arena import ArenaFaults, MocapDrop, VirtualArena
from pgflow_cli.geometry import scene_meshes
from pgflow_cli.landing import Footprints
from pgflow_cli.logs import read_events, read_log
from pgflow_cli.loop import State
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import (ROOT, TAKEOFF_S, TWIN, fly, only_log, pgflow, rehearsal_scenario, start_fly,
                          state_codes, wait_until)

# blocks of five: .100 and .105, then .114 (.110 to .113 are the shipped loopback twin's)
_next_block = itertools.chain(iter(range(100, 110, 5)), iter(range(114, 119, 5)))
HEX = "{name: hex, shape: prism, sides: 6, radius: 0.6, height: 0.5, center: [0, 0, 0]}"


def addresses() -> dict[str, str]:
    base = next(_next_block)
    return {"server": f"127.0.0.{base}", "local": f"127.0.0.{base + 1}",
            "red": f"127.0.0.{base + 2}", "blue": f"127.0.0.{base + 3}"}


def scenario(tmp_path: Path, ips: dict[str, str], red: str, blue: str, building: str = HEX) -> Path:
    return rehearsal_scenario(tmp_path / "roof.yaml", "roof-rehearsal", ips, red, blue,
                              fly="lost_landing_s: 0.5, duration_s: 40", buildings=(building,))


def footprint_gap(path: Path, xy: np.ndarray) -> float:
    return float(Footprints.from_meshes(scene_meshes(load_scenario(path))).distance(np.asarray(xy)[:2])[0][0])


def twin(tmp_path: Path, ips: dict[str, str]) -> Path:
    """The shipped loopback twin of the paper's first flight on this file's own addresses."""
    text = TWIN.read_text()
    for key, field in (("server", "server"), ("local", "local")):
        text = re.sub(rf"{field}: [0-9.]+", f"{field}: {ips[key]}", text, count=1)
    for name in ("red", "blue"):
        text = re.sub(rf"(name: {name},.*tello: {{ip: )[0-9.]+", rf"\g<1>{ips[name]}", text)
    path = tmp_path / "twin.yaml"
    path.write_text(text)
    return path


def test_sigint_with_both_drones_above_the_hexagon_lands_them_beside_it(tmp_path):
    # the issue's case: the twin's drones cross over the 1.4 m hexagon head-on (at 1.85 m), Ctrl-C then
    ips = addresses()
    path = twin(tmp_path, ips)
    loaded = load_scenario(path)
    assert [d.tello.ip for d in loaded.drones] == [ips["red"], ips["blue"]]
    assert (loaded.arena.mocap.server, loaded.arena.mocap.local) == (ips["server"], ips["local"])
    footprints = Footprints.from_meshes(scene_meshes(loaded))
    clear = loaded.drones[0].radius + loaded.fly.landing_margin_m

    def gap(point) -> float:
        return float(footprints.distance(np.asarray(point)[:2])[0][0])

    with VirtualArena(loaded, takeoff_s=TAKEOFF_S) as arena:
        process = start_fly(path, tmp_path / "logs")
        try:
            poses = lambda: {name: fake.pose()[0] for name, fake in arena.fakes.items()}   # noqa: E731
            over = wait_until(lambda: all(gap(p) == 0.0 and p[2] > 1.45 for p in poses().values()), 40.0, 0.005)
            at_signal = poses()
            process.send_signal(signal.SIGINT)
            out, err = process.communicate(timeout=40)
        finally:
            process.kill()
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        landed_at = poses()
        received = {name: fake.received() for name, fake in arena.fakes.items()}
    assert over, f"the drones were never both above the roof: {at_signal}"
    assert process.returncode == 1, out + err          # cut short by the operator: goals not reached
    folder = only_log(tmp_path / "logs")
    events = read_events(folder)
    kinds = [(e.kind, e.drones) for e in events]
    assert not [k for k in kinds if k[0].startswith(("collision", "geofence"))], kinds
    offsets = {e.drones: e.detail for e in events if e.kind == "landing_offset"}
    assert set(offsets) == {("red",), ("blue",)} and all("above building hex" in d for d in offsets.values())
    assert {k for k in kinds if k[0] == "landing_clear"} == {("landing_clear", ("red",)), ("landing_clear", ("blue",))}
    # they came down beside the roof, clear of it by their radius and the margin (less the fake's 5 cm drift)
    assert all(gap(p) >= clear - 0.05 for p in landed_at.values()), landed_at
    flight = read_log(folder)
    for i, name in enumerate(flight.setup.names):
        states = state_codes(flight, name)
        first_landing = int(np.argmax(states == State.LANDING))
        assert State.CLEARING in states[:first_landing] and gap(flight.positions[first_landing, i]) >= clear
    # one land each, sent by the loop once each was clear, no emergency
    assert all(r["land"] == 1 and "emergency" not in r for r in received.values()), received
    print("\n[sigint above the hexagon] " + "; ".join(
        f"{name} from {np.round(at_signal[name], 2)} landed {gap(landed_at[name]):.3f} m off the footprint"
        for name in landed_at) + f" (clear {clear:.2f} m)")


def test_mocap_lost_above_the_roof_lands_straight_down_and_says_so(tmp_path):
    ips = addresses()
    # red's goal is above the roof's middle; its mocap goes while it brakes there, before it could land
    path = scenario(tmp_path, ips, red="start: [-1.5, 0, 1], goals: [[0, 0, 1.1]]",
                    blue="start: [-2, -2.2, 1], goals: [[2, -2.2, 1]]")
    faults = ArenaFaults(mocap_drops=(MocapDrop("red", 2.2),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        landed_at = arena.fakes["red"].pose()[0]
    assert flown.returncode == 1, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    red = [(e.kind, e.detail) for e in read_events(folder) if e.drones == ("red",)]
    kinds = [k for k, _ in red]
    assert kinds[:2] == ["goal_reached", "mocap_stale"] or kinds[:1] == ["mocap_stale"], red
    unguided = [d for k, d in red if k == "landing_unguided"]
    assert len(unguided) == 1 and "above building hex" in unguided[0] and "pose is stale" in unguided[0], red
    assert "landing_offset" not in kinds
    # nothing steered it: it came down where it was, over the roof (the fake arena has no roof to stop on)
    assert footprint_gap(path, landed_at) == 0.0, landed_at


def test_a_lost_drone_presumed_down_no_longer_pushes_the_other_off_its_line(tmp_path):
    ips = addresses()
    # red is lost at 1 m, 0.4 m beside the middle of blue's line, and lands blind; blue crosses there twice
    path = scenario(tmp_path, ips, red="start: [0, 0.3, 1], goals: [[0, 0.6, 1]]",
                    blue="start: [-2.2, 0, 1], goals: [[2.2, 0, 1], [-2.2, 0, 1]]",
                    building="{name: far, shape: box, size: [0.4, 0.4, 1], center: [0, 2.4, 0]}")
    faults = ArenaFaults(mocap_drops=(MocapDrop("red", 0.6),))
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
    assert flown.returncode == 1, flown.stdout + flown.stderr      # red never finished
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    blue = state_codes(flight, "blue")
    assert flight.goal_index[-1, 1] == 2 and blue[-1] == State.LANDED
    kinds = [(e.kind, e.drones) for e in read_events(folder)]
    assert not [k for k in kinds if k[0].startswith(("geofence", "collision")) and "blue" in k[1]], kinds
    lost_at = flight.positions[np.argmax(flight.ages[:, 0] > 0.2), 0]
    assert lost_at[2] > 0.7 and 0.3 <= lost_at[1] <= 0.65, lost_at
    # where blue passes red's last pose (|x| < 0.6), it stays on its line: red, presumed down, is no source
    p = flight.positions[:, 1]
    near = (np.abs(p[:, 0]) < 0.6) & (blue == State.FLYING)
    assert np.count_nonzero(near) > 10
    deviation = np.hypot(p[near, 1], p[near, 2] - 1.0)
    print(f"\n[lost drone] red lost at {np.round(lost_at, 2)}; blue's worst deviation near there "
          f"{deviation.max():.3f} m, top {p[:, 2].max():.2f} m")
    assert deviation.max() < 0.15, deviation.max()
    # replay recomputes blue's commands as flown: without red once red was presumed down
    replayed = subprocess.run(pgflow("replay", str(folder / "log.csv"), "--resimulate"), capture_output=True,
                              text=True, timeout=120, cwd=ROOT)
    assert "largest difference 0.000e+00 m/s" in replayed.stdout, replayed.stdout + replayed.stderr
