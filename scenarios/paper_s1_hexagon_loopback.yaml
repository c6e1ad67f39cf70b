# Loopback twin of paper_s1_hexagon.yaml for rehearsing `pgflow fly` without hardware:
#   terminal 1:  pgflow arena scenarios/paper_s1_hexagon_loopback.yaml
#   terminal 2:  pgflow fly scenarios/paper_s1_hexagon_loopback.yaml --yes
# Same arena, building, drones and missions; the Motive server and the Tellos are on
# 127.0.0.x, where `pgflow arena` impersonates them. Unicast, because multicast on the
# loopback interface is not available on every machine.
name: paper-s1-hexagon-loopback
arena:
  bounds: [[-4.5, -4.5, 0], [4.5, 4.5, 4]]
  mocap: {server: 127.0.0.110, local: 127.0.0.111, multicast: false, up_axis: y}
guidance: {rate_hz: 40, speed: 0.5, arrival_radius: 0.15, panel_size: 0.25, ground: true}
buildings:
  - {name: hex, shape: prism, sides: 6, radius: 0.55, height: 1.4, center: [0, 2, 0], yaw_deg: 0}
drones:
  - {name: red, start: [-4, 2, 1], goals: [[4, 2, 1], [-4, 2, 1]], tello: {ip: 127.0.0.112}, rigid_body: 1}
  - {name: blue, start: [4, 2, 1], goals: [[-4, 2, 1], [4, 2, 1]], tello: {ip: 127.0.0.113}, rigid_body: 2}
