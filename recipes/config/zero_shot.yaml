# CEE-US zero-shot downstream tasks (extrinsic phase) with a trained ensemble.
# Planner settings are the paper's Table S4 per task, on top of Table S3.
defaults:
  - _self_
  - env: construction
  - task: stack

checkpoint: ???          # a free-play run directory or a checkpoint file
episodes: 100
seed: ${task.seed}      # the paper's evaluation seed of the task
device: auto
num_threads: null
num_objects: null        # null: the paper's count for the task (blocks in CONSTRUCTION, objects in PLAYGROUND)
video: false
video_steps: 200
planner:                # the options beyond Tables S3/S4 (the env / task groups set those)
  execute: null                   # null: from use_mean_actions; mean | best
  add_mean_sample: null           # null: per profile (method.md D1)
  best_skip_first: null           # null: per profile (D3)
  shift_mean: true                # D6
  shift_mode: overwrite           # overwrite | append (D7)
  elite_std_over_ensemble_copies: null  # D8
  std_ddof: 1
  population_decay: 1.0           # D22 (official iCEM decays the population)
  noise_normalization: original   # original | unit
  compile: true                   # torch.compile the imagined step (CPU: ~2x faster planning after a 20-30 s compile; eager if compiling fails); false: eager
  matmul_dtype: float32           # bfloat16: the world model's hidden GEMMs in bf16 while planning (not the paper's)
output_dir: runs/zero_shot/${task.name}_${now:%Y%m%d-%H%M%S}

hydra:
  run:
    dir: ${output_dir}
  sweep:
    dir: ${output_dir}
    subdir: ${hydra.job.num}
  output_subdir: .hydra
  job:
    chdir: false
