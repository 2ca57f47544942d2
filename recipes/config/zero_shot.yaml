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
output_dir: runs/zero_shot/${task.name}_${now:%Y%m%d-%H%M%S}

hydra:
  run:
    dir: ${output_dir}
  output_subdir: .hydra
  job:
    chdir: false
