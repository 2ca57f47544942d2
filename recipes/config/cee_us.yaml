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
resume: false           # true: continue the run in output_dir (also automatic when it holds a checkpoint)
logger: csv             # csv | tensorboard | wandb
checkpoint_every: 25    # iterations between checkpoints (one is always written at the end)
plot_every: 25          # iterations between interaction-metric plots (one is always made at the end)
video: false            # record one free-play episode at the end (MuJoCo offscreen renderer)
video_steps: 100
heldout_episodes: 5     # random-action episodes, collected once, for the held-out model loss
intrinsic_reward:
  disagreement: std     # std (original) | var
  space: raw            # raw (original) | normalized

hydra:
  run:
    dir: ${output_dir}
  output_subdir: .hydra
  job:
    chdir: false
