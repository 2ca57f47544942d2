# CEE-US zero-shot downstream tasks (extrinsic phase) with a trained ensemble. The
# schema and one task option per registered task (its object count, episode length,
# evaluation seed and the planner of Table S4) are generated in recipes/schemas/zero_shot.py;
# this file holds only the defaults list and Hydra's settings.
defaults:
  - zero_shot_schema
  - _self_
  - task: stack
  - override hydra/job_logging: stdout   # nothing on disk before the config is valid

hydra:
  run:
    dir: ${output_dir}
  sweep:
    dir: ${output_dir}
    subdir: ${hydra.job.num}
  output_subdir: null   # config.yaml in the output directory holds the config as run
  job:
    chdir: false
