# Zero-shot evaluation of free-play runs: the paper's Tables S5/S6 and Fig. S10. The
# schema is recipes/schemas/evaluate.py's EvaluateConfig; this file holds only the defaults list
# and Hydra's settings. Give runs=[...] and tasks=[...] on the command line.
defaults:
  - evaluate_schema
  - _self_
  - override hydra/job_logging: stdout   # nothing on disk before the config is valid

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null   # config.yaml in the output directory holds the config as run
  job:
    chdir: false
