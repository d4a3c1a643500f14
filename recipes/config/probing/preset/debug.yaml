# @package _global_
# Tiny sizes: the four methods end to end in about a minute on CPU; what the tests run.
budget:
  frames: 2400
  num_envs: 4
  frames_per_batch: 200
skills:
  dim: 2
  every: 25
  num_cells: 32
  batch_size: 64
  utd_ratio: 0.25
  lr: 1.0e-3
mist:
  probing_fraction: 0.25
  candidates: 2
  factors: [lift, mass_a]  # of the default probe_mass scaffold
  rollout_length: 16
  segment_length: 4
  encoder_dim: 8
  encoder_hidden: 32
  encoder_updates: 20
plan2explore:
  members: 3
  hidden: 32
world_model:
  updates: 60
  batch_size: 4
networks:
  hidden_dim: 16
  rnn_hidden_dim: 16
  num_categoricals: 4
  num_classes: 4
  obs_embed_dim: 16
  mlp_layers: 1
  num_blocks: 4
loss:
  imagination_horizon: 5
probe:
  episodes: 8
  steps: 50
  fit_steps: 200
coverage:
  episodes: 16  # the skill stats' rollouts too: 4 gave DIAYN accuracies that swing by +-0.1
