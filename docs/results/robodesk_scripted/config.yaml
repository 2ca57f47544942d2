seed: 0
device: auto
num_threads: 1
video: false
video_steps: 100
planner:
  planning_horizon: 30
  num_samples: 64
  num_elites: 5
  iterations: 3
  noise_beta: 3.5
  init_std: 0.8
  momentum: 0.1
  keep_elites: true
  shift_elites: true
  fraction_elites_reused: 0.3
  use_mean_actions: true
  cost_along_trajectory: sum
  profile: original
  execute: null
  add_mean_sample: null
  best_skip_first: null
  shift_mean: true
  shift_mode: overwrite
  elite_std_over_ensemble_copies: null
  std_ddof: 1
  population_decay: 1.0
  noise_normalization: original
  compile: true
  matmul_dtype: float32
output_dir: /work/main/runs/cee_us/robodesk_scripted
env:
  name: robodesk
  episode_length: 200
  episodes_per_iteration: 20
  iterations: 4
  num_envs: 1
model:
  name: gnn
  hidden: 256
  num_layers: 2
  ensemble_size: 5
  init: original_untruncated
  train:
    lr: 1.0e-05
    weight_decay: 0.001
    batch_size: 250
    epochs: 20
    normalizer_mode: running
    adam_eps: 0.0001
    compile: true
    num_threads: null
  message_passing_rounds: 1
policy: scripted
resume: auto
logger: csv
wandb:
  project: ceeus_torchrl
  mode: online
checkpoint_every: 1
plot_every: 4
heatmap_every: 0
heatmap_bin_size: null
wall_check: original
heldout_episodes: 50
heldout_seed: 10
intrinsic_reward:
  name: disagreement
  disagreement: std
  space: raw
collector:
  name: single
  workers: 1
  worker_threads: 1
ray:
  address: null
