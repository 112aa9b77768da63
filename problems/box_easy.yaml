# Box pushing, easy: a recreation of the first (sparse) cluttered environment of the CHDDP paper.
# Three well-separated blocks, the straight start-goal line is blocked by one of them; every
# corridor is >= 1.4 m wide. Tests the basic pipeline (regions, seed, HDDP mode sequence, CHDDP)
# and a heading change of 90 degrees. Straight-line distance 7.4 m, about 8 m along the seed.
name: box_easy
system: box_pushing
system_params: {width: 0.5, length: 0.5, max_speed: 0.5, motion_cone_deg: 70}
dt: 0.1
horizon: 220
workspace: [[0, 0], [10, 10]]
start: [1.5, 1.5, 0.0]
goal: [7.0, 6.5, 1.5708]
obstacles:
  - [[3.0, 2.6], [4.4, 2.6], [4.4, 4.0], [3.0, 4.0]]
  - [[5.8, 3.2], [7.2, 3.2], [7.2, 4.4], [5.8, 4.4]]
  - [[2.0, 5.6], [3.4, 5.6], [3.4, 7.0], [2.0, 7.0]]
