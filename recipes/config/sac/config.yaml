# mist_sac recipe configuration: SAC (TorchRL's SACLoss) on the MIST states of a trained world model.
#   python recipes/mist_sac.py policy.world_model=runs/<date>/<time>/checkpoints
#   python recipes/mist_sac.py policy.input=observation           # the "raw observations" row, no world model
# Groups: env=<suite> (the same env/*.yaml as mist_dreamer.py), preset=<name> (preset/*.yaml).
# Defaults are the paper's SAC table (tab:sac-hparams) where it gives a value (batch: 256 is its Meta-World
# figure, RoboSuite uses 128); the update ratio, tau, buffer size and random warm-up are not in the table.
defaults:
  - env: factored
  - _self_
  - preset: default

seed: 0
device: auto            # auto | cpu | cuda: where the actor, the Q-functions and the world model run

policy:
  input: mist           # mist: the masked latent of the world model | latent: its whole latent [z, h] | observation: raw
  world_model: null     # checkpoint (or checkpoints folder) of mist_dreamer.py; needed for input=mist|latent
  sample_latent: false  # false: z is the posterior's mode (deterministic features); true: sampled
  num_cells: 256        # units per layer, actor and Q-functions (paper: 3 x 256)
  depth: 3
  normalize_observation: true  # running mean / std of the policy input (VecNorm)

collector:
  total_frames: 50000   # env steps, summed over the parallel envs
  num_envs: 4
  frames_per_batch: 200 # env steps between rounds of updates
  init_random_frames: 5000  # uniform random actions first

replay_buffer:
  size: 1000000
  batch_size: 256

sac:
  utd_ratio: 0.25       # gradient updates per env step
  lr: 3.0e-4            # actor, Q-functions and temperature (Adam, betas 0.9 / 0.999)
  gamma: 0.99
  tau: 0.005            # target Q-network soft update
  num_qvalue_nets: 2
  alpha_init: 1.0
  fixed_alpha: false

adapt:                  # the paper's "Adaptation" rows (mist_torchrl.policies.adaptation.WorldModelAdapter)
  enabled: false        # true: keep training the world model and its mask on the collected data (model loss +
                        # structure terms at the checkpoint's final weights); false: the world model is frozen
  train_ratio: 4        # replayed steps per collected env step: updates per batch =
                        # frames_per_batch * train_ratio / (batch_size * seq_len)
  batch_size: 16        # sequences per update
  seq_len: 16           # steps per sequence
  buffer_size: 100000   # transitions kept
  model_lr: 3.0e-4      # world model
  structure_lr: 1.0e-3  # mask, masked reward head, MINE

eval:
  every: 10000          # env steps between evaluations (0: only at the end)
  episodes: 16
  out: null

logger:
  backend: csv          # wandb | tensorboard | csv | none
  project: mist-torchrl
  exp_name: null
  wandb_mode: offline
  progress: true

hydra:
  run:
    dir: runs/sac/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: runs/sac/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
