# Issue 12's robustness suite: 200 seeded random fair scenes (pgflow_cli/families.py: a 10 x 10 x 4 m
# arena, 1-7 buildings, 2-8 drones of radius 0.15 crossing it, panel size 0.3, speed 0.5), each flown
# once by `pgflow sim`; clean = exit 0 (every goal reached, no collision, no geofence breach).
#     pgflow sweep scenarios/sweeps/robustness.yaml --workers 1 --out sweeps
name: robustness
family: {name: fair, buildings: [1, 7], drones: [2, 8]}
runs: 200
seed: 12
