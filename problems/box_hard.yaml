# Box pushing, hard: a recreation of the third (densest) cluttered environment of the CHDDP paper.
# Eight obstacles on a 2.2 m lattice -- blocks, diamonds and walls joined to the workspace edges --
# leave corridors only 1.2-1.3 m wide (the box's circumscribed diameter is 0.71 m); the goal sits
# in a pocket closed by two walls and asks for a reversed heading. Tests many homotopy classes,
# frequent face switches and tight region containment. About 8.3 m along the shortest seed.
name: box_hard
system: box_pushing
system_params: {width: 0.5, length: 0.5, max_speed: 0.5, motion_cone_deg: 70}
dt: 0.1
horizon: 260
workspace: [[0, 0], [10, 10]]
start: [1.0, 1.0, 0.0]
goal: [6.6, 6.6, 3.1416]
obstacles:
  - [[1.75, 1.75], [2.65, 1.75], [2.65, 2.65], [1.75, 2.65]]   # block
  - [[4.4, 1.55], [4.95, 2.1], [4.4, 2.65], [3.85, 2.1]]       # diamond
  - [[6.15, 0.0], [7.05, 0.0], [7.05, 2.65], [6.15, 2.65]]     # wall from the bottom edge
  - [[0.0, 3.95], [2.65, 3.95], [2.65, 4.85], [0.0, 4.85]]     # wall from the left edge
  - [[4.4, 3.85], [4.95, 4.4], [4.4, 4.95], [3.85, 4.4]]       # diamond
  - [[6.15, 3.95], [10.0, 3.95], [10.0, 4.85], [6.15, 4.85]]   # wall from the right edge
  - [[1.75, 6.15], [2.65, 6.15], [2.65, 7.05], [1.75, 7.05]]   # block
  - [[3.95, 6.15], [4.85, 6.15], [4.85, 10.0], [3.95, 10.0]]   # wall from the top edge
