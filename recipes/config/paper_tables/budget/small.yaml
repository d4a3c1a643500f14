# @package budget
# Hours on a 2-core CPU: the recipes' default presets; the factored env with 3 seeds, one DMC and one Meta-World
# task with 1 seed (each as issue-sized CPU runs, far below the paper's step counts).
name: small
seeds: [0, 1, 2]
methods: [mist_wm, dreamer_v3, policy_mist, policy_latent, policy_observation, wo_mask, wo_mi, wo_sufficiency,
          mist_wm_prior, dreamer_finetune, dreamer_scratch, wo_curriculum]
suites:
  factored:
    tasks: [default]
    algo: ppo
    frames: null
    world_model: []
    policy: [eval.every=20000]
  dmc:
    tasks: [cartpole-swingup]
    seeds: [0]          # a suite's own seeds (default: budget.seeds)
    algo: ppo
    frames: null
    world_model: []
    policy: []
  metaworld:
    tasks: [reach]
    seeds: [0]
    algo: sac
    frames: null
    world_model: []
    policy: []
# Sequence settings: the factored sequence "move" at the default preset (3 seeds), the paper's Meta-World
# compositional and unseen-task settings with one target each, and its Kitchen skill-generalization setting MT-1,
# each at 10,000 env steps a task (1 seed); far below the paper's steps.
sequences:
  move:
    sources: [seq_move_1, seq_move_2]
    targets: [seq_move_3]
    curriculum: disagreement
    frames: null
    target_frames: null
    world_model: [sequence.grow=32]
  metaworld_compositional:
    sources: [metaworld/door-unlock, metaworld/drawer-open, metaworld/faucet-close, metaworld/handle-pull]
    targets: [metaworld/door-open]
    curriculum: disagreement
    frames: 10000
    target_frames: 10000
    seeds: [0]
    world_model: [eval.every=5000]
  metaworld_unseen:
    sources: [metaworld/door-unlock, metaworld/drawer-open, metaworld/faucet-close, metaworld/handle-pull]
    targets: [metaworld/coffee-push]
    curriculum: disagreement
    frames: 10000
    target_frames: 10000
    seeds: [0]
    world_model: [eval.every=5000]
  kitchen_mt1:
    sources: [kitchen/microwave, kitchen/kettle, kitchen/stove, kitchen/light]
    targets: [kitchen/mt1]
    curriculum: disagreement
    frames: 10000
    target_frames: 10000
    seeds: [0]
    world_model: [eval.every=5000]
