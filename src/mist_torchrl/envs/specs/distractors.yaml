# More factors and every distractor kind at once: reach a static goal while a
# static distractor (size), a controllable one (lamp, on its own action), a
# slow uncontrollable drift (fan) and fast noise also shape the observation.
# True MIST set: agent_x, agent_y, goal_x, goal_y.
action_dim: 3
obs: {kind: vector, dim: 48}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  size:    {parents: [size], static: true}
  lamp:    {parents: [lamp, "action:2"]}
  fan:     {parents: [fan], noise_std: 0.03}
  noise:   {parents: [noise], noise_std: 0.1}
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 1
