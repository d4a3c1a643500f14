# Task sequence "move", task 0 of 3 (then seq_move_2, seq_move_3; SEQUENCES["move"]):
# the agent reaches a goal fixed within the episode while a second effector,
# the hand (moved by the crossed actions: action 1 moves hand_x, action 0
# hand_y), and an uncontrollable noise are distractors. draws: per_name keeps
# each factor's dynamics and look the same in every task of the sequence.
# True MIST set: agent_x, agent_y, goal_x, goal_y.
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
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 0
draws: per_name
