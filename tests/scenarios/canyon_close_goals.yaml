# Issue 12's close-goals deadlock: three drones fly east through a 1.2 m canyon between two
# 6 m blocks; red's and green's goals lie 0.36 m apart past the exit (radii 0.15 each: 0.30 m
# at contact). With the paper's law alone both hovered ~0.4 m short of their goals for 100 s,
# each one's source (1/d^3) beating the other's goal sink (-d^3) near the goals.
name: canyon-close-goals
arena: {bounds: [[-5, -3, 0], [5, 3, 3]]}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.3, ground: true}
sim: {duration_s: 100}
buildings:
  - {name: north, shape: box, size: [6.0, 1.0, 2.0], center: [0, 1.1, 0]}
  - {name: south, shape: box, size: [6.0, 1.0, 2.0], center: [0, -1.1, 0]}
drones:
  - {name: red, start: [-4.0, 0.3, 1.0], goals: [[3.8, 0.18, 1.0]]}
  - {name: green, start: [-4.0, -0.3, 1.0], goals: [[3.8, -0.18, 1.0]]}
  - {name: blue, start: [-4.5, 0.0, 1.4], goals: [[4.5, 0.0, 1.4]]}
