# @package _global_
# PLAYGROUND free play (Tables S1-S3, S7).
env:
  name: playground
  objects: [cube, cube_light, cylinder, pyramid]
  episode_length: 200
  episodes_per_iteration: 10
  iterations: 250
planner:
  planning_horizon: 30
  num_samples: 128
  num_elites: 10
  iterations: 3
  noise_beta: 3.5
  init_std: 0.8
  momentum: 0.1
  keep_elites: false
  shift_elites: false
  fraction_elites_reused: 0.3
  use_mean_actions: true
  cost_along_trajectory: sum
  profile: paper             # paper | original (method.md §14: the published numbers used original)
model_sizes:
  gnn: {hidden: 64, lr: 1.0e-4, weight_decay: 5.0e-5, batch_size: 125, epochs: 25, normalizer: running}
  mlp: {hidden: 128, lr: 1.0e-4, weight_decay: 5.0e-5, batch_size: 128, epochs: 50, normalizer: running}
