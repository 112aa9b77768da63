# Box pushing around a U-shaped (non-convex) obstacle whose opening faces the start: the
# straight line from start to goal runs into the pocket (a local minimum for methods that
# ignore clutter). Tests non-convex obstacles in the environment, the visibility graph and the
# IRIS decomposition around a concave pocket.
name: box_nonconvex
system: box_pushing
system_params: {width: 0.5, length: 0.5, max_speed: 0.5, motion_cone_deg: 70}
dt: 0.1
horizon: 240
workspace: [[0, 0], [10, 10]]
start: [1.5, 5.0, 0.0]
goal: [7.5, 5.0, 0.0]
obstacles:
  - [[4.0, 3.4], [5.6, 3.4], [5.6, 6.6], [4.0, 6.6], [4.0, 5.9], [4.9, 5.9], [4.9, 4.1], [4.0, 4.1]]
