# Probing scaffold: a lamp whose hidden wiring (left out of the observation) shows only while the switch is
# up (switch >= -0.4) and the press button is held (action:2 >= 0, half of uniform random steps).
# The switch starts down and moves slowly: uniform random actions random-walk it and rarely get it up
# within an episode, while a skill that holds the switch action gets there in about 33 steps and then
# presses. True MIST set: agent_x, agent_y.
action_dim: 3
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:0"]}
  switch:  {parents: [switch, "action:1"], step: 0.025, init: [-1.0, -0.9]}
  wiring:  {parents: [wiring], static: true, observed: false, reveal: {switch: [-0.4, 1.0], "action:2": [0.0, 1.0]}}
reward_parents: [agent_x, agent_y]
reward: {kind: target}
seed: 0
