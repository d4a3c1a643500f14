# Task sequence "move", task 1 of 3 (after seq_move_1, before seq_move_3):
# the same goal is now reached by a different effector. The hand, a distractor
# in seq_move_1, becomes the reward parent, and the agent (moved by the same
# actions) becomes a controllable distractor. Same factors as seq_move_1.
# True MIST set: hand_x, hand_y, goal_x, goal_y.
action_dim: 2
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  hand_x:  {parents: [hand_x, "action:1"]}
  hand_y:  {parents: [hand_y, "action:0"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  noise:   {parents: [noise], noise_std: 0.1}
reward_parents: [hand_x, hand_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[hand_x, goal_x], [hand_y, goal_y]]}
seed: 0
draws: per_name
