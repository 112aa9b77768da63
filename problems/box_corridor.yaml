# Box pushing, corridor (in the spirit of the SPEC's example): a wall rising from the bottom
# edge leaves a 1.6 m gap at the top, forcing a detour over it; the box arrives rotated by 90
# degrees. A quick smoke test of the whole pipeline (about 6.5 m along the seed path).
name: box_corridor
system: box_pushing
dt: 0.1
horizon: 220
workspace: [[0, 0], [8, 6]]
start: [2.0, 2.5, 0.0]
goal: [6.0, 2.5, 1.5708]
obstacles:
  - [[3.6, 0.0], [4.4, 0.0], [4.4, 4.4], [3.6, 4.4]]
