# Task B of a pair over one factor set (see pair_reach.yaml for task A): bring
# the heat to a target. heat is driven by the lamp, so the lamp is a one-step
# parent of the reward parent without being a reward parent itself.
# True MIST set: lamp, heat.
action_dim: 2
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  lamp:    {parents: [lamp, "action:0", "action:1"]}
  heat:    {parents: [heat, lamp]}
  noise:   {parents: [noise], noise_std: 0.1}
reward_parents: [heat]
reward: {kind: target, targets: {heat: 0.5}}
seed: 0
