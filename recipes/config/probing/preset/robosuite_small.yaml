# @package _global_
# The RoboSuite probing scene at a small budget (python recipes/probing_table.py env=robosuite env.task=probe
# preset=robosuite_small): 12,000 env steps and 1,000 world-model updates per method, 100-step episodes, probes on
# 120 episodes, observations standardised per dimension (obs_norm.enabled=auto). The simulator runs at about 140
# steps/s on one CPU core, so the env steps dominate.
env:
  task: probe
  horizon: 100          # control steps per episode (5 s at 20 Hz)
budget:
  frames: 12000
  num_envs: 8
  frames_per_batch: 400
mist:
  rollout_length: 32    # the scene has no noise-free model for the reveal horizon, so auto would be the whole episode
  segment_window: 24    # the last 24 steps of each paired rollout (3 segments of 8)
world_model:
  updates: 1000
probe:
  episodes: 120         # the cubes' place, orientation and mass are static within an episode: 40 episodes left the
                        # raw observation's probe at C-pos 0.61 (120: 0.90)
  envs: 40              # in 3 rounds of 40 simulators (each holds about 0.2 GB)
  steps: 100
coverage:
  episodes: 8
