# @package budget
# Minutes on CPU: the built-in factored env, the debug preset (tiny networks, 1,200-step world models), 2 seeds.
# Checks that the grid runs and writes its tables and plots; the figures are not the paper's.
name: ci
seeds: [0, 1]
# mist_wm / dreamer_v3: mist_dreamer.py with MIST on / off (their own Dreamer actor);
# policy_mist / policy_latent / policy_observation: the suite's policy recipe (PPO or SAC) on the MIST states of
# mist_wm's world model / on its whole latent / on raw observations; wo_mask / wo_mi / wo_sufficiency: ablations;
# policy_mist_adapted (not in this list): policy_mist with the world model kept training (adapt.enabled=true).
methods: [mist_wm, dreamer_v3, policy_mist, policy_latent, policy_observation, wo_mask, wo_mi, wo_sufficiency,
          mist_wm_prior, dreamer_finetune, dreamer_scratch, wo_curriculum]
suites:
  factored:
    tasks: [default]
    algo: ppo           # the policy recipe of this suite: ppo | sac (paper: PPO for DMC and Kitchen, SAC for
                        # Meta-World and RoboSuite)
    frames: null        # env steps of every run of the suite (collector.total_frames); null: the preset's
    world_model: [preset=debug]   # overrides of every mist_dreamer.py run of the suite (on the command line,
                                  # quote each: "budget.suites.factored.world_model=['preset=debug','optim.lr=1e-3']")
    policy: [preset=debug]        # overrides of every PPO / SAC run of the suite
# Sequence settings (README "The paper's grid by one command"; paper_tables.py's docstring): one row per target of each
# sequence method (mist_wm_prior, dreamer_finetune, dreamer_scratch, wo_curriculum in budget.methods). Here the
# built-in factored sequence "move" at debug sizes, 600 env steps a task, one seed: it checks the pipeline only.
sequences:
  move:
    sources: [seq_move_1, seq_move_2]     # sequence.tasks entries (suite/task, a built-in spec, a spec path)
    targets: [seq_move_3]                 # one row each: [sources..., target], the target last (several: one branched run)
    curriculum: disagreement              # mist_wm_prior's sequence.curriculum (wo_curriculum: random)
    frames: 600                           # env steps of each source task (collector.total_frames)
    target_frames: 600                    # of the target (sequence.target_frames; dreamer_scratch's total_frames)
    seeds: [0]
    world_model: [preset=debug, eval.every=300, eval.probe_episodes=0, sequence.grow=4]
