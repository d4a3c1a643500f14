# Task sequence "move", task 2 of 3 (after seq_move_1 and seq_move_2):
# a beacon appears (beacon_x, beacon_y: static factors no earlier task has) and
# the hand must reach it instead of the goal, which becomes a static distractor.
# Every factor of the earlier tasks keeps its parents, dynamics and look
# (draws: per_name).
# True MIST set: hand_x, hand_y, beacon_x, beacon_y.
action_dim: 2
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x:  {parents: [agent_x, "action:0"]}
  agent_y:  {parents: [agent_y, "action:1"]}
  hand_x:   {parents: [hand_x, "action:1"]}
  hand_y:   {parents: [hand_y, "action:0"]}
  goal_x:   {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:   {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  noise:    {parents: [noise], noise_std: 0.1}
  beacon_x: {parents: [beacon_x], static: true, init: [-0.8, 0.8]}
  beacon_y: {parents: [beacon_y], static: true, init: [-0.8, 0.8]}
reward_parents: [hand_x, hand_y, beacon_x, beacon_y]
reward: {kind: distance, pairs: [[hand_x, beacon_x], [hand_y, beacon_y]]}
seed: 0
draws: per_name
