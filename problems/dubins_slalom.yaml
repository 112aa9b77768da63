# Dubins car with gears, slalom: three thin gates alternate from the bottom and top edges, so the
# car must weave forwards (turning radius 1 m) at up to 1 m/s. Tests forward driving with
# curvature limits around obstacles and the choice of the fast gear.
name: dubins_slalom
system: dubins_gears
system_params: {gears: [1.0, 0.5, -0.5], max_curvature: 1.0, length: 0.6, width: 0.3}
dt: 0.1
horizon: 180
workspace: [[0, 0], [13, 5]]
start: [1.0, 2.5, 0.0]
goal: [12.0, 2.5, 0.0]
obstacles:
  - [[3.3, 0.0], [3.7, 0.0], [3.7, 2.6], [3.3, 2.6]]       # gate 1 from the bottom: pass above
  - [[6.3, 2.4], [6.7, 2.4], [6.7, 5.0], [6.3, 5.0]]       # gate 2 from the top: pass below
  - [[9.3, 0.0], [9.7, 0.0], [9.7, 2.6], [9.3, 2.6]]       # gate 3 from the bottom: pass above
