"""Scenario files: YAML -> frozen, typed models (ENU metres, z up, degrees), checked and located.

- :mod:`~pgflow_cli.scenario.models`: the pydantic models (imports nothing else of pgflow's);
- :mod:`~pgflow_cli.scenario.load`: the YAML source, key lines and error text
  (:class:`ScenarioError`: ``<file>:<line>: <key path>: <problem>``);
- :mod:`~pgflow_cli.scenario.checks`: checks across blocks and against the
  meshes, and :func:`load_scenario` / :func:`load_scene`, which run them all.
"""

from pgflow_cli.scenario.checks import Scene, load_scenario, load_scene
from pgflow_cli.scenario.load import ScenarioError, ScenarioWarning
from pgflow_cli.scenario.models import (Arena, Box, Building, Cylinder, Drone, FlyConfig, Gate, GuidanceConfig,
                                        MeshFile, Mocap, Motion, Point, Prism, RandomWalkMotion, RandomWalkTarget,
                                        RigidBodyTarget, Scenario, SimConfig, Target, TelloLink, Torus, Tunnel, WaypointMotion, WaypointTarget,
                                        motion, scenario_json_schema, standoff)

__all__ = ["Arena", "Box", "Building", "Cylinder", "Drone", "FlyConfig", "Gate", "GuidanceConfig", "MeshFile",
           "Mocap", "Motion", "Point", "Prism", "RandomWalkMotion", "RandomWalkTarget", "RigidBodyTarget", "Scenario", "ScenarioError", "ScenarioWarning", "Scene",
           "SimConfig", "Target", "TelloLink", "Torus", "Tunnel", "WaypointMotion", "WaypointTarget", "load_scenario",
           "load_scene", "motion", "scenario_json_schema", "standoff"]
