# @package _global_
# Clips recorded by the embedded simulator's expert (`moedrive sim record --out DIR`), in the Bench2Drive format.
defaults:
  - /schema/dataset/bench2drive@data.dataset   # typed by the dataset's config dataclass
  - override /model/image_encoder: small

data:
  dataset:
    name: bench2drive
    root: outputs/demo/data
    camera: rgb_front
    image_size: [64, 128]        # the simulator camera's default size
    teacher: false               # the rule-based expert has no feature/value to distil
    scenario_table: embedded     # sim scenario type -> GEMINUS subset (moedrive/subsets.py)
    label_rule: last
    augment: false               # off unless a measurement shows it helps on the simulator's camera
    val_clips: ${data.dataset.root}/val_clips.txt
    max_samples: null           # cap per split, evenly spread (the demo uses 4000)
  batch_size: 32
  eval_batch_size: 128
  num_workers: 1
  pin_memory: null

optimizer:
  lr: 1.0e-3
