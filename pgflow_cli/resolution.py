"""What the automatic grown-body panel size costs in command direction, against a solve at half its size.

:func:`direction_errors` builds a scenario's guidance twice, at its
``guidance.flow_panel_size`` and at a finer reference (every body at
``refine`` times the finest size the scene uses, solver ``coupled``), and returns the angle
between the two commands at sample points: along each drone's legs (start to
goal, goal to goal) with seeded sideways and vertical offsets, outside every
grown body by at least the guard distance. The drones' own sources are left
out (``interact=False``): what is compared is the buildings' answer.
"""

from __future__ import annotations

import numpy as np

from pgflow_cli.bench import angle_deg

#: Sample points per drone leg, and how far (m) they stray sideways and up from the straight leg.
LEG_POINTS = 60
LEG_SPREAD_M = 0.6


def leg_points(scenario, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(positions (m, 3), goals (m, 3)): seeded points near each drone's legs, each with the goal it flies to."""
    rng = np.random.default_rng(seed)
    low, high = (np.array(b, dtype=float) for b in scenario.arena.bounds)
    positions, goals = [], []
    for drone in scenario.drones:
        stops = [np.array(drone.start, dtype=float)] + [np.array(g, dtype=float) for g in (drone.goals or [])]
        for a, b in zip(stops[:-1], stops[1:]):
            t = rng.uniform(0.0, 1.0, LEG_POINTS)[:, None]
            x = a + t * (b - a) + rng.uniform(-LEG_SPREAD_M, LEG_SPREAD_M, (LEG_POINTS, 3))
            positions.append(np.clip(x, low + 0.05, high - 0.05))
            goals.append(np.repeat(b[None], LEG_POINTS, axis=0))
    if not positions:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(positions), np.concatenate(goals)


def direction_errors(scenario, refine: float = 0.5, seed: int = 0) -> tuple[np.ndarray, dict]:
    """(angles (m,) degrees, facts): commands at ``scenario``'s flow panel size against a ``refine`` x finer solve.

    facts: the panel counts of both solves and their panel sizes, m.
    """
    from pgflow_cli.geometry import ClearanceField, scene_meshes
    from pgflow_cli.guidance import Guidance
    from pgflow_cli.scenario import standoff

    margin = standoff(scenario)
    meshes = scene_meshes(scenario, margin)
    finest = min(m.panel_size for m in meshes)
    # the reference couples every body with every other whatever its size (auto would take the scale mode)
    fine_config = scenario.guidance.model_copy(update={"flow_panel_size": refine * finest, "solver": "coupled"})
    fine_scenario = scenario.model_copy(update={"guidance": fine_config})
    fine_meshes = scene_meshes(fine_scenario, margin)
    x, g = leg_points(scenario, seed)
    if not len(x):
        raise ValueError(f"scenario {scenario.name!r}: no drone has goals to measure the command direction along")
    outside = ClearanceField([m.mesh for m in fine_meshes])(x) > scenario.guidance.guard_distance
    x, g = x[outside], g[outside]
    commands = []
    for s, grown in ((scenario, meshes), (fine_scenario, fine_meshes)):
        guidance = Guidance.from_scenario(s, grown)
        with guidance.threads():
            commands.append(guidance.commands(x, g, interact=False))
    moving = (np.linalg.norm(commands[0], axis=1) > 0) & (np.linalg.norm(commands[1], axis=1) > 0)
    facts = {"panels": sum(len(m.mesh.faces) for m in meshes), "reference_panels": sum(len(m.mesh.faces) for m in fine_meshes),
             "panel_m": sorted({round(m.panel_size, 4) for m in meshes}), "reference_panel_m": refine * finest}
    return angle_deg(commands[0][moving], commands[1][moving]), facts
