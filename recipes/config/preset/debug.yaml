# @package _global_
# Tiny sizes: finishes in well under a minute on CPU; what the smoke tests run.
collector:
  total_frames: 1200
  num_envs: 4
  frames_per_batch: 200
  init_random_frames: 400
replay_buffer:
  size: 5000
  batch_size: 4
  seq_len: 16
optim:
  warmup_steps: 10
  train_ratio: 16
networks:
  hidden_dim: 16
  rnn_hidden_dim: 16
  num_categoricals: 4
  num_classes: 4
  obs_embed_dim: 16
  mlp_layers: 1
  num_blocks: 4
  cnn_depth: 4
loss:
  imagination_horizon: 5
eval:
  every: 600
  episodes: 4
  probe_episodes: 8
  probe_steps: 300      # a smoke test's probes: the structure report in seconds, not its figures
exploration:
  skills:
    dim: 2
    every: 25
    num_cells: 32
    batch_size: 64
  mist:
    candidates: 2
    rollout_length: 16
    segment_length: 4
    encoder_updates: 20
  plan2explore:
    members: 3
    hidden: 32
