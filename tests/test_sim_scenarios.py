"""`pgflow sim` on every shipped scenario, judged from the log it writes (not from its report)."""

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pgflow_cli.cli import app
from pgflow_cli.geometry import ClearanceField
from pgflow_cli.logs import read_events, read_log, read_meshes
from pgflow_cli.loop import State
from pgflow_cli.report import resimulate, stored_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
NAMES = sorted(path.stem for path in SCENARIOS.glob("*.yaml"))
PAPER = ("paper_s1_hexagon", "paper_s2_gate", "paper_s3_city", "paper_s4_moving_target", "ring", "tunnel")


def sim(out: Path, name: str, *extra: str):
    """Run `pgflow sim` in-process; return (result, the new log folder)."""
    before = set(out.glob("*")) if out.exists() else set()
    result = CliRunner().invoke(app, ["sim", str(SCENARIOS / f"{name}.yaml"), "--out", str(out), *extra])
    (folder,) = set(out.glob("*")) - before
    return result, folder


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """Each scenario simulated once per test session, on first use."""
    out = tmp_path_factory.mktemp("logs")
    runs = {}

    def get(name):
        if name not in runs:
            runs[name] = sim(out, name)
        return runs[name]
    return get


def test_the_paper_scenarios_are_shipped():
    assert set(PAPER) <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_scenario_flies_safely_to_every_goal(flown, name):
    result, folder = flown(name)
    assert result.exit_code == 0, result.output
    flight = read_log(folder / "log.csv")
    setup = flight.setup
    assert flight.warnings == ()
    last = len(flight.t) - 1
    for i, drone in enumerate(setup.names):
        if setup.follow[i] is None:
            assert flight.goal_index[last, i] == len(setup.goals[i]), drone
            assert flight.states[last, i] == State.LANDED, drone
        else:
            distance = np.linalg.norm(flight.positions[last, i] - flight.goals[last, i])
            assert distance <= setup.mission.follow_radius_m, drone
    p = flight.positions
    separation = np.linalg.norm(p[:, :, None] - p[:, None, :], axis=-1)
    pairs = np.triu_indices(len(setup.names), 1)
    allowed = (setup.radii[:, None] + setup.radii[None, :])[pairs]
    assert np.all(separation[:, pairs[0], pairs[1]] >= allowed)
    meshes = read_meshes(folder)
    if meshes:
        clearance = ClearanceField([m.mesh for m in meshes])(p.reshape(-1, 3)).reshape(p.shape[:2])
        assert np.all(clearance >= setup.radii)
    assert p[..., 2].min() >= 0.0
    assert np.all(p >= setup.bounds[0]) and np.all(p <= setup.bounds[1])
    assert not [e for e in read_events(folder) if e.kind.startswith(("collision", "geofence"))]


def test_scenario_2_passes_through_the_gate_opening(flown):
    result, folder = flown("paper_s2_gate")
    scenario = stored_scenario(folder)
    (gate,) = scenario.buildings
    assert gate.yaw_deg == 0                       # the passage runs along x: its plane is x = centre x
    flight = read_log(folder)
    x0, y0, _ = gate.center
    p = flight.positions
    crossings = []
    for i in range(p.shape[1]):
        side = np.sign(p[:, i, 0] - x0)
        for k in np.flatnonzero(side[:-1] * side[1:] < 0):
            f = (x0 - p[k, i, 0]) / (p[k + 1, i, 0] - p[k, i, 0])
            crossings.append(p[k, i] + f * (p[k + 1, i] - p[k, i]))
    inside = [c for c in crossings if abs(c[1] - y0) < gate.width / 2 and 0 < c[2] < gate.height]
    assert inside, f"no crossing inside the opening; crossings at {crossings}"


def test_scenario_1_flies_in_3d(flown):
    _, folder = flown("paper_s1_hexagon")
    flight = read_log(folder)
    z = np.where(flight.states == State.FLYING, flight.positions[..., 2], np.nan)
    climb = np.nanmax(z, axis=0) - np.nanmin(z, axis=0)
    assert climb.max() > 0.2, climb


def test_the_same_seed_gives_the_same_log_bytes(flown, tmp_path):
    _, folder = flown("paper_s2_gate")
    result, again = sim(tmp_path, "paper_s2_gate")
    assert result.exit_code == 0
    assert (again / "log.csv").read_bytes() == (folder / "log.csv").read_bytes()


def test_replay_prints_the_sim_report_and_resimulates_exactly(flown, tmp_path):
    result, folder = flown("paper_s2_gate")
    sim_report = result.stdout.split("\nlog: ")[0]
    replayed = CliRunner().invoke(app, ["replay", str(folder / "log.csv"), "--resimulate",
                                        "--plot", str(tmp_path / "s2.png")])
    assert replayed.exit_code == 0, replayed.output
    assert replayed.stdout.startswith(sim_report)
    assert "resimulated" in replayed.stdout
    assert (tmp_path / "s2.png").stat().st_size > 10_000
    from pgflow_cli.guidance import Guidance

    check = resimulate(read_log(folder), Guidance.from_scenario(stored_scenario(folder)))
    assert check.commands_compared > 1000
    assert check.max_difference_mps <= 1e-9


class StraightLine:
    """No avoidance at all: straight at the goal."""

    def commands(self, positions, goals):
        offset = goals - positions
        distance = np.linalg.norm(offset, axis=1, keepdims=True)
        return offset / np.maximum(distance, 1e-12) * 0.5 * np.minimum(1.0, distance / 0.5)


def test_a_flight_that_collides_exits_1_with_the_event_logged(monkeypatch, tmp_path):
    from pgflow_cli import guidance

    monkeypatch.setattr(guidance.Guidance, "from_scenario",
                        classmethod(lambda cls, scenario, *args, **kwargs: StraightLine()))
    # head-on along y = 2 through the hexagon, with no guidance to avoid it or each other
    result, folder = sim(tmp_path, "paper_s1_hexagon", "--duration", "30")
    assert result.exit_code == 1, result.output
    assert "flight FAILED" in result.stdout
    kinds = {e.kind: e.drones for e in read_events(folder)}
    assert kinds["collision_building"] in (("red",), ("blue",))


def test_a_bad_scenario_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\narena: {bounds: [[0, 0, 0], [1, 1, 1]]}\ndrones: []\n")
    result = CliRunner().invoke(app, ["sim", str(bad), "--out", str(tmp_path / "logs")])
    assert result.exit_code == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "drones" in result.stderr
    assert not (tmp_path / "logs").exists()
