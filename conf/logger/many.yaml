# CSV and TensorBoard at once; add more with e.g. logger=many +logger.my_logger._target_=...
defaults:
  - csv
  - tensorboard
