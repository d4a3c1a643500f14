# Pixel variant of the default: every factor is drawn as a coloured blob that
# moves along its own track in a 64x64 RGB image. Same graph, same MIST set.
action_dim: 2
obs: {kind: pixels, size: 64}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  lamp:    {parents: [lamp, "action:0"]}
  noise:   {parents: [noise], noise_std: 0.1}
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 0
