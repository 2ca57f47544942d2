# @package _global_
# Every loop tiny: a whole run takes seconds on a CPU (it shows the workflow, not results).
env:
  episode_length: 10
  episodes_per_iteration: 2
  iterations: 2
planner_options:
  compile: false        # a tiny demo: not worth the 20-30 s compile
planner:
  planning_horizon: 5
  num_samples: 16
  num_elites: 4
  iterations: 2
model:
  train:
    epochs: 2
    compile: false      # likewise
checkpoint_every: 1
plot_every: 1
heatmap_bin_size: 0.5   # heatmap_every=N: coarse heatmaps
heldout_episodes: 1
video_steps: 10
