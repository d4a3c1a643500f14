# RoboSuite 1.5, Panda (extra: robosuite): lift | pickplace | stack | probe (the probing scene).
name: robosuite
task: lift
spec: null              # factored only
from_pixels: false      # true: 64x64 "pixels" (EGL; export MUJOCO_GL=egl headless) instead of "observation"
action_repeat: 1        # simulator steps per agent step (rewards summed)
max_episode_steps: null # cap episodes below the suite's own length (null: the suite's)
parallel: false         # true: one process per env (ParallelEnv) instead of SerialEnv
batched: false          # true: one env steps every simulator (BatchedAdapterEnv; ProbeSceneEnv for probe, which takes
                        # interventions): the same values as SerialEnv. The probing table always batches the scene
render:
  width: 64
  height: 64
  camera: agentview
  fast: true            # no effect on robosuite (its GL context exists before the model can be changed)
horizon: 500            # control steps (20 Hz) per episode
probe_variant: null     # probe only: index into PROBE_VARIANTS (0-9); null draws one per episode
distractors:            # irrelevant processes added to the observation and to state_factors (0: none)
  random_walks: 0
  oscillators: 0
  controllable: 0
  mode: append          # append | mix (state observations; pixels draw markers)
task_descriptor: none   # none | minilm | roberta: encode the task instruction into "task" (extra: text)
