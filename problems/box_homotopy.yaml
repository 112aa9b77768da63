# Box pushing through a column of three obstacles between start and goal: passing above, between
# (two gaps) or below them gives several homotopy classes of near-equal length (the two middle
# gaps are the shortest and mirror each other). Tests the k-shortest-paths-in-distinct-homotopy-
# classes seeds and keeping the best of several CHDDP solutions.
name: box_homotopy
system: box_pushing
system_params: {width: 0.5, length: 0.5, max_speed: 0.5, motion_cone_deg: 70}
dt: 0.1
horizon: 240
workspace: [[0, 0], [10, 10]]
start: [1.5, 5.0, 0.0]
goal: [8.5, 5.0, 0.0]
obstacles:
  - [[4.4, 4.3], [5.6, 4.3], [5.6, 5.7], [4.4, 5.7]]       # on the straight line
  - [[4.4, 1.6], [5.6, 1.6], [5.6, 2.8], [4.4, 2.8]]
  - [[4.4, 7.2], [5.6, 7.2], [5.6, 8.4], [4.4, 8.4]]
