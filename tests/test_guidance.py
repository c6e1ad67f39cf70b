"""PGFlow guidance: the physics of its flow and the behaviour of its commands."""

import logging

import numpy as np
import pytest
import trimesh

from pgflow_cli import geometry
from pgflow_cli.flow import point_source_velocity
from pgflow_cli.guidance import Guidance
from pgflow_cli.scenario import standoff
from pgflow_cli.scenario import GuidanceConfig, Scenario

log = logging.getLogger(__name__)

GROUND = GuidanceConfig()                     # the defaults: ground on
FREE = GuidanceConfig(ground=False)
NO_BUILDINGS = np.zeros((0, 3, 3))
RADIUS = 0.15                                 # the default Drone radius
DT = 1.0 / 40.0


def fly(guidance, starts, goals, seconds=60.0):
    """Euler steps of the commands at 40 Hz until every drone is within the arrival radius."""
    x = np.array(starts, dtype=float)
    goals = np.array(goals, dtype=float)
    path, speeds = [x.copy()], []
    for _ in range(int(seconds / DT)):
        command = guidance.commands(x, goals)
        x = x + DT * command
        path.append(x.copy())
        speeds.append(np.linalg.norm(command, axis=1))
        if np.all(np.linalg.norm(x - goals, axis=1) < guidance.config.arrival_radius):
            break
    return np.array(path), np.array(speeds)


def streamlines(guidance, seeds, goal, step=0.04, max_steps=300):
    """Midpoint-rule streamlines of one vehicle's guidance field, unit path step (m)."""
    x = np.array(seeds, dtype=float)
    goals = np.broadcast_to(goal, x.shape)
    active = np.ones(len(x), dtype=bool)
    path = [x.copy()]

    def direction(p, g):
        v = guidance.flow(p, g, interact=False)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    for _ in range(max_steps):
        p, g = x[active], goals[active]
        half = p + 0.5 * step * direction(p, g)
        x[active] = p + step * direction(half, g)
        path.append(x.copy())
        active &= np.linalg.norm(x - goals, axis=1) > step
        if not active.any():
            break
    return np.array(path)


# ------------------------------------------------------------------ the flow

@pytest.mark.parametrize("config", [FREE, GROUND], ids=["free", "ground"])
def test_lone_drone_flies_straight_at_its_goal(config):
    guidance = Guidance(NO_BUILDINGS, config)
    starts = np.array([[-3.0, 2.0, 1.0], [1.0, -2.0, 2.5], [0.0, 0.0, 1.0]])
    goals = np.array([[4.0, 1.0, 1.0], [1.2, -1.9, 0.5], [0.1, 0.2, 1.2]])
    for k in range(3):
        command = guidance.commands(starts[k:k + 1], goals[k:k + 1])[0]
        to_goal = goals[k] - starts[k]
        distance = np.linalg.norm(to_goal)
        assert np.linalg.norm(np.cross(command, to_goal)) <= 1e-12 * np.linalg.norm(command) * distance
        assert command @ to_goal > 0
        expected = config.speed * min(1.0, distance / config.braking_distance)
        assert np.linalg.norm(command) == pytest.approx(expected, rel=1e-12)
    at_goal = guidance.commands(goals[:1], goals[:1])
    np.testing.assert_array_equal(at_goal, np.zeros((1, 3)))


def test_targets_attract_in_proportion_to_distance():
    # Eq. 7: a sink of strength -s d^3 pulls at s d^3 / (4 pi d^2) = s d / (4 pi), towards the goal
    for strength in (1.0, 2.5):
        guidance = Guidance(NO_BUILDINGS, GuidanceConfig(ground=False, target_strength=strength))
        x = np.array([[0.0, 0.0, 1.0], [3.0, 1.0, 2.0]])
        goals = np.array([[2.0, 0.0, 1.0], [3.0, 1.0, 2.5]])
        for k in range(2):
            flow = guidance.flow(x[k:k + 1], goals[k:k + 1])[0]
            np.testing.assert_allclose(flow, strength * (goals[k] - x[k]) / (4.0 * np.pi), rtol=1e-14)


def test_vehicles_repel_with_inverse_cube_strength():
    guidance = Guidance(NO_BUILDINGS, FREE)
    x = np.array([[0.0, 0.0, 1.0], [0.8, 0.6, 1.0]])      # 1 m apart
    goals = np.array([[5.0, 0.0, 1.0], [5.0, 5.0, 1.0]])
    alone = guidance.flow(x[:1], goals[:1])[0]
    together = guidance.flow(x, goals)[0]
    d = x[0] - x[1]
    r = np.linalg.norm(d)
    # Eq. 8: the other vehicle is a source of strength 1 / r^3
    np.testing.assert_allclose(together - alone, (1.0 / r ** 3) * d / (4.0 * np.pi * r ** 3), rtol=1e-12)
    assert (together - alone) @ d > 0
    # closer than contact, the strength stays at its contact value
    near = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    push = guidance.flow(near, goals)[0] - guidance.flow(near[:1], goals[:1])[0]
    contact = 2 * RADIUS
    np.testing.assert_allclose(push, (1.0 / contact ** 3) * (near[0] - near[1]) / (4 * np.pi * 0.1 ** 3),
                               rtol=1e-12)


def test_vehicle_sources_never_push_through_the_ground():
    x = np.array([[0.0, 0.0, 0.0], [0.3, 0.2, 0.8]])
    goals = np.array([[5.0, 0.0, 0.0], [5.0, 0.0, 0.8]])
    assert Guidance(NO_BUILDINGS, FREE).flow(x, goals)[0, 2] < -0.01
    assert Guidance(NO_BUILDINGS, GROUND).flow(x, goals)[0, 2] == pytest.approx(0.0, abs=1e-15)


def test_flow_is_the_panel_solution_of_each_vehicles_own_onset():
    # rebuild every vehicle's onset from the paper's equations with the flow package alone
    box = geometry.box([1.0, 1.0, 1.5], 0.3)
    config = GuidanceConfig(freestream=(0.1, -0.05, 0.0))
    guidance = Guidance(box.triangles, config, np.array([0.15, 0.2, 0.15]))
    x = np.array([[-1.5, 0.2, 1.0], [1.2, -1.1, 0.6], [0.3, 1.4, 2.0]])
    goals = np.array([[2.0, 0.5, 1.0], [-2.0, 0.0, 1.2], [0.0, -2.0, 0.8]])
    solver = guidance.solver
    flow = guidance.flow(x, goals)
    for k in range(3):
        d_goal = np.linalg.norm(x[k] - goals[k])
        others = [j for j in range(3) if j != k]
        d = np.linalg.norm(x[others] - x[k], axis=1)
        strengths = 1.0 / d ** 3                                         # Eq. 8

        def onset(points):
            return (np.array(config.freestream)
                    + point_source_velocity(points, goals[k:k + 1], np.array([-d_goal ** 3]))   # Eq. 7
                    + point_source_velocity(points, x[others], strengths, mirror_z=True))

        sigma = solver.solve(onset(solver.centroids))
        normal = np.einsum("nd,nd->n", solver.surface_velocity(sigma) + onset(solver.centroids), solver.normals)
        assert np.abs(normal).max() <= 1e-10 * np.abs(onset(solver.centroids)).max()
        expected = onset(x[k:k + 1])[0] + solver.velocity(x[k:k + 1], sigma)[0]
        np.testing.assert_allclose(flow[k], expected, rtol=1e-9, atol=1e-12)


def test_same_inputs_give_bit_identical_outputs():
    wall = geometry.box([0.4, 2.0, 2.0], 0.25)
    x = np.array([[-2.0, 0.0, 1.0], [2.0, 0.1, 1.0], [0.0, 2.0, 0.5]])
    goals = np.array([[2.0, 0.0, 1.0], [-2.0, 0.0, 1.0], [0.0, -2.0, 1.5]])
    first = Guidance(wall.triangles, GROUND)
    second = Guidance(wall.triangles.copy(), GROUND)
    reference = first.commands(x, goals)
    for guidance in (first, second, first):
        np.testing.assert_array_equal(guidance.commands(x, goals), reference)
        np.testing.assert_array_equal(guidance.flow(x, goals), first.flow(x, goals))


# ------------------------------------------------------------- the commands

@pytest.mark.parametrize("config", [FREE, GROUND], ids=["free", "ground"])
def test_head_on_drones_deviate_and_keep_apart(config):
    guidance = Guidance(NO_BUILDINGS, config, np.array([RADIUS, RADIUS]))
    starts = [[-3.0, 0.0, 1.0], [3.0, 0.0, 1.0]]
    goals = [[3.0, 0.0, 1.0], [-3.0, 0.0, 1.0]]
    path, speeds = fly(guidance, starts, goals)
    separation = np.linalg.norm(path[:, 0] - path[:, 1], axis=1)
    deviation = np.abs(path[:, :, 1]).max(axis=0)
    log.info("head-on (%s): closest %.3f m, sideways %s m, %d ticks", "ground" if config.ground else "free",
             separation.min(), np.round(deviation, 3), len(speeds))
    assert separation.min() > 2 * 2 * RADIUS          # measured 0.79 m
    # both step aside, each to its left: the deterministic tie-break, not round-off, decides
    assert path[:, 0, 1].max() > 0.2 and path[:, 1, 1].min() < -0.2
    assert path[:, 0, 1].min() > -1e-9 and path[:, 1, 1].max() < 1e-9
    assert np.all(np.linalg.norm(path[-1] - np.array(goals), axis=1) < guidance.config.arrival_radius)
    assert len(speeds) * DT < 2.0 * 6.0 / config.speed     # no stall: at most twice the straight time
    assert np.all(path[:, :, 2] > 0.0)


@pytest.mark.parametrize("config", [FREE, GROUND], ids=["free", "ground"])
def test_drone_at_a_wall_goes_around_or_over_it_and_never_stalls(config):
    # a 2 m x 2 m wall, 0.4 m thick, standing on z = 0 across the x axis; the drone starts and
    # ends on the axis at mid-height: with the ground off the setting is symmetric, an exact
    # stagnation point that only the tie-break resolves
    wall = geometry.box([0.4, 2.0, 2.0], config.panel_size)
    guidance = Guidance(wall.triangles, config)
    start, goal = np.array([[-3.0, 0.0, 1.0]]), np.array([[3.0, 0.0, 1.0]])
    path, speeds = fly(guidance, start, goal)
    track = path[:, 0]
    assert np.linalg.norm(track[-1] - goal[0]) < config.arrival_radius
    assert len(speeds) * DT < 2.0 * 6.0 / config.speed     # no stall: at most twice the straight time
    assert not wall.contains(track).any()
    cruising = np.linalg.norm(track[:-1] - goal[0], axis=1) > config.braking_distance
    assert speeds[cruising, 0].min() > 0.5 * config.speed
    went_around = track[:, 1].max() > 1.0          # to the left, as the tie-break turns
    went_over = track[:, 2].max() > 2.0
    assert went_around or went_over
    log.info("wall (%s): around %s over %s in %.1f s, slowest cruise %.3f m/s",
             "ground" if config.ground else "free", went_around, went_over, len(speeds) * DT,
             speeds[cruising, 0].min())


def test_commands_never_take_a_drone_below_the_ground():
    guidance = Guidance(NO_BUILDINGS, GROUND)
    start = np.array([[0.0, 0.0, 0.3], [0.0, 1.0, 0.0]])
    goal = np.array([[3.0, 0.0, -0.5], [2.0, 1.0, -1.0]])    # goals below ground: the floor still holds
    path, _ = fly(guidance, start, goal, seconds=10.0)
    assert path[:, :, 2].min() >= 0.0
    command = guidance.commands(np.array([[0.0, 0.0, 0.05]]), np.array([[0.0, 0.0, -1.0]]))[0]
    assert command[2] == pytest.approx(-GROUND.speed * 0.05 / GROUND.ground_clearance)


def test_a_vertical_freestream_with_the_ground_is_refused():
    with pytest.raises(ValueError, match="freestream must be horizontal"):
        GuidanceConfig(freestream=(0.0, 0.0, 0.2))


# --------------------------------------------------------------- streamlines

def _torus_ring():
    ring = geometry.torus(0.8, 0.15, 0.25)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    ring.apply_translation([0.0, 0.0, 1.5])
    return ring


SHAPES = {
    "box": (lambda: geometry.box([0.6, 1.2, 1.0], 0.25), [2.0, 0.0, 0.6]),
    "gate": (lambda: geometry.gate(1.4, 1.6, 0.3, 0.4, 0.25), [2.0, 0.0, 0.8]),
    "torus": (_torus_ring, [2.0, 0.0, 1.5]),
}


@pytest.mark.parametrize("name", list(SHAPES))
def test_streamlines_never_enter_a_building_nor_cross_the_ground(name):
    make, goal = SHAPES[name]
    mesh = make()
    guidance = Guidance(mesh.triangles, GROUND)
    y, z = np.meshgrid(np.linspace(-1.2, 1.2, 10), np.linspace(0.05, 2.3, 10))
    seeds = np.column_stack([np.full(y.size, -1.5), y.ravel(), z.ravel()])
    path = streamlines(guidance, seeds, np.array(goal))
    points = path.reshape(-1, 3)
    assert len(seeds) >= 100
    assert not mesh.contains(points).any()
    assert points[:, 2].min() >= 0.0
    # and every streamline reaches the goal
    assert np.all(np.linalg.norm(path[-1] - goal, axis=1) <= 0.04)


# ------------------------------------------------------------ the scenario

def test_from_scenario_solves_the_scene_meshes():
    scenario = Scenario.model_validate({
        "name": "two-blocks",
        "arena": {"bounds": [[-4, -4, 0], [4, 4, 3]]},
        "guidance": {"panel_size": 0.3},
        "buildings": [{"name": "a", "shape": "box", "size": [1, 1, 1.5], "center": [0, 1, 0]},
                      {"name": "b", "shape": "cylinder", "radius": 0.4, "height": 1.0, "center": [1.5, -1, 0]}],
        "drones": [{"name": "red", "start": [-3, 0, 1], "goals": [[3, 0, 1]], "radius": 0.2},
                   {"name": "blue", "start": [3, 0, 1], "goals": [[-3, 0, 1]]}],
    })
    guidance = Guidance.from_scenario(scenario)
    assert standoff(scenario) == pytest.approx(0.2 + scenario.guidance.standoff_margin)
    meshes = geometry.scene_meshes(scenario, standoff(scenario))
    triangles = np.concatenate([m.mesh.triangles for m in meshes])
    on_ground = np.all(np.abs(triangles[..., 2]) < 1e-9, axis=1)
    np.testing.assert_array_equal(guidance.triangles, triangles[~on_ground])
    x = np.array([[-3.0, 0.0, 1.0], [3.0, 0.0, 1.0]])
    goals = x[::-1].copy()
    direct = Guidance(triangles, scenario.guidance, np.array([0.2, 0.15]), bodies=[m.mesh for m in meshes])
    np.testing.assert_array_equal(guidance.commands(x, goals), direct.commands(x, goals))
    with pytest.raises(ValueError, match="2 positions for 3 drone radii"):
        Guidance(triangles, scenario.guidance, np.array([0.2, 0.15, 0.1])).flow(x, goals)


def test_single_precision_solve_stays_close_to_double():
    wall = geometry.box([0.4, 2.0, 2.0], 0.25)
    x = np.array([[-1.0, 0.2, 1.0], [1.0, -0.3, 1.2], [0.0, 1.5, 0.5]])
    goals = np.array([[2.0, 0.0, 1.0], [-2.0, 0.0, 1.0], [0.0, -2.0, 1.5]])
    double = Guidance(wall.triangles, GROUND).flow(x, goals)
    single = Guidance(wall.triangles, GROUND, dtype=np.float32).flow(x, goals)
    assert np.abs(single - double).max() <= 1e-5 * np.abs(double).max()


# ------------------------------------------------------------- standoff and surface guard

def _one_box_scenario(**guidance):
    return Scenario.model_validate({
        "name": "one-box",
        "arena": {"bounds": [[-4, -4, 0], [4, 4, 3]]},
        "guidance": {"panel_size": 0.3, **guidance},
        "buildings": [{"name": "a", "shape": "box", "size": [1.0, 0.6, 1.2], "center": [0, 0, 0]}],
        "drones": [{"name": "red", "start": [-3, 0, 1], "goals": [[3, 0, 1]], "radius": 0.15}],
    })


def test_guidance_solves_for_the_buildings_grown_by_the_standoff():
    scenario = _one_box_scenario(standoff_margin=0.1)
    grown = 0.15 + 0.1
    lo, hi = Guidance.from_scenario(scenario).triangles.reshape(-1, 3).min(0), \
        Guidance.from_scenario(scenario).triangles.reshape(-1, 3).max(0)
    np.testing.assert_allclose(lo, [-0.5 - grown, -0.3 - grown, 0.0], atol=1e-9)
    np.testing.assert_allclose(hi, [0.5 + grown, 0.3 + grown, 1.2 + grown], atol=1e-9)


def test_a_drone_flying_at_a_wall_keeps_the_standoff_from_the_real_building():
    scenario = _one_box_scenario(standoff_margin=0.1)
    guidance = Guidance.from_scenario(scenario)
    real = geometry.ClearanceField([m.mesh for m in geometry.scene_meshes(scenario)])
    # aimed straight at the box's face, slightly off the stagnation line, with a velocity lag
    x, v = np.array([[-3.0, 0.02, 0.6]]), np.zeros((1, 3))
    goal = np.array([[3.0, 0.0, 0.6]])
    least, dt, tau = np.inf, 0.025, 0.3
    for _ in range(1200):
        v += (guidance.commands(x, goal) - v) * (dt / tau)
        x = x + v * dt
        least = min(least, real(x)[0])
        if np.linalg.norm(goal - x) < 0.15:
            break
    assert np.linalg.norm(goal - x) < 0.15
    assert least > 0.15  # the drone radius: no contact with the real box


def test_surface_guard_removes_the_inward_component_and_pushes_out_from_inside():
    scenario = _one_box_scenario(standoff_margin=0.1, guard_distance=0.05)
    guidance = Guidance.from_scenario(scenario)
    face_x = -0.5 - 0.25  # the grown box's west face
    inward = np.array([[0.5, 0.0, 0.0]])
    near = np.array([[face_x - 0.02, 0.0, 0.6]])
    inside = np.array([[face_x + 0.05, 0.0, 0.6]])
    np.testing.assert_allclose(guidance._guarded(near, inward.copy(), np.array([0.5])), [[0.0, 0.0, 0.0]],
                               atol=1e-12)
    pushed = guidance._guarded(inside, inward.copy(), np.array([0.5]))
    np.testing.assert_allclose(pushed, [[-0.5, 0.0, 0.0]], atol=1e-12)  # full speed out at guard depth
    far = np.array([[face_x - 0.5, 0.0, 0.6]])
    np.testing.assert_array_equal(guidance._guarded(far, inward.copy(), np.array([0.5])), inward)


def test_surface_guard_finds_the_nearest_body_as_one_field_over_all_bodies_does():
    # a gate (non-convex: its opening is inside the hull), a box and a cylinder, grown; points all around
    scenario = Scenario.model_validate({
        "name": "three-bodies",
        "arena": {"bounds": [[-4, -4, 0], [4, 4, 3]]},
        "guidance": {"panel_size": 0.3},
        "buildings": [{"name": "gate", "shape": "gate", "width": 1.4, "height": 1.6, "thickness": 0.3, "depth": 0.4,
                       "center": [0, 0, 0], "yaw_deg": 30},
                      {"name": "box", "shape": "box", "size": [0.8, 0.5, 1.0], "center": [2.2, 1.0, 0]},
                      {"name": "silo", "shape": "cylinder", "radius": 0.35, "height": 1.2, "center": [-2.0, 1.5, 0]}],
        "drones": [{"name": "red", "start": [-3, -3, 1], "goals": [[3, -3, 1]]}],
    })
    guidance = Guidance.from_scenario(scenario)
    bodies = [m.mesh for m in geometry.scene_meshes(scenario, standoff(scenario))]
    whole = geometry.ClearanceField(bodies)
    rng = np.random.default_rng(5)
    surface = np.concatenate([b.sample(300, seed=i) for i, b in enumerate(bodies)])
    points = np.concatenate([surface + rng.normal(scale=0.05, size=surface.shape),     # straddling the surfaces
                             rng.uniform([-3.5, -3.5, 0.0], [3.5, 3.5, 2.5], size=(600, 3))])
    reach = 0.05
    rows, distance, outward = guidance._guard.nearest(points, reach)
    expected, expected_out = whole.nearest(points)
    within = np.nonzero(expected < reach)[0]
    assert len(within) > 500 and np.isin(within, rows).all()       # nobody within reach is ruled out
    np.testing.assert_allclose(distance, expected[rows], atol=1e-12)
    np.testing.assert_allclose(outward[np.isin(rows, within)], expected_out[rows[np.isin(rows, within)]], atol=1e-9)
    assert len(rows) < 0.7 * len(points)                           # and the hulls rule most of the far ones out


def test_flow_panel_size_meshes_only_the_grown_bodies_coarser():
    fine = _one_box_scenario(standoff_margin=0.1)
    coarse = _one_box_scenario(standoff_margin=0.1, flow_panel_size=0.6)
    real = geometry.scene_meshes(coarse)
    assert len(real[0].mesh.faces) == len(geometry.scene_meshes(fine)[0].mesh.faces)   # the real box as before
    grown = geometry.scene_meshes(coarse, standoff(coarse))[0].mesh
    edges = np.linalg.norm(np.diff(grown.triangles[:, [0, 1, 2, 0]], axis=1), axis=2)
    assert 0.4 < edges.max() <= 0.6 + 1e-9
    g_fine, g_coarse = Guidance.from_scenario(fine), Guidance.from_scenario(coarse)
    assert len(g_coarse.triangles) < len(g_fine.triangles) / 2.5   # (0.6 / 0.3)^2 = 4 on the faces, less at the edges
    # the same grown box, fewer panels: the commands around it stay close
    x = np.array([[-1.4, 0.1, 0.6], [0.0, -1.0, 1.0], [1.2, 0.5, 1.6]])
    goals = np.array([[3.0, 0.0, 0.6], [0.0, 3.0, 1.0], [-3.0, 0.0, 1.0]])
    a, b = g_fine.commands(x, goals, interact=False), g_coarse.commands(x, goals, interact=False)
    cosine = np.einsum("nd,nd->n", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    assert np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max() < 3.0


def test_the_solver_is_cached_on_disk_per_scene_and_config(tmp_path, monkeypatch):
    monkeypatch.setenv("PGFLOW_CACHE_DIR", str(tmp_path))
    scenario = _one_box_scenario(solver="coupled")
    x = np.array([[-1.4, 0.1, 0.6]])
    goals = np.array([[3.0, 0.0, 0.6]])
    first = Guidance.from_scenario(scenario).commands(x, goals)
    entries = sorted((tmp_path / "guidance").glob("*.npz"))
    assert len(entries) == 1
    again = Guidance.from_scenario(scenario)
    np.testing.assert_array_equal(again.commands(x, goals), first)        # a hit answers bit for bit the same
    assert sorted((tmp_path / "guidance").glob("*.npz")) == entries
    Guidance.from_scenario(_one_box_scenario(solver="coupled", ground=False))
    assert len(list((tmp_path / "guidance").glob("*.npz"))) == 2       # another config, another entry
    monkeypatch.setenv("PGFLOW_CACHE_DIR", "off")
    np.testing.assert_array_equal(Guidance.from_scenario(scenario).commands(x, goals), first)


@pytest.mark.parametrize("ground", [True, False])
def test_few_vehicles_onsets_equal_the_chunked_product_form(ground, monkeypatch):
    from pgflow_cli.guidance import onsets

    rng = np.random.default_rng(11)
    x = rng.uniform([-4, -4, 0.2], [4, 4, 2.5], size=(20, 3))
    x[3] = x[2] + [0.1, 0.0, 0.0]                 # closer than contact: the strength is capped
    x[5] = x[4]                                   # coincident: nothing from each other
    goals = rng.uniform([-4, -4, 0.5], [4, 4, 2.0], size=(20, 3))
    radii = rng.uniform(0.1, 0.2, size=20)
    config = GuidanceConfig(ground=ground, vehicle_strength=1.3)
    direct = onsets.Onsets(x, goals, config, radii)
    monkeypatch.setattr(onsets, "DIRECT_VEHICLES", 0)
    chunked = onsets.Onsets(x, goals, config, radii)
    np.testing.assert_allclose(direct.vehicles, chunked.vehicles, rtol=1e-12, atol=0)
    np.testing.assert_allclose(direct.vehicle_flow, chunked.vehicle_flow, rtol=1e-9,
                               atol=1e-12 * np.abs(chunked.vehicle_flow).max())
    assert direct.vehicles[2, 3] == pytest.approx(1.3 / (radii[2] + radii[3]) ** 3)
    assert np.all(np.diag(direct.vehicles) == 0.0)
