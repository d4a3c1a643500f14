# Meta-World v3 (extra: metaworld): 50 tasks, e.g. door-open, drawer-close, box-close, assembly.
name: metaworld
task: door-open
spec: null              # factored only
from_pixels: false      # true: 64x64 "pixels" (EGL; export MUJOCO_GL=egl headless) instead of "observation"
action_repeat: 1        # simulator steps per agent step (rewards summed)
max_episode_steps: null # cap episodes below the suite's own length (null: the suite's)
parallel: false         # true: one process per env (ParallelEnv) instead of SerialEnv
batched: true           # one env steps every simulator per call (BatchedAdapterEnv): the same values as SerialEnv
                        # for the same seeds, less TorchRL overhead per env; false: SerialEnv; env.parallel=true wins
render:
  width: 64
  height: 64
  camera: corner2
  fast: true            # shadows and multisampling off (3-6x faster dm_control pixels on software EGL)
distractors:            # irrelevant processes added to the observation and to state_factors (0: none)
  random_walks: 0
  oscillators: 0
  controllable: 0
  mode: append          # append | mix (state observations; pixels draw markers)
task_descriptor: none   # none | minilm | roberta: encode the task instruction into "task" (extra: text)
