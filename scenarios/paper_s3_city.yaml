# Paper flight test 3 (section IV.3): a small city of six obstacles (the gate of test 2 among
# them) and three drones on crossing missions at 1 m:
#   red   from the southeast through the northwest quadrant and back, past the gate and the tower,
#   blue  from the northeast through the southwest quadrant and back, past the hexagon and the silo,
#   green patrols from the south to the north of the arena and back (around or over two blocks).
# Demonstrates many vehicles avoiding each other and the buildings at once; the three
# paths all cross near the arena centre.
name: paper-s3-city
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
  mocap: {server: 192.168.1.240, local: 192.168.1.100, multicast: true, up_axis: y}
# 0.3 m panels resolve the gate's 0.3 m walls; guidance solves the bodies grown by 0.25 m, whose walls are
# 0.8 m thick, at 0.5 m panels: 1154 panels instead of 2598 (the solve per step costs their square). Measured
# over this flight against 0.15 m flow panels: median command direction 0.37 deg off (0.21 at 0.3 m panels),
# and the same paths, clearances and separations to within 1.5 cm
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.3, flow_panel_size: 0.5, ground: true}
buildings:
  # the gate stands across red's diagonal path; yaw 135 turns its passage to run northwest
  - {name: gate, shape: gate, width: 1.4, height: 1.6, thickness: 0.3, depth: 0.4, center: [1.6, -1.6, 0], yaw_deg: 135}
  - {name: hex, shape: prism, sides: 6, radius: 0.45, height: 1.2, center: [2.0, 2.0, 0]}
  - {name: silo, shape: cylinder, radius: 0.35, height: 1.6, center: [-2.0, -2.0, 0]}
  - {name: tower, shape: box, size: [0.7, 0.7, 1.5], center: [-1.9, 1.9, 0], yaw_deg: 45}
  - {name: north-block, shape: box, size: [0.9, 0.5, 1.0], center: [0, 2.6, 0]}
  - {name: south-block, shape: box, size: [0.9, 0.5, 1.1], center: [-0.2, -2.9, 0]}
drones:
  - {name: red, start: [3.5, -3.5, 1], goals: [[-3.5, 3.5, 1], [3.5, -3.5, 1]], tello: {ip: 192.168.1.61}, rigid_body: 1}
  - {name: blue, start: [3.5, 3.5, 1], goals: [[-3.5, -3.5, 1], [3.5, 3.5, 1]], tello: {ip: 192.168.1.62}, rigid_body: 2}
  - {name: green, start: [0, -4, 1], goals: [[0, 4, 1], [0, -4, 1]], tello: {ip: 192.168.1.63}, rigid_body: 3}
