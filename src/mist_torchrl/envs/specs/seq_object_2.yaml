# Task sequence "object", task 1 of 3 (after seq_object_1, before seq_object_3):
# a new object appears. The box (box_x, box_y, factors no earlier task has) is
# dragged by the agent and nudged by the actions, and the reward moves from the
# agent to the box: bring the box to the goal. The agent is now in the MIST set
# only as a one-step parent of the box. Every factor of seq_object_1 keeps its
# parents, dynamics and look (draws: per_name).
# True MIST set: agent_x, agent_y, goal_x, goal_y, box_x, box_y.
action_dim: 2
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  lamp:    {parents: [lamp, "action:0", "action:1"]}
  noise:   {parents: [noise], noise_std: 0.1}
  box_x:   {parents: [box_x, agent_x, "action:0"]}
  box_y:   {parents: [box_y, agent_y, "action:1"]}
reward_parents: [box_x, box_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[box_x, goal_x], [box_y, goal_y]]}
seed: 0
draws: per_name
