# @package _global_
# Bench2Drive-base clips as published. Point data.dataset.root at the folder of clip folders.
data:
  dataset:
    name: bench2drive
    root: ${oc.env:BENCH2DRIVE_ROOT,???}
    camera: rgb_front
    image_size: [256, 900]
    teacher: true
    scenario_table: bench2drive
    label_rule: last
    max_samples: null
  batch_size: 96
  eval_batch_size: 96
  num_workers: -1
  pin_memory: null
