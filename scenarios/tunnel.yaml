# Fly through a tunnel: a 2 m long block with a 1 m x 1 m passage along x from the ground up.
# Red flies through it at 0.5 m, blue the opposite way 1.5 m higher, over its 1.4 m roof.
# Demonstrates a long enclosed passage (walls 0.3 m, roof 0.4 m thick) and the ground
# plane as a wall under it.
name: tunnel
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: tunnel, shape: tunnel, size: [2.0, 1.6, 1.4], opening: [1.0, 1.0], center: [0, 0, 0], yaw_deg: 0}
drones:
  - {name: red, start: [-3.5, 0, 0.5], goals: [[3.5, 0, 0.5], [-3.5, 0, 0.5]]}
  - {name: blue, start: [3.5, 0, 2.0], goals: [[-3.5, 0, 2.0], [3.5, 0, 2.0]]}
