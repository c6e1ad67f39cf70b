# Paper flight test 2 (section IV.2): a gate on the drones' path, two drones swapping sides.
# Same missions as test 1: red (-4, 2, 1) -> (4, 2, 1) and back, blue the mirror image.
# Demonstrates flying THROUGH an obstacle: the gate is one closed solid whose 1.4 m x 1.6 m
# opening (yaw 0: the passage runs along x, the drones' direction) fits both drones, so they
# can cross inside it (one dives, one climbs) or go over it.
name: paper-s2-gate
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
  mocap: {server: 192.168.1.240, local: 192.168.1.100, multicast: true, up_axis: y}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: gate, shape: gate, width: 1.4, height: 1.6, thickness: 0.3, depth: 0.4, center: [0, 2, 0], yaw_deg: 0}
drones:
  - {name: red, start: [-4, 2, 1], goals: [[4, 2, 1], [-4, 2, 1]], tello: {ip: 192.168.1.61}, rigid_body: 1}
  - {name: blue, start: [4, 2, 1], goals: [[-4, 2, 1], [4, 2, 1]], tello: {ip: 192.168.1.62}, rigid_body: 2}
