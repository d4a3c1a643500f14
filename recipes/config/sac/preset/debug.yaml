# @package _global_
# Tiny sizes: seconds on CPU; what the smoke tests run.
collector:
  total_frames: 1024
  num_envs: 4
  frames_per_batch: 128
  init_random_frames: 256
replay_buffer:
  size: 5000
  batch_size: 64
policy:
  num_cells: 32
  depth: 2
eval:
  every: 512
  episodes: 6            # not num_envs: the eval env reads the training statistics at another batch size
