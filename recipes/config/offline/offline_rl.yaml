# Offline RL on free-play data (paper §C.5, Table S8). The schema and its defaults
# In a folder of its own: config/ holds the free-play recipe's `budget` group, which would
# turn this recipe's plain `budget=` key into a group override.
# (CQL's Table S8a settings, HER per env) are in recipes/schemas/offline_rl.py (OfflineRLConfig);
# `--cfg job` prints the composed config.
defaults:
  - offline_rl_schema
  - _self_
  - override hydra/job_logging: stdout

hydra:
  run:
    dir: ${output_dir}
  output_subdir: null
  job:
    chdir: false
