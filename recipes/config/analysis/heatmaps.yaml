# Uncertainty heatmaps of world-model checkpoints (the paper's Figs. 3, S4, S5). The
# schema is recipes/schemas/analysis.py's HeatmapConfig; this file holds only the defaults list
# and Hydra's settings. Give checkpoints=[...] on the command line.
defaults:
  - heatmaps_schema
  - _self_
  - override hydra/job_logging: stdout   # nothing on disk before the config is valid

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null   # config.yaml in the output directory holds the config as run
  job:
    chdir: false
