# Example sweep (chddp sweep studies/motion_cone.yaml): how the pushing motion cone (SPEC 3.1,
# phi_max; the paper uses 70 degrees) and the cost per face switch change CHDDP's plans on two
# paper-style box-pushing maps. A narrower cone turns the box more slowly, so plans need more
# face switches; a switch cost trades them against control effort.
# Problem paths are relative to this file. Run on a Dask cluster with --scheduler ADDRESS.
name: motion_cone
problems: [../problems/box_easy.yaml, ../problems/box_medium.yaml]
methods: [chddp]
seeds: [0]
time_limit: 120              # seconds per job, handed to the method
timeout: 600                 # hard limit per job (local processes): the worker is stopped
parameters:
  system_params.motion_cone_deg: [40, 55, 70, 85]
  mode_switch_cost: [0.0, 5.0]
