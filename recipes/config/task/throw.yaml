# @package _global_
# Zero-shot throw (Table S4 on top of Table S3; counts and lengths of the original configs).
task:
  name: throw
  env: construction
  num_objects: 4
  episode_length: 200
  seed: 0          # the original leaves it unset
  reward_form: paper  # paper | original (the original code's cost form, method.md §14)
planner:
  planning_horizon: 35
  num_samples: 128
  num_elites: 10
  iterations: 3
  noise_beta: 2.0
  init_std: 0.5
  momentum: 0.1
  keep_elites: true
  shift_elites: true
  fraction_elites_reused: 0.3
  use_mean_actions: true
  cost_along_trajectory: sum
  profile: paper             # paper | original (method.md §14: the published numbers used original)
