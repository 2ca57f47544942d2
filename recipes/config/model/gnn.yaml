# CEE-US: ensemble of graph networks (Table S2).
name: gnn
hidden: ${model_sizes.gnn.hidden}
num_layers: 2
ensemble_size: 5
message_passing_rounds: 1
init: truncated_normal        # truncated_normal | original_untruncated
train:
  lr: ${model_sizes.gnn.lr}
  weight_decay: ${model_sizes.gnn.weight_decay}
  batch_size: ${model_sizes.gnn.batch_size}
  epochs: ${model_sizes.gnn.epochs}
  adam_eps: 1.0e-4
  normalizer: ${model_sizes.gnn.normalizer}
