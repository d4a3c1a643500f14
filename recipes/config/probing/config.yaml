# probing_table recipe configuration: the paper's probing table (tab:representation) on the factored POMDP.
#   python recipes/probing_table.py out=probing.json
#   python recipes/probing_table.py preset=debug methods=[random,mist]
# Groups: env=<suite> (the same env/*.yaml as mist_dreamer.py; factored, or robosuite with env.task=probe), preset=<name>.
# Every method gets budget.frames env steps and the same world model trained for world_model.updates updates.
defaults:
  - env: factored
  - _self_
  - preset: default

env:
  task: probe_mass      # the probing scaffold (hidden masses shown only when lifted); default / probe_switch / ...
seed: 0
device: auto            # auto | cpu | cuda
methods: [random, diayn, metra, mist]  # any of random, diayn, metra, mist, plan2explore, curious_replay
out: null               # path of the JSON result ({method: {factor: r2, ..., average: r2}} + skill_stats)
progress: true          # one tqdm bar per phase

budget:
  frames: 32000         # env steps per method (the scoring rollouts of mist included)
  num_envs: 8           # parallel envs (mist: even, >= 4: two rollouts at each of num_envs / 2 factor values)
  frames_per_batch: 400 # env steps per collector batch (skill updates follow each batch)

skills:                 # the diayn / metra skill library (also mist's), SAC on the intrinsic reward
  dim: 8                # d_z of Unif(S^{d-1})
  every: 50             # steps a skill is held (resampled at reset too)
  num_cells: 256        # actor, Q-functions and discriminator / phi
  depth: 2
  lr: 3.0e-4
  gamma: 0.99
  tau: 0.005
  alpha_init: 0.1
  batch_size: 256
  buffer_size: 100000
  utd_ratio: 0.25       # SAC (+ skill loss) updates per env step
  input: observation    # what the skill policy, Q-functions and discriminator / phi (and plan2explore's SAC and
                        # ensemble) read: observation (raw) | latent (the posterior [s, h] of an explorer world model
                        # of its own, world_model.* sizes, trained on the explorer's batches; paper Appendix C)
  latent_updates_per_frame: 0.05  # input=latent: that world model's updates per env step the explorer trains on

mist:
  library: metra        # the library mist refines: metra (paper default outside DMC) | diayn
  probing_fraction: 0.1 # share of budget.frames for the probing phase (paper: 10%); the library trains on the rest
  candidates: 3         # skills drawn from the prior and scored by segment separability
  keep: 1               # best-scoring skills that collect the rest of the probing phase
  factors: hidden       # factors intervened on for the score: all | hidden (the spec's hidden ones) | a list
  rollout_length: auto  # steps of each intervention rollout (scoring and separability rounds; stored for the world
                        # model too); auto: min(episode, 2h + k), h = the spec's reveal horizon of mist.factors (fewest
                        # steps under a constant action until they show: 42 on probe_mass, 0 without hidden factors)
  segment_length: 8     # k of o_{t:t+k}
  segment_window: auto  # the last steps of each paired rollout cut into segments (rounds, and joint scoring);
                        # auto: rollout_length - h down to a multiple of k; null: the whole rollout
  segment_at: end       # per_factor scoring: cut o_{t:t+k} at the rollout's start (t = 0) | end (t = rollout_length - k)
  scoring: joint        # joint: one paired rollout set per candidate, every factor intervened, the window's segments
                        # | per_factor: one set per candidate and factor, one segment (segment_at)
  scoring_encoder: auto # auto: the library's encoder when separability_weight > 0 (and joint), else fresh | fresh | library
  scoring_split: auto   # heldout: two rollout sets per candidate at the same values (num_envs / 4 each), an encoder
                        # fit on each scores the other (joint scoring, budget.num_envs a multiple of 4 >= 8) |
                        # in_sample: score the segments the encoder trained on | auto: heldout where it can run
  encoder_dim: 32
  encoder_hidden: 256
  encoder_updates: 200
  encoder_lr: 1.0e-3
  separability_weight: 0.0  # > 0: mist trains its own library with w x segment separability in the SAC reward
                        # (paired intervention rounds on mist.factors; probing.separability_library_phase); 0: off

plan2explore:           # ensemble of one-step heads [observation, action] -> next observation; its disagreement
  members: 5            # is the reward of a SAC policy (skills.* sizes and optimiser, no skill input)
  hidden: 256
  depth: 2

curious_replay:         # random actions; the world model samples sequence starts (TorchRL PrioritizedSliceSampler)
  alpha: 0.7            # with weight count_bonus * count_decay^visits + (model loss + eps)^alpha; never replayed:
  count_bonus: 1.0e4    # count_bonus (0: loss only). Defaults as recalled from Kauvar et al. 2023, not re-checked
  count_decay: 0.7

world_model:            # the DreamerV3 world model (model loss only), the same for every method
  updates: 1500
  batch_size: 16
  seq_len: 16
  model_lr: 3.0e-3

networks:               # as recipes/config/config.yaml
  hidden_dim: 64
  rnn_hidden_dim: 64
  num_categoricals: 8
  num_classes: 8
  obs_embed_dim: 64
  mlp_layers: 2
  num_blocks: 8
  independent_blocks: false
  cnn_depth: 16
  policy_min_std: 0.1
  policy_max_std: 1.0

loss:                   # DreamerV3 loss settings the world model is built with (only its model part trains)
  imagination_horizon: 10
  gamma: 0.985
  lmbda: 0.95
  free_bits: 1.0
  entropy_bonus: 3.0e-4
  replay_value_loss_weight: 0.3
  slow_critic_tau: 0.02

probe:
  init: auto            # auto: uniform on factored specs, env on the RoboSuite scene | uniform: every factor on [-1, 1]
                        # at reset (interventions) | env: the env's own reset draw (the scene draws a variant)
  episodes: 256         # fresh random-action episodes from random factor configurations (static hidden
                        # factors: one value per episode, so 64 gave probes that swing by +-0.5)
  steps: 200            # steps per probe episode
  envs: null            # simulators at once (rolled out probe.episodes / probe.envs times); null: probe.episodes
  fit_steps: 1500       # probe MLP (2 layers, 128 hidden) Adam steps; 40% of episodes fit, 60% held out

obs_norm:               # per-dimension standardisation of "observation" (TorchRL ObservationNorm) for every env of
  enabled: auto         # every method, from uniform-random episodes of its own: auto (on for the RoboSuite scene,
  episodes: 32          # whose joint velocities dwarf its cube positions; off for factored specs) | true | false

coverage:
  episodes: 16          # rollouts (skill policy vs random actions) for the coverage of the controllable factors

hydra:
  run:
    dir: runs/probing/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  job:
    chdir: false
