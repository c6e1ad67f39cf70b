"""A target carried in the arena (`kind: rigid_body`): its model, checks, sim stand-in and pre-flight."""

from __future__ import annotations

import json
import socket
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.logs import read_log
from pgflow_cli.missions import WaypointPath, targets_from_scenario
from pgflow_cli.safety import check_plan
from pgflow_cli.scenario import RigidBodyTarget, ScenarioError, WaypointMotion, load_scenario, scenario_json_schema

SCENARIO = """\
name: wand
arena: {bounds: [[-3, -3, 0], [3, 3, 2.5]], mocap: {server: 127.0.0.1}}
guidance: {panel_size: 0.4, rate_hz: 20}
buildings:
  - {name: block, shape: box, size: [0.8, 0.8, 1.5], center: [0, 1.5, 0]}
drones:
  - {name: blue, start: [-2, -2, 1], follow: wand, rigid_body: 1, tello: {ip: 127.0.0.95}}
targets:
  - {name: wand, kind: rigid_body, rigid_body: 7, sim: {kind: waypoints, points: [[-1.5, -2, 1], [0.5, -2, 1.2]], speed: 0.3}}
"""


def _write(tmp_path, text=SCENARIO):
    path = tmp_path / "wand.yaml"
    path.write_text(text)
    return path


def test_rigid_body_target_loads_with_its_stand_in_and_the_schema_states_it(tmp_path):
    (wand,) = load_scenario(_write(tmp_path)).targets
    assert isinstance(wand, RigidBodyTarget) and wand.rigid_body == 7
    assert isinstance(wand.sim, WaypointMotion) and wand.sim.points[-1] == (0.5, -2.0, 1.2)
    schema = scenario_json_schema()
    body = schema["$defs"]["RigidBodyTarget"]["properties"]["rigid_body"]
    assert body["minimum"] == 0
    assert schema["$defs"]["WaypointMotion"]["properties"]["points"]["maxItems"] == 1000


@pytest.mark.parametrize("change, where", [
    ("rigid_body: 7,", "targets[0].rigid_body"),                    # the drone's id
    ("[0.5, -2, 1.2]]", "targets[0].sim.points[1]"),                 # inside the block
    ("speed: 0.3}}", "targets[0].sim.name"),                             # a name in the stand-in
])
def test_bad_rigid_body_targets_are_one_located_line(tmp_path, change, where):
    bad = {"rigid_body: 7,": "rigid_body: 1,",
           "[0.5, -2, 1.2]]": "[0, 1.5, 1]]",
           "speed: 0.3}}": "speed: 0.3, name: x}}"}[change]
    with pytest.raises(ScenarioError) as caught:
        load_scenario(_write(tmp_path, SCENARIO.replace(change, bad)))
    message = str(caught.value)
    assert "\n" not in message and f": {where}" in message, message
    assert message.split(": ")[0].endswith("wand.yaml:9")
    if where == "targets[0].rigid_body":
        assert "duplicate rigid_body id 1 (also drones[0].rigid_body)" in message
    if where == "targets[0].sim.name":
        assert "unknown key 'name'; expected one of: kind, loop, points, speed" in message


def test_sim_follows_the_stand_in_and_logs_it_like_any_target(tmp_path):
    path = _write(tmp_path)
    out = tmp_path / "logs"
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(out), "--duration", "12",
                                      "--plot", str(tmp_path / "paths.png")])
    assert result.exit_code == 0, result.output
    (folder,) = out.glob("*")
    flight = read_log(folder)
    stand_in = WaypointPath(np.array([[-1.5, -2, 1], [0.5, -2, 1.2]]), 0.3, False)
    expected = np.array([stand_in.position(t) for t in flight.t])
    np.testing.assert_allclose(flight.goals[:, 0], expected, atol=1e-9)   # the follower's goal is the target
    assert np.linalg.norm(flight.positions[-1, 0] - expected[-1]) < 0.5
    assert set(targets_from_scenario(load_scenario(path))) == {"wand"}
    replayed = CliRunner().invoke(app, ["replay", str(folder), "--plot", str(tmp_path / "again.png")])
    assert replayed.exit_code == 0, replayed.output
    assert (tmp_path / "again.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    check_mcap(tmp_path, folder, len(flight.t))


def check_mcap(tmp_path, folder, rows):
    """The carried target is in the MCAP export like any followed target (when the viz extra is installed)."""
    try:
        import foxglove  # noqa: F401
        from mcap.reader import make_reader
    except ImportError:
        return          # test_export.py skips, naming the install command; CI installs the extra
    exported = CliRunner().invoke(app, ["replay", str(folder), "--mcap", str(tmp_path / "wand.mcap")])
    assert exported.exit_code == 0, exported.output
    with open(tmp_path / "wand.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    assert counts["/targets/wand/pose"] == counts["/drones/blue/pose"] == rows


def test_check_lists_it_and_the_plan_leaves_it_to_the_mocap_pre_flight(tmp_path):
    path = _write(tmp_path)
    listed = CliRunner().invoke(app, ["check", str(path)])
    assert listed.exit_code == 0, listed.output
    assert "rigid_body 7 (sim: waypoints)" in listed.output
    assert check_plan(load_scenario(path)) == []          # where it is, pre-flight reads from the mocap
    # a stand-in outside the geofence is no refusal either: fly never flies the stand-in
    outside = SCENARIO.replace("[[-1.5, -2, 1], [0.5, -2, 1.2]]", "[[-1.5, -2, 1], [0.5, -2.9, 1.2]]")
    assert check_plan(load_scenario(_write(tmp_path, outside))) == []


# ------------------------------------------------------------------ followers never chase it into a wall
WALK = """\
name: walked
arena: {bounds: [[-3, -3, 0], [3, 3, 2.5]]}
guidance: {panel_size: 0.4, rate_hz: 20}
buildings:
  - {name: block, shape: box, size: [0.8, 0.8, 1.5], center: [0, 0, 0]}
drones:
  - {name: blue, start: [-2.5, -1, 1], follow: wand, rigid_body: 1}
targets:
  - {name: wand, kind: rigid_body, rigid_body: 7, sim: {kind: waypoints, points: [[-2, 0, 1], [2, 0, 1]], speed: 0.3}}
"""


def test_sim_holds_the_follower_while_its_stand_in_walks_through_a_building(tmp_path):
    from pgflow_cli.geometry import clearance, scene_meshes
    from pgflow_cli.loop import State
    from pgflow_cli.logs import read_events

    path = _write(tmp_path, WALK)
    out = tmp_path / "logs"
    result = CliRunner().invoke(app, ["sim", str(path), "--out", str(out), "--duration", "20"])
    assert result.exit_code == 0, result.output
    (folder,) = out.glob("*")
    flight = read_log(folder)
    events = [e for e in read_events(folder) if e.kind.startswith("target_")]
    assert [(e.kind, e.drones) for e in events] == [("target_blocked", ("blue",)), ("target_clear", ("blue",))]
    # the box spans |x| <= 0.4; grown by the standoff (radius 0.15 + margin 0.1) the target is blocked on
    # |x| < 0.65: at 0.3 m/s from x = -2 that is t in (4.5, 8.83) s, the first and last ticks of 20 Hz outside it
    assert events[0].t == 4.55 and events[1].t == 8.85
    assert "target wand at (-0.64, 0.00, 1.00) m is inside a building's grown body" in events[0].detail
    blue = flight.states[:, 0]
    held = np.flatnonzero(blue == State.HOLDING)
    np.testing.assert_array_equal(held, np.arange(91, 177))        # every blocked tick, and no other
    assert np.all(blue[177:] != State.HOLDING) and blue[-1] == State.HOVERING   # resumed; done at the stopped target
    # logged like any target: the goal column is the stand-in, inside the block or not
    stand_in = WaypointPath(np.array([[-2, 0, 1], [2, 0, 1]]), 0.3, False)
    np.testing.assert_allclose(flight.goals[:, 0], [stand_in.position(t) for t in flight.t], atol=1e-9)
    # it holds where it was when the target was last clear (coasting on the 0.25 s velocity lag): no chase
    drift = np.linalg.norm(flight.positions[held, 0] - flight.positions[held[0] - 1, 0], axis=1)
    assert drift.max() < 0.15, drift.max()
    gaps = clearance(flight.positions[:, 0], [m.mesh for m in scene_meshes(load_scenario(path))])
    assert gaps.min() > 0.15, gaps.min()                          # more than its radius: no collision
    assert np.linalg.norm(flight.positions[-1, 0] - flight.goals[-1, 0]) <= 1.0


def _view(goals, states, t=0.0, tick=0):
    from pgflow_cli.loop import TickView

    goals = np.asarray(goals, dtype=float)
    return TickView(tick, t, ("a", "b", "c"), goals, goals * 0, np.zeros(3), np.asarray(states, dtype=np.int8), goals)


def test_the_target_guard_holds_the_followers_of_a_target_outside_the_geofence_only():
    from pgflow_cli.loop import Action, State
    from pgflow_cli.missions import TargetGuard
    from pgflow_cli.safety import geofence_box

    box = geofence_box(np.array([[-3, -3, 0], [3, 3, 2.5]]), 0.3)
    guard = TargetGuard(("a", "b", "c"), ("wand", "wand", None), box, None, 0.25)
    up = [State.FOLLOWING, State.FOLLOWING, State.FLYING]
    inside = guard.check(_view([[2.69, 0, 1], [2.69, 0, 1], [2.9, 0, 1]], up))
    assert inside.actions.tolist() == [0, 0, 0] and inside.events == ()      # c is no follower: not asked
    out = guard.check(_view([[2.71, 0, 1], [2.71, 0, 1], [0, 0, 1]], [State.FOLLOWING, State.LANDING, State.FLYING],
                            t=1.0, tick=40))
    assert out.actions.tolist() == [Action.HOLD, 0, 0]                       # b is landing: left alone
    (event,) = out.events
    assert (event.kind, event.drones, event.t) == ("target_blocked", ("a",), 1.0)
    assert event.detail == "target wand at (2.71, 0.00, 1.00) m is outside the geofence: its followers hold"
    assert guard.check(_view([[2.71, 0, 1]] * 3, up)).events == ()            # said once
    nan = guard.check(_view([[np.nan, 0, 1]] * 3, up))
    assert nan.actions.tolist() == [Action.HOLD, Action.HOLD, 0] and nan.events == ()   # never seen: out of reach
    back = guard.check(_view([[0, 0, 1]] * 3, up, t=2.0, tick=80))
    assert back.actions.tolist() == [0, 0, 0]
    assert [(e.kind, e.drones) for e in back.events] == [("target_clear", ("a", "b"))]


def test_the_target_watchdog_holds_then_lands_its_followers_and_resumes_on_a_fresh_pose():
    from pgflow_cli.loop import Action, State
    from pgflow_cli.safety import TargetWatchdog

    ages = [np.array([0.05])]
    followers = np.array([[True, False, True]])
    dog = TargetWatchdog(("a", "b", "c"), ("wand",), followers, lambda: ages[0], 0.2, 1.0)
    up = [State.FOLLOWING, State.FLYING, State.FOLLOWING]
    assert dog.check(_view(np.zeros((3, 3)), up)).actions.tolist() == [0, 0, 0]
    ages[0] = np.array([0.2])                                                # at the threshold: nothing yet
    assert dog.check(_view(np.zeros((3, 3)), up)).actions.tolist() == [0, 0, 0]
    ages[0] = np.array([0.25])
    stale = dog.check(_view(np.zeros((3, 3)), up, t=1.0))
    assert stale.actions.tolist() == [Action.HOLD, 0, Action.HOLD]
    assert [(e.kind, e.drones, e.detail) for e in stale.events] == [
        ("target_stale", ("a", "c"), "target wand: pose 0.250 s old (> 0.2 s): its followers hold")]
    ages[0] = np.array([0.01])
    fresh = dog.check(_view(np.zeros((3, 3)), up))
    assert fresh.actions.tolist() == [0, 0, 0] and [e.kind for e in fresh.events] == ["target_recovered"]
    ages[0] = np.array([np.inf])                                             # gone at once: straight to land
    lost = dog.check(_view(np.zeros((3, 3)), [State.FOLLOWING, State.FLYING, State.LANDED]))
    assert lost.actions.tolist() == [Action.LAND, 0, 0]
    assert [(e.kind, e.drones) for e in lost.events] == [("target_lost", ("a",))]
    assert dog.check(_view(np.zeros((3, 3)), [State.LANDING, State.FLYING, State.LANDED])).events == ()


# ------------------------------------------------------------------ pgflow arena streams the stand-in
ARENA_SERVER, ARENA_CLIENT, RED_TELLO, COMMANDER = "127.0.0.91", "127.0.0.92", "127.0.0.93", "127.0.0.94"


def _mocap_rows(path):
    result = CliRunner().invoke(app, ["mocap", str(path), "--duration", "0.4", "--json"])
    assert result.exit_code == 0, result.output
    return {row["id"]: row for row in json.loads(result.stdout)}


def test_the_arena_streams_the_stand_in_under_its_id_from_the_first_take_off(tmp_path):
    from pgflow_cli.arena import ArenaError, ArenaFaults, MocapDrop, VirtualArena

    path = tmp_path / "arena.yaml"
    path.write_text(f"""
name: carried
arena:
  bounds: [[-3, -3, 0], [3, 3, 2.5]]
  mocap: {{server: {ARENA_SERVER}, local: {ARENA_CLIENT}, multicast: false}}
drones:
  - {{name: red, start: [-2, 0, 1], follow: wand, tello: {{ip: {RED_TELLO}}}, rigid_body: 1}}
targets:
  - {{name: wand, kind: rigid_body, rigid_body: 7, sim: {{kind: waypoints, points: [[0, 0, 1], [2, 0, 1]], speed: 0.5}}}}
""")
    scenario = load_scenario(path)
    with pytest.raises(ArenaError, match="unknown drone stick.*may name the targets wand"):
        VirtualArena(scenario, faults=ArenaFaults(mocap_drops=(MocapDrop("stick", 1.0),)))
    faults = ArenaFaults(mocap_drops=(MocapDrop("wand", 1.2),))
    with VirtualArena(scenario, takeoff_s=0.2, faults=faults) as arena, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as commander:
        rows = _mocap_rows(path)
        assert (rows[7]["name"], rows[7]["tracked"], rows[7]["position"]) == ("wand", True, [0.0, 0.0, 1.0])
        assert rows[1]["name"] == "red"
        commander.bind((COMMANDER, 0))
        commander.settimeout(3.0)
        for word in (b"command", b"takeoff"):
            commander.sendto(word, (RED_TELLO, 8889))
            assert commander.recv(64) == b"ok"
        took_off = time.monotonic()
        rows = _mocap_rows(path)
        moved = rows[7]["position"][0]
        # the stand-in's clock starts at red's take-off (the arena sees it by 0.2 s) and runs at 0.5 m/s
        assert 0.0 < moved <= 0.5 * (time.monotonic() - took_off) + 1e-6 and rows[7]["tracked"]
        time.sleep(max(0.0, took_off + 1.5 - time.monotonic()))
        rows = _mocap_rows(path)
        assert not rows[7]["tracked"] and rows[1]["tracked"]
        assert any("mocap stopped tracking wand" in text for _, text in arena.notes())
