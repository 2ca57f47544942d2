# Multi-step prediction error of world-model checkpoints (supplementary §D, Fig. S6).
# The keys are recipes/schemas/analysis.py's AnalyseConfig; this file holds only the defaults
# list and Hydra's settings. Give checkpoints=[...] on the command line; budget=smoke
# shrinks the held-out set and the horizon (a plain key here: this folder has no budget group).
defaults:
  - analyse_schema
  - _self_
  - override hydra/job_logging: stdout   # nothing on disk before the config is valid

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null   # config.yaml in the output directory holds the config as run
  job:
    chdir: false
