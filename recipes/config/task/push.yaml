# @package _global_
# Zero-shot push (Table S4 on top of Table S3). With 6 objects the original runs 700 steps.
task:
  name: push
  env: playground
  num_objects: 4
  episode_length: null  # null: 500 steps, 700 with more than 5 objects (the original push4 / push6)
  seed: 2775251499
  reward_form: paper  # paper | original (the original code's cost form, method.md §14)
  success_form: paper  # paper: L2 < 0.35 | original: the 0.35 box (0.40 above 5 objects) of the published rates
planner:
  planning_horizon: 40
  num_samples: 128
  num_elites: 10
  iterations: 3
  noise_beta: 3.5
  init_std: 0.8
  momentum: 0.1
  keep_elites: true
  shift_elites: true
  fraction_elites_reused: 0.3
  use_mean_actions: true
  cost_along_trajectory: sum
  profile: paper             # paper | original (method.md §14: the published numbers used original)
