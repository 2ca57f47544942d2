# The free-play figure of finished or stopped runs (interaction metrics, losses, held-out
# state error, time per part). The schema is recipes/schemas/analysis.py's PlotsConfig; this file
# holds only the defaults list and Hydra's settings. Give runs=[...] on the command line.
defaults:
  - plots_schema
  - _self_
  - override hydra/job_logging: stdout   # nothing on disk before the config is valid

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null   # config.yaml in the output directory holds the config as run
  job:
    chdir: false
