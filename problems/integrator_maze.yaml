# Hybrid integrator (a point with 8 direction modes, speed <= 1 m/s), maze: two walls make a
# zig-zag corridor from the bottom-left to the top-right corner. Point system (no footprint),
# state (x, y); linear in each mode, so the MIQP is exact and measures CHDDP's optimality gap.
name: integrator_maze
system: hybrid_integrator
system_params: {modes: 8, max_speed: 1.0}
dt: 0.1
horizon: 200
workspace: [[0, 0], [6, 6]]
start: [0.6, 0.6]
goal: [5.4, 5.4]
obstacles:
  - [[0.0, 1.85], [4.2, 1.85], [4.2, 2.15], [0.0, 2.15]]   # lower wall, gap on the right
  - [[1.8, 3.85], [6.0, 3.85], [6.0, 4.15], [1.8, 4.15]]   # upper wall, gap on the left
