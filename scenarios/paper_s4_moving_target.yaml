# Paper flight test 4 (section IV.4): three drones follow ONE target that moves randomly
# but reproducibly (a seeded random walk) through a cluttered arena.
# Red and green take off from building roofs (their start is the roof height plus 0.25 m,
# more than a drone radius above it), blue from low above the floor. Demonstrates guidance
# towards a moving goal: high drones tend to pass over obstacles, the low one through the gate.
name: paper-s4-moving-target
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
  mocap: {server: 192.168.1.240, local: 192.168.1.100, multicast: true, up_axis: y}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: red-roof, shape: box, size: [0.8, 0.8, 1.0], center: [-3.0, -3.0, 0]}
  - {name: green-roof, shape: box, size: [0.8, 0.8, 1.2], center: [-3.0, 3.0, 0]}
  # the gate east of the centre; its passage runs east-west
  - {name: gate, shape: gate, width: 1.4, height: 1.6, thickness: 0.3, depth: 0.4, center: [2.0, 0, 0], yaw_deg: 0}
  - {name: hex, shape: prism, sides: 6, radius: 0.45, height: 1.2, center: [0.5, -2.5, 0]}
drones:
  - {name: red, start: [-3.0, -3.0, 1.25], follow: star, tello: {ip: 192.168.1.61}, rigid_body: 1}
  - {name: blue, start: [-3.8, 0, 0.5], follow: star, tello: {ip: 192.168.1.62}, rigid_body: 2}
  - {name: green, start: [-3.0, 3.0, 1.45], follow: star, tello: {ip: 192.168.1.63}, rigid_body: 3}
# the walk keeps 1 m from the walls: the three followers ring the target about 0.9 m apart
# (they repel each other), and guidance has no term for the arena walls
sim: {target_margin_m: 1.0}
targets:
  # slower than the drones (0.5 m/s) so that they can keep up
  - {name: star, kind: random_walk, start: [0, 0, 1], speed: 0.25, seed: 4, hold_s: 6}
