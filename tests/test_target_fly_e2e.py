"""`pgflow fly` following a target carried in the arena (`kind: rigid_body`), read from the mocap.

The virtual arena streams the target's stand-in under its rigid body id from the first take-off on
(what a person carrying a wand would give Motive); `pgflow fly` runs as a subprocess of the real CLI
and follows it where the NatNet stream says it is.  Verdicts come from exit codes, the flight log and
what the fake Tello saw.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pgflow_cli.arena import ArenaFaults, MocapDrop, VirtualArena
from pgflow_cli.logs import read_events, read_log, read_meshes
from pgflow_cli.loop import State
from pgflow_cli.report import flight_report
from pgflow_cli.scenario import load_scenario
from test_fly_e2e import TAKEOFF_S, fly, only_log, replay_exit, summary, wait_until
from test_rigid_target import check_mcap

_next_block = iter(range(120, 140, 5))


def addresses() -> dict[str, str]:
    """Fresh loopback addresses for one test: mocap server, mocap local, the Tello."""
    base = next(_next_block)
    return {"server": f"127.0.0.{base}", "local": f"127.0.0.{base + 1}", "blue": f"127.0.0.{base + 2}"}


def carried_scenario(tmp_path: Path, ips: dict[str, str], *, duration_s: float, wand_body: int = 7,
                     name: str = "carried.yaml", wand: str | None = None) -> Path:
    """Blue follows a wand carried east along y = 0 at 0.3 m/s, straight through a 0.8 m block at the origin.

    Grown by the standoff (radius 0.15 + margin 0.1 m) the block spans |x| < 0.65: the wand is in it
    from 4.5 s to 8.8 s after the first take-off, and stops at x = 1.5 after 11.7 s.  ``wand`` replaces
    the target's entry.
    """
    wand = wand or (f"{{name: wand, kind: rigid_body, rigid_body: {wand_body}, "
                    "sim: {kind: waypoints, points: [[-1.85, 0, 1], [1.5, 0, 1]], speed: 0.3}}")
    path = tmp_path / name
    path.write_text(f"""
name: carried
arena:
  bounds: [[-3, -3, 0], [3, 3, 2.5]]
  mocap: {{server: {ips['server']}, local: {ips['local']}, multicast: false, up_axis: y}}
guidance: {{rate_hz: 40, speed: 0.8, arrival_radius: 0.15, panel_size: 0.4, ground: true}}
sim: {{land_speed_mps: 2.0}}
fly: {{preflight_mocap_s: 0.5, lost_landing_s: 1.0, duration_s: {duration_s}}}
buildings:
  - {{name: block, shape: box, size: [0.8, 0.8, 1.5], center: [0, 0, 0]}}
drones:
  - {{name: blue, start: [-2, -1, 1], follow: wand, rigid_body: 1, tello: {{ip: {ips['blue']}, command_timeout_s: 0.3}}}}
targets:
  - {wand}
""")
    return path


def fly_in_arena(path: Path, tmp_path: Path, faults: ArenaFaults = ArenaFaults()):
    """`pgflow fly PATH --yes` against a virtual arena of it; (the finished process, what blue's Tello heard)."""
    with VirtualArena(load_scenario(path), takeoff_s=TAKEOFF_S, faults=faults) as arena:
        flown = fly(path, tmp_path / "logs")
        assert wait_until(lambda: set(arena.modes().values()) == {"landed"}, 5.0), arena.modes()
        return flown, arena.fakes["blue"].received()


def target_events(folder: Path) -> list:
    return [e for e in read_events(folder) if e.kind.startswith("target_")]


def test_fly_follows_the_carried_target_from_the_mocap_and_holds_while_it_is_in_the_block(tmp_path):
    from pgflow_cli.geometry import clearance, scene_meshes

    ips = addresses()
    path = carried_scenario(tmp_path, ips, duration_s=15)
    flown, received = fly_in_arena(path, tmp_path)
    assert flown.returncode == 0, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    assert received["takeoff"] == 1 and received["land"] == 1 and "flight OK" in flown.stdout
    wand = flight.goals[:, 0]
    # the goal is what the mocap streams: on the carried path (NatNet's float32 and the y-up turn) ...
    np.testing.assert_allclose(wand[:, 1:], np.tile([0.0, 1.0], (len(wand), 1)), atol=1e-6)
    assert np.all(np.diff(wand[:, 0]) >= -1e-6) and wand[-1, 0] == np.float32(1.5)
    # ... ahead of the stand-in at loop time: the arena's clock started at the take-off, before fly's loop
    assert -1.85 < wand[0, 0] < -1.85 + 0.3 * 1.0
    events = target_events(folder)
    assert [(e.kind, e.drones) for e in events] == [("target_blocked", ("blue",)), ("target_clear", ("blue",))]
    assert "target wand at (-0.6" in events[0].detail and "inside a building's grown body" in events[0].detail
    blue = flight.states[:, 0]
    held = np.flatnonzero(blue == State.HOLDING)
    blocked = np.flatnonzero(np.abs(wand[:, 0]) < 0.65)           # the grown block's |x| < 0.65
    np.testing.assert_array_equal(held, blocked)                   # held on exactly the ticks the wand was in it
    drift = np.linalg.norm(flight.positions[held, 0] - flight.positions[held[0] - 1, 0], axis=1)
    assert drift.max() < 0.2, drift.max()                          # it waits where it was: no chase
    gaps = clearance(flight.positions[:, 0], [m.mesh for m in scene_meshes(load_scenario(path))])
    assert gaps.min() > 0.15, gaps.min()                           # never nearer than its radius
    # it resumed and tracks the wand at rest: over the last 2 s before the landing a lone follower (no
    # neighbour to repel it: no standoff from the target) sits on the wand, within the arrival radius
    up = np.flatnonzero((blue == State.FOLLOWING) & (flight.t >= 13.0) & (flight.t < 15.0))
    distance = np.linalg.norm(flight.positions[up, 0] - wand[up], axis=1)
    assert len(up) >= 70 and distance.max() <= 0.15, distance
    assert not {"target_stale", "target_lost", "mocap_stale"} & {e.kind for e in read_events(folder)}
    land_all = [e for e in read_events(folder) if e.kind == "land_all"]
    assert [e.detail for e in land_all] == ["flight time 15 s is over: landing all"] and land_all[0].t == 15.0
    assert replay_exit(folder) == 0
    check_mcap(tmp_path, folder, len(flight.t))
    print(f"\n[carried target] settled at {distance.mean():.2f} m (max {distance.max():.2f} m), "
          f"held {len(held)} ticks, drift {drift.max():.3f} m, clearance {gaps.min():.3f} m")


def test_mocap_loss_of_the_target_holds_then_lands_its_follower(tmp_path):
    ips = addresses()
    path = carried_scenario(tmp_path, ips, duration_s=20)
    faults = ArenaFaults(mocap_drops=(MocapDrop("wand", 2.0),))    # before the wand reaches the block
    flown, received = fly_in_arena(path, tmp_path, faults)
    folder = only_log(tmp_path / "logs")
    flight = read_log(folder)
    events = target_events(folder)
    assert [(e.kind, e.drones) for e in events] == [("target_stale", ("blue",)), ("target_lost", ("blue",))]
    assert events[0].detail.startswith("target wand: pose 0.2") and events[0].detail.endswith("its followers hold")
    assert events[1].detail.endswith("(> 1 s): its followers land")
    blue = flight.states[:, 0]
    holding = np.flatnonzero(blue == State.HOLDING)
    landing = np.flatnonzero(blue == State.LANDING)
    assert len(holding) and holding[0] == events[0].tick and landing[0] == events[1].tick
    np.testing.assert_array_equal(holding, np.arange(holding[0], landing[0]))   # hold, then land, nothing between
    # from older than 0.2 s to older than 1 s of wand pose: 0.8 s at 40 Hz, give or take a tick of mocap jitter
    assert 30 <= len(holding) <= 34, len(holding)
    assert np.all(flight.commands[holding, 0] == 0.0)
    assert blue[-1] == State.LANDED and received["land"] == 1
    assert np.all(flight.goals[holding[0]:, 0] == flight.goals[holding[0], 0])   # the last pose it had, kept
    # down safely long before 20 s, but the mission was cut short: a failed flight
    assert summary(folder)["outcome"] == "target lost: its followers were landed"
    assert flown.returncode == 1 and "flight stopped: target lost" in flown.stdout
    assert "flight OK" not in flown.stdout
    assert flight.t[-1] < 6.0
    # the report still judges the follower by its distance to the target when it began to land (it had caught
    # the wand); the flight's own verdict is the one printed
    assert flight_report(flight, read_meshes(folder)).drones[0].finished


def test_preflight_refuses_an_untracked_target_in_one_line_naming_it(tmp_path):
    ips = addresses()
    streamed = carried_scenario(tmp_path, ips, duration_s=5)                       # the arena streams id 7
    flown_path = carried_scenario(tmp_path, ips, duration_s=5, wand_body=8, name="other.yaml")
    with VirtualArena(load_scenario(streamed), takeoff_s=TAKEOFF_S) as arena:
        flown = fly(flown_path, tmp_path / "logs")
        received = arena.fakes["blue"].received()
    assert flown.returncode == 2, flown.stdout + flown.stderr
    assert flown.stderr.strip().splitlines()[-1] == (
        f"{flown_path}: pre-flight refused: target wand: rigid body 8 is not in the mocap stream")
    assert "Traceback" not in flown.stderr and "takeoff" not in received
    assert list((tmp_path / "logs").iterdir()) == []


def test_a_follower_done_at_a_stopped_target_is_landed_when_the_flight_ends(tmp_path):
    """Done at the stopped target (follow_done), it hovers and then lands through the loop, as a goal mission
    does (so off any roof first): fly never leaves it up."""
    ips = addresses()
    path = carried_scenario(tmp_path, ips, duration_s=30,
                            wand="{name: wand, kind: waypoints, points: [[-2, -0.5, 1], [-1.5, -0.5, 1]], speed: 0.3}")
    flown, received = fly_in_arena(path, tmp_path)
    assert flown.returncode == 0, flown.stdout + flown.stderr
    folder = only_log(tmp_path / "logs")
    kinds = [e.kind for e in read_events(folder)]
    assert "follow_done" in kinds and "land_all" not in kinds       # done long before its 30 s
    assert kinds.index("follow_done") < kinds.index("landing") < kinds.index("landed")
    assert read_log(folder).states[-1, 0] == State.LANDED and received["land"] == 1
