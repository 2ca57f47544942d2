# @package _global_
# CONSTRUCTION free play (Tables S1-S3, S7). init_std is the paper's 0.5; the
# original code's configs use 0.8 (method.md D4): `planner.init_std=0.8`.
env:
  name: construction
  num_blocks: 4
  episode_length: 100
  episodes_per_iteration: 20
  iterations: 300
planner:
  planning_horizon: 30
  num_samples: 128
  num_elites: 10
  iterations: 3
  noise_beta: 3.5
  init_std: 0.5
  momentum: 0.1
  keep_elites: true
  shift_elites: true
  fraction_elites_reused: 0.3
  use_mean_actions: true
  cost_along_trajectory: sum
  profile: paper             # paper | original (method.md §14: the published numbers used original)
model_sizes:
  gnn: {hidden: 128, lr: 1.0e-5, weight_decay: 1.0e-3, batch_size: 125, epochs: 25, normalizer: full_buffer}
  mlp: {hidden: 256, lr: 1.0e-4, weight_decay: 5.0e-5, batch_size: 256, epochs: 50, normalizer: full_buffer}
