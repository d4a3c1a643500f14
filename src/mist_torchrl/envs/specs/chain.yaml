# A small chain: the action drives a heater, the heater drives the temperature,
# and the reward asks for a target temperature. heater is a one-step parent of
# the reward parent without being a reward parent; drift (uncontrollable) and
# shade (static) are distractors. True MIST set: heater, temp.
action_dim: 1
obs: {kind: vector, dim: 16}
episode_length: 200
factors:
  heater: {parents: [heater, "action:0"]}
  temp:   {parents: [temp, heater]}
  drift:  {parents: [drift], noise_std: 0.05}
  shade:  {parents: [shade], static: true}
reward_parents: [temp]
reward: {kind: target, targets: {temp: -0.3}}
seed: 2
