# One dial to set: a single task factor among four distractors. knob is controllable on its own
# action, tide drifts on its own, tint is static; a narrow observation (12 dims) mixes all five.
# Held out from tuning. True MIST set: dial.
action_dim: 2
obs: {kind: vector, dim: 12}
episode_length: 200
factors:
  dial: {parents: [dial, "action:0"]}
  knob: {parents: [knob, "action:1"]}
  tide: {parents: [tide], noise_std: 0.05}
  hum:  {parents: [hum], noise_std: 0.15}
  tint: {parents: [tint], static: true}
reward_parents: [dial]
reward: {kind: target, targets: {dial: 0.5}}
seed: 4
