# Dubins car with gears, parallel-ish parking: the goal is behind the car, with the same heading,
# at the bottom of a narrow bay (1.0 m wide for a 0.3 m wide, 0.6 m long car) that opens to the
# right. Driving in forwards ends with the wrong heading, so the car must select the reverse gear
# and back in along an S-curve (minimum turning radius 1 m). Tests mode selection of a gear with
# negative speed.
name: dubins_parking
system: dubins_gears
system_params: {gears: [1.0, 0.5, -0.5], max_curvature: 1.0, length: 0.6, width: 0.3}
dt: 0.1
horizon: 120
workspace: [[0, 0], [7, 5]]
start: [5.0, 3.5, 0.0]
goal: [1.2, 2.0, 0.0]
goal_tolerance: [0.1, 0.1, 0.15]
obstacles:
  - [[0.0, 0.0], [2.3, 0.0], [2.3, 1.5], [0.0, 1.5]]       # bay: lower side
  - [[0.0, 2.5], [2.3, 2.5], [2.3, 5.0], [0.0, 5.0]]       # bay: upper side
