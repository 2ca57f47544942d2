# @package _global_
# Zero-shot pick & place (Table S4 on top of S3). The original code turns shift_elites off here (method.md D5).
task:
  name: pick_and_place
  env: construction
  num_objects: 5
  episode_length: 400
  seed: 61743
  reward_form: paper  # paper | original (the original code's cost form, method.md §14)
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
  cost_along_trajectory: best
  profile: paper             # paper | original (method.md §14: the published numbers used original)
