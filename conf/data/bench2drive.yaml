# @package _global_
# Bench2Drive-base clips as published. Point data.dataset.root at the folder of clip folders.
defaults:
  - /schema/dataset/bench2drive@data.dataset   # typed by the dataset's config dataclass
  - _self_

data:
  dataset:
    name: bench2drive
    root: ${oc.env:BENCH2DRIVE_ROOT,???}
    camera: rgb_front            # or tcp_three: left, front, right stitched as Bench2DriveZoo's TCP
    image_size: [256, 900]
    teacher: true
    scenario_table: bench2drive
    label_rule: duplicate        # a clip in two subsets trains once per label (the authors' release)
    nan_heading: zero            # a NaN heading is 0, as TCP's loader (counted in index_summary.json)
    augment: true                # TCP's training-time image augmentation (train split only)
    max_samples: null
    cache: true                  # read the frame cache when `moedrive data index --cache` built one
    cache_dir: null              # its base folder (--cache-dir); null: $XDG_CACHE_HOME/moedrive or ~/.cache/moedrive
  batch_size: 96
  eval_batch_size: 96
  num_workers: -1
  pin_memory: null
