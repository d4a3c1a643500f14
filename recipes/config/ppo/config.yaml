# mist_ppo recipe configuration: PPO (TorchRL's ClipPPOLoss + GAE) on the MIST states of a trained world model.
#   python recipes/mist_ppo.py policy.world_model=runs/<date>/<time>/checkpoints
#   python recipes/mist_ppo.py policy.input=observation          # the "raw observations" row, no world model
# Groups: env=<suite> (the same env/*.yaml as mist_dreamer.py), preset=<name> (preset/*.yaml).
# Defaults are the paper's PPO table (tab:ppo-hparams) where it gives a value; epochs is not in the table.
defaults:
  - env: factored
  - _self_
  - preset: default

seed: 0
device: auto            # auto | cpu | cuda: where the policy, value and world model run

policy:
  input: mist           # mist: the masked latent of the world model | latent: its whole latent [z, h] | observation: raw
  world_model: null     # checkpoint (or checkpoints folder) of mist_dreamer.py; needed for input=mist|latent
  sample_latent: false  # false: z is the posterior's mode (deterministic features); true: sampled, as Dreamer's policy
  num_cells: 256        # units per layer, actor and critic (paper: 256 for DMC, 400 for Kitchen)
  depth: 3              # fully connected layers
  normalize_observation: true  # running mean / std of the policy input (VecNorm)
  normalize_reward: true       # running reward normalisation, clipped at +-reward_clip standard deviations
  reward_clip: 10.0

collector:
  total_frames: 100000  # env steps, summed over the parallel envs
  num_envs: 8
  frames_per_batch: 2048  # env steps per PPO iteration

ppo:
  epochs: 10            # passes over each batch
  minibatch_size: 128
  clip_epsilon: 0.2     # policy trust region
  entropy_coef: 0.01
  critic_coef: 0.5
  gamma: 0.997
  gae_lambda: 0.95
  lr: 3.0e-4
  adam_eps: 1.0e-5
  max_grad_norm: 0.5
  normalize_advantage: true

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
  every: 20000          # env steps between evaluations (0: only at the end)
  episodes: 16          # parallel deterministic evaluation episodes
  out: null             # path of a JSON result file to write at the end

logger:
  backend: csv          # wandb | tensorboard | csv | none
  project: mist-torchrl
  exp_name: null
  wandb_mode: offline
  progress: true

hydra:
  run:
    dir: runs/ppo/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: runs/ppo/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
