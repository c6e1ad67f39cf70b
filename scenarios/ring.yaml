# Fly through a ring: a torus centred 1.5 m up with its axis along x, the flight direction.
# The hole (0.45 m radius inside the tube) passes a Tello (0.15 m radius) with room to
# spare. Demonstrates a closed obstacle with a through-hole, which 2D cross-sections cannot
# model: the straight line through the ring is free, the tube around it is not.
name: ring
arena: {bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: ring, shape: torus, major_radius: 0.6, minor_radius: 0.15, center: [0, 0, 1.5], axis: [1, 0, 0]}
drones:
  - {name: red, start: [-3.5, 0, 1.5], goals: [[3.5, 0, 1.5], [-3.5, 0, 1.5]]}
