# Task A of a pair over one factor set (see pair_lamp.yaml for task B): reach
# the goal. The lamp now also feeds a "heat" factor. True MIST set: agent_x,
# agent_y, goal_x, goal_y.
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
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 0
