# @package _global_
# Procedural data whose image cue reveals the scenario (tests, first runs). Small images -> small backbone.
defaults:
  - /schema/dataset/synthetic@data.dataset   # typed by the dataset's config dataclass
  - override /model/image_encoder: small

data:
  dataset:
    name: synthetic
    num_samples: {train: 2000, val: 400, test: 400}
    image_size: [32, 64]
    seed: ${seed}
    ambiguous_fraction: 0.05
    overlap_fraction: 0.1
    label_rule: last
    augment: false
    noise: 12.0
    teacher: false
  batch_size: 32
  eval_batch_size: 200
  num_workers: 0
  pin_memory: null

optimizer:
  lr: 3.0e-3
