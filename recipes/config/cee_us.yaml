# CEE-US free play (intrinsic phase). The schema and the env, model and model_preset
# options are generated in recipes/schemas/free_play.py from the library (the paper's Tables
# S1-S3, S7); this file holds only the defaults list and Hydra's settings. Every
# value can be overridden on the command line, e.g. `planner.init_std=0.8`;
# `--cfg job` prints the result.
defaults:
  - cee_us_schema
  - _self_
  - env: construction
  - model: gnn
  - model_preset: ${env}_${model}   # the paper's width and training for env x model
  - intrinsic_reward: disagreement   # disagreement (CEE-US) | rnd (GNN/MLP + RND, one model)
  - collector: single               # single | multisync | ray (recipes/schemas/free_play.py)
  - budget: paper
  # Log lines go to the console here; the recipe adds the run's cee_us.log itself once the
  # config is valid (so a run that fails at start-up leaves nothing on disk).
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: ${output_dir}
  sweep:                # --multirun: one run directory per job, output_dir/<job number>
    dir: ${output_dir}
    subdir: ${hydra.job.num}
  output_subdir: null   # config.yaml in the run directory holds the config as run
  job:
    chdir: false
