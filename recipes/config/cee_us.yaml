# CEE-US free play (intrinsic phase). Paper settings by default (Tables S1-S3);
# every value can be overridden on the command line, e.g. `planner.init_std=0.8`.
defaults:
  - _self_
  - env: construction
  - model: gnn
  - budget: paper

seed: 0
device: auto            # auto | cpu | cuda
num_threads: null       # torch CPU threads; null keeps torch's default
output_dir: runs/cee_us/${env.name}_${model.name}_${now:%Y%m%d-%H%M%S}
policy: icem            # icem (CEE-US) | random (baseline for the interaction metrics)
resume: auto            # auto: continue the run in output_dir if it holds one; true: require one; false: refuse one
logger: csv             # csv | tensorboard | wandb
wandb:
  project: ceeus_torchrl
  mode: online          # online | offline | disabled
checkpoint_every: 25    # iterations between checkpoints (one is always written at the end)
plot_every: 25          # iterations between interaction-metric plots (one is always made at the end)
video: false            # record one free-play episode at the end (MuJoCo offscreen renderer)
video_steps: 100
wall_check: position    # PLAYGROUND wall metric: position | original (also tests velocities, method.md D18)
heldout_episodes: 50    # held-out model-test episodes, collected once (the original: 50 x 200)
heldout_seed: 10        # env seed of the held-out set (the original's)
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
intrinsic_reward:
  disagreement: std     # std (original) | var
  space: raw            # raw (original) | normalized

hydra:
  run:
    dir: ${output_dir}
  sweep:                # --multirun: one run directory per job, output_dir/<job number>
    dir: ${output_dir}
    subdir: ${hydra.job.num}
  output_subdir: .hydra
  job:
    chdir: false
