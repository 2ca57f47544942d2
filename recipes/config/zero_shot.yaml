# CEE-US zero-shot downstream tasks (extrinsic phase) with a trained ensemble. The
# schema and one task option per registered task (its object count, episode length,
# evaluation seed and the planner of Table S4) are generated in recipes/configs.py;
# this file holds only the defaults list and Hydra's settings.
defaults:
  - zero_shot_schema
  - _self_
  - task: stack

hydra:
  run:
    dir: ${output_dir}
  sweep:
    dir: ${output_dir}
    subdir: ${hydra.job.num}
  output_subdir: .hydra
  job:
    chdir: false
