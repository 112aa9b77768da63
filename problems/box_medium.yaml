# Box pushing, medium: a recreation of the second cluttered environment of the CHDDP paper.
# Five blocks (one a wall rising from the bottom edge) with corridors 1.2-1.6 m wide; the box
# must weave between them and arrive rotated by 90 degrees. Tests mode switching in clutter
# and the stage-2 region constraint in moderately narrow passages.
name: box_medium
system: box_pushing
system_params: {width: 0.5, length: 0.5, max_speed: 0.5, motion_cone_deg: 70}
dt: 0.1
horizon: 250
workspace: [[0, 0], [10, 10]]
start: [1.5, 1.5, 0.0]
goal: [7.5, 7.0, 1.5708]
obstacles:
  - [[3.0, 0.0], [3.8, 0.0], [3.8, 3.0], [3.0, 3.0]]       # wall from the bottom edge
  - [[5.0, 2.2], [6.4, 2.2], [6.4, 3.4], [5.0, 3.4]]
  - [[1.6, 4.2], [3.4, 4.2], [3.4, 5.2], [1.6, 5.2]]
  - [[4.6, 4.6], [5.8, 4.6], [5.8, 6.0], [4.6, 6.0]]
  - [[7.6, 3.6], [8.8, 3.6], [8.8, 5.4], [7.6, 5.4]]
