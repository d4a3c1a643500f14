# mist_dreamer recipe configuration. Override any key on the command line:
#   python recipes/mist_dreamer.py collector.total_frames=20000 seed=1
# Groups: env=<suite> (env/*.yaml), preset=<name> (preset/*.yaml).
defaults:
  - env: factored
  - _self_
  - preset: default

seed: 0
device: auto            # auto | cpu | cuda (auto: cuda when available, else cpu)
resume: null            # path of a checkpoint (or of a checkpoint folder: its latest) to continue from

mist:
  enabled: true         # MIST-WM: the structured world model (mask, sufficiency, minimality); false = plain DreamerV3
  mask: true            # false: "w/o mask" ablation (gate fixed open, policy sees the full latent)
  cover: both           # latent part the mask covers: both | belief | state
  gate: paper           # paper: 1(|s| + b_gate > 0) (Appendix D.1); coordinate: 1(b_gate > 0), input-independent;
                        # block: one input-independent gate per latent block (needs networks.independent_blocks)
  sufficiency: 1.0      # weight of the masked reward NLL (0: "w/o sufficiency")
  descriptor: auto      # MINE's task descriptor g: auto (the encoded instruction when env.task_descriptor is set, else reward) | reward | task
  sufficiency_horizon: 1  # 1: Eq. 2 (same-step reward); H > 1: also the next H-1 rewards through masked dynamics
  mi_weight: 0.1        # final weight of -MI(masked latent, task descriptor) on the mask (0: "w/o MI")
  sparsity: 1.0         # final weight of the gate L1 (as a fraction of masked coordinates)
  schedule_start: 0.1   # fraction of training before the cosine schedules start
  schedule_end: 1.0     # fraction of training at which they reach their final values (paper: 1.0)
  lr: 1.0e-3            # mask, masked reward head, MINE
  mine_hidden: 128
  adversary: 0.0        # weight of a reward adversary on the coordinates the gate closes (after TIA): a head fits the
                        # reward from them and the world model is trained to make it fail (departs from the paper's
                        # gradient flow: it reaches the encoder and RSSM); 0: off, the paper's path
  latent: stock         # stock: the paper's path (one RSSM, one KL); denoised: three latent parts x / y / z with their
                        # own RSSMs, KL priced by part, reward r_x(x) + r_y(y), actor / value (and the mask) on x
                        # (after Denoised MDP; departs from the paper's gradient flow; vector observations only);
                        # repo: a task part x (reward, continuation, actor / value / mask; not trained by the decoder)
                        # with its KL held under a budget, and a rest part z for the decoder (after RePo; departs too)
  denoised:             # latent=denoised only
    beta: 0.25          # KL weight of y and z (x's is 1)
    free_nats: null     # null: loss.free_bits for each part; a number for all, or {x: .., y: .., z: ..}
    actor_input: x      # x | xy: the parts the actor and value read
  repo:                 # latent=repo only
    epsilon: 0.5        # budget of x's KL in nats per step, held by a dual variable beta on x's KL (> 0)
    beta_init: 1.0e-5   # beta's start (RePo's; > 0)
    beta_lr: 1.0e-4     # the Adam learning rate of log(beta) (RePo's; > 0)

sequence:               # a task sequence (README "Task sequences"); tasks empty: one task, the env section's
  tasks: []             # each a built-in factored spec (pair_reach), a spec path (*.yaml) or suite/task (metaworld/door-open)
  prior: true           # true: each task starts from the agent the last one left, the latent grown by sequence.grow;
                        # false: every task from scratch with the same budget (the baseline transfer is measured against)
  grow: 32              # latent coordinates added on entering each task after the first (paper: 32); a multiple of
                        # networks.num_classes (whole categoricals); 0: no growth
  carry: all            # all: every weight carried, widened (mask and MINE heads too, as the paper's appendix);
                        # world_model: each task's mask, MINE, masked reward head, actor and value start fresh
  curriculum: fixed     # which task is entered next: fixed (the given order) | random (uniform: the paper's
                        # w/o-curriculum ablation) | disagreement (Eq. 6 on each task left; task_sequence.py)
  targets: 0            # the last N entries of tasks are targets (skill / compositional generalization): entered
                        # after every other task, in the given order; the curriculum orders the others (0: all)
  target_frames: null   # env steps of each target task (the paper's adaptation steps); null: collector.total_frames
  branch: false         # true: every target starts from the agent the sources left (the targets do not see one
                        # another: one run evaluates several targets); false: each from the last task's, as any task
  eta: 0.1              # disagreement: Boltzmann temperature (paper's curriculum table)
  p_dr: 0.3             # disagreement: probability of a uniform pick (domain randomisation)
  members: 5            # disagreement: ensemble members M
  ensemble_updates: 200 # disagreement: the ensemble's updates on the last task's latent transitions
  score_steps: 64       # disagreement: random-policy steps per env (collector.num_envs envs) scored per candidate
  error_steps: 64       # after each task, the world model's loss on every task of the set, each on one fixed batch of
                        # this many random-policy steps per env (the min-max target's world-model error); 0: off

collector:
  total_frames: 40000   # env steps, summed over the parallel envs
  num_envs: 8           # parallel envs in the (batched) training env
  frames_per_batch: 400 # env steps per collector batch
  init_random_frames: 2000
  workers: 1            # collector processes; 1: one Collector in the learner's process (default); N > 1: N workers,
                        # each building its own env of num_envs / N envs (TorchRL MultiSyncCollector or RayCollector)
  backend: local        # local: MultiSyncCollector (processes on this machine) | ray: TorchRL's RayCollector
  sync: true            # true only: every batch holds one [num_envs / N, time] block per worker (see README, Scale-out)
  ray_address: null     # backend=ray: null starts a local Ray cluster; else an existing one's address (auto, ray://host:10001)
  compile_policy: false # true: the collector runs the policy through torch.compile (TorchRL's compile_policy);
                        # the first policy call pays the compile (README, "Tests and benchmarks")

replay_buffer:
  size: 200000          # transitions kept
  batch_size: 16        # sequences per update
  seq_len: 16           # steps per sequence
  pixels_once: true     # pixel runs: each frame stored once, not as pixels and next pixels (samples are unchanged)
  memmap: false         # true: storage and frames in memory-mapped files under <run dir>/replay_memmap, not RAM

exploration:            # a probing phase before DreamerV3's own collection (paper Section 3.2; README "Exploration")
  method: none          # none (plain collection) | random | diayn | metra | mist | plan2explore | curious_replay
  fraction: 0.1         # share of collector.total_frames collected first by the method (paper: 10%), in whole
                        # collector batches, into the replay buffer; the probing steps count in total_frames
  skills:               # diayn / metra / mist skill library (and plan2explore's SAC): recipes/config/probing sizes
    dim: 8
    every: 50
    num_cells: 256
    depth: 2
    lr: 3.0e-4
    batch_size: 256
    utd_ratio: 0.25
    input: observation  # observation | latent: the explorers read the posterior [s, h] of a world model of their own
                        # (plain DreamerV3 of networks.*, replay_buffer.batch_size / seq_len, optim.model_lr), trained
                        # on their batches (recipes/config/probing: skills.input)
    latent_updates_per_frame: 0.05  # input=latent: that world model's updates per env step the explorer trains on
  mist:                 # mist: the metra library trains on 1 - probing_fraction of the phase, then skill scoring
    probing_fraction: 0.25  # (interventions on the factored POMDP) and the best skills' rollouts spend the rest
    candidates: 3
    keep: 1
    factors: all        # all | hidden | a list of factors
    rollout_length: auto  # steps of each intervention rollout; auto: min(episode, 2h + k), h = the spec's reveal
                        # horizon of mist.factors (probing.reveal_horizon: 42 on probe_mass, 0 without hidden factors)
    segment_length: 8   # k
    segment_window: auto  # the last steps of each paired rollout cut into segments; auto: rollout_length - h down to
                        # a multiple of k; null: the whole rollout (as recipes/config/probing)
    scoring: joint      # joint: one paired rollout set per candidate, every factor intervened, the window's segments
                        # | per_factor: one set per candidate and factor, one segment at the rollout's end
    scoring_encoder: auto # auto: the library's encoder when separability_weight > 0 (and joint), else fresh | fresh | library
    scoring_split: auto   # auto (heldout where it can run) | heldout | in_sample (as recipes/config/probing)
    encoder_updates: 200
    separability_weight: 0.0  # > 0: w x segment separability (paired intervention rounds) in the skill SAC reward
  plan2explore:
    members: 5
    hidden: 256

optim:
  model_lr: 3.0e-3      # world model (encoder, RSSM, decoder, reward and continuation heads)
  lr: 1.0e-3            # actor and value
  agc: 0.3              # adaptive gradient clip (DreamerV3Optimizer)
  foreach: true         # true: mist_torchrl.training.optim.ForeachDreamerV3Optimizer (same numerics, fewer kernel launches);
                        # false: TorchRL's DreamerV3Optimizer
  compile: false        # true: torch.compile the learner step (TorchRL's stepper, compile_train_step=True). On CPU at
                        # the default sizes it compiles in ~9 min for 0.71x the eager update, so it pays after ~4,900
                        # updates (the default run takes 2,376); it learns as eager does since compile_workarounds turns
                        # off inductor's inplace_buffers (RESULTS.md, "Compiled update").
                        # networks: each network compiled on its own, the step eager (mist_torchrl.training.
                        # compile_networks); world_model: the same with the world model's slice as one graph;
                        # losses: world_model plus the imagination and value losses as one graph each (the
                        # fastest update, the longest compile; RESULTS.md, "Compiled networks")
  warmup_steps: 100     # learning-rate warm-up, in updates
  train_ratio: 16       # replayed steps per env step (updates = frames * train_ratio / (batch_size * seq_len))

networks:
  hidden_dim: 64
  rnn_hidden_dim: 64
  num_categoricals: 8
  num_classes: 8
  obs_embed_dim: 64
  mlp_layers: 2
  num_blocks: 8         # blocks of DreamerV3's block GRU
  independent_blocks: false  # true: the blocks evolve independently (an independent-mechanism prior; see world_model/blocks.py)
  cnn_depth: 16         # pixels only
  policy_min_std: 0.1
  policy_max_std: 1.0

loss:
  imagination_horizon: 10
  gamma: 0.985
  lmbda: 0.95
  free_bits: 1.0
  entropy_bonus: 3.0e-4
  replay_value_loss_weight: 0.3
  slow_critic_tau: 0.02

eval:
  every: 5000           # env steps between evaluations (0: only at the end)
  episodes: 16          # parallel evaluation episodes
  out: null             # path of a JSON result file to write at the end
  probe_episodes: 64    # episodes (random factor configurations) for the R^2 probes at the end (0: skip)
  probe_steps: 1500     # optimisation steps of each probe fit (fewer: faster, lower R^2 where a probe has not converged)

checkpoint:
  every: 0              # env steps between checkpoints (0: none)
  dir: null             # default: <run dir>/checkpoints
  keep: 2               # newest checkpoints kept (each holds the replay buffer); 0: keep all

logger:
  backend: csv          # wandb | tensorboard | csv | none
  project: mist-torchrl
  exp_name: null        # default: <env>-<task>-seed<seed>
  wandb_mode: offline   # offline | online (online uploads; nothing leaves the machine by default)
  progress: true        # tqdm progress bar

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}  # microseconds: two runs started in one second get two folders
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}  # one subfolder per job (hydra.job.num)
  job:
    chdir: false
