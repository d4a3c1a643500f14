# @package budget
# The paper's single-task grid and step counts (Appendix, "Single Task Learning": 1e6 env steps on DMControl,
# 5e6 on Meta-World and RoboSuite, 5e4 on Franka Kitchen; 5 seeds), for a GPU cluster. The network sizes are the
# recipes' default presets: this project has no preset with the paper's DreamerV3 sizes; add them to
# world_model: [...] (e.g. networks.hidden_dim=...) for a faithful run.
name: paper
seeds: [0, 1, 2, 3, 4]
methods: [mist_wm, dreamer_v3, policy_mist, policy_latent, policy_observation, wo_mask, wo_mi, wo_sufficiency,
          mist_wm_prior, dreamer_finetune, dreamer_scratch, wo_curriculum]
suites:
  dmc:
    tasks: [cheetah-run, walker-walk, reacher-hard]
    algo: ppo
    frames: 1000000
    world_model: [eval.every=50000]
    policy: [eval.every=50000]
  metaworld:
    tasks: [box-close, lever-pull, assembly, bin-picking, handle-pull, door-unlock, faucet-close, drawer-open]
    algo: sac
    frames: 5000000
    world_model: [eval.every=250000]
    policy: [eval.every=250000]
  robosuite:
    tasks: [lift, pickplace]
    algo: sac
    frames: 5000000
    world_model: [eval.every=250000]
    policy: [eval.every=250000]
  kitchen:
    tasks: [microwave, kettle, stove, light, cabinet]
    algo: ppo
    frames: 50000
    world_model: [eval.every=5000]
    policy: [eval.every=5000]
# Sequence settings: the paper's generalization tasks (paper text, Section 5 "RQ3" Take-Away 4 and Appendix
# "Generalization tasks"). Source env steps: the single-task ones above; target env steps: the Appendix's adaptation
# steps (1e6 RoboSuite, 1.25e5 Franka Kitchen, 2.3e5 Meta-World). The curriculum: the paper uses it across tasks
# (its "w/o curriculum" ablation is run on the generalization settings: "Removing the curriculum causes larger drops
# in generalization"), so disagreement everywhere; wo_curriculum is the random order. Each target starts from the
# agent of the sources alone (door-open and drawer-close do not see each other): a setting with several targets runs
# its sequence methods once, branched (sequence.branch=true), the sources trained once for all its targets.
sequences:
  # "For RoboSuite, we evaluate stacking tasks that can be composed from skills learned on Lift and Pick & Place."
  # lift, pickplace and stack hold other objects, so their state observations differ in size; the sequence runs on
  # pixels (64x64), and this project's latent growth keeps the function of vector agents only: sequence.grow=0.
  robosuite_stack:
    sources: [robosuite/lift, robosuite/pickplace]
    targets: [robosuite/stack]
    curriculum: disagreement
    frames: 5000000
    target_frames: 1000000
    world_model: [env.from_pixels=true, sequence.grow=0, eval.every=250000]
  # "MT-1: turn on microwave -> move kettle -> turn on stove -> turn on light; MT-2: turn on microwave -> turn on
  # stove -> turn on light -> slide cabinet to the right" (the Kitchen tasks mt1 / mt2): the sources are the
  # single-task skills each sequence is composed of.
  kitchen_mt1:
    sources: [kitchen/microwave, kitchen/kettle, kitchen/stove, kitchen/light]
    targets: [kitchen/mt1]
    curriculum: disagreement
    frames: 50000
    target_frames: 125000
    world_model: [eval.every=5000]
  kitchen_mt2:
    sources: [kitchen/microwave, kitchen/stove, kitchen/light, kitchen/cabinet]
    targets: [kitchen/mt2]
    curriculum: disagreement
    frames: 50000
    target_frames: 125000
    world_model: [eval.every=5000]
  # "we train on (door-unlock, drawer-open, faucet-close, handle-pull) and evaluate on (door-open, drawer-close)"
  metaworld_compositional:
    sources: [metaworld/door-unlock, metaworld/drawer-open, metaworld/faucet-close, metaworld/handle-pull]
    targets: [metaworld/door-open, metaworld/drawer-close]
    curriculum: disagreement
    frames: 5000000
    target_frames: 230000
    world_model: [eval.every=57500]
  # "we test on coffee-push, a task where neither coffee nor push appeared during training": the same training tasks
  # (the Appendix also lists sweep-into, push-wall, reach-wall, plate-slide as unseen tasks; add them to targets)
  metaworld_unseen:
    sources: [metaworld/door-unlock, metaworld/drawer-open, metaworld/faucet-close, metaworld/handle-pull]
    targets: [metaworld/coffee-push]
    curriculum: disagreement
    frames: 5000000
    target_frames: 230000
    world_model: [eval.every=57500]
