# Paper flight test 1 (section IV.1): one hexagonal building, two drones.
# Red flies (-4, 2, 1) -> (4, 2, 1) and back, blue the mirror image, so they meet head-on
# at the building. Demonstrates 3D avoidance: the 1.4 m building can be passed around
# or flown over (in the paper red climbs over it while blue passes south of it).
name: paper-s1-hexagon
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
  mocap: {server: 192.168.1.240, local: 192.168.1.100, multicast: true, up_axis: y}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: hex, shape: prism, sides: 6, radius: 0.55, height: 1.4, center: [0, 2, 0], yaw_deg: 0}
drones:
  - {name: red, start: [-4, 2, 1], goals: [[4, 2, 1], [-4, 2, 1]], tello: {ip: 192.168.1.61}, rigid_body: 1}
  - {name: blue, start: [4, 2, 1], goals: [[-4, 2, 1], [4, 2, 1]], tello: {ip: 192.168.1.62}, rigid_body: 2}
