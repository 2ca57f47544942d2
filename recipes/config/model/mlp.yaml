# MLP + iCEM baseline: an unstructured ensemble on the flat state (Table S7).
name: mlp
hidden: ${model_sizes.mlp.hidden}
num_layers: 3
ensemble_size: 5
init: truncated_normal
train:
  lr: ${model_sizes.mlp.lr}
  weight_decay: ${model_sizes.mlp.weight_decay}
  batch_size: ${model_sizes.mlp.batch_size}
  epochs: ${model_sizes.mlp.epochs}
  adam_eps: 1.0e-4
  normalizer: ${model_sizes.mlp.normalizer}
