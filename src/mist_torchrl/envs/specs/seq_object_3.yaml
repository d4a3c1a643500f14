# Task sequence "object", task 2 of 3 (after seq_object_1 and seq_object_2):
# the lamp, a distractor in both earlier tasks, becomes a reward parent: hold
# the lamp and the box at fixed targets (a target reward). The goal, a reward
# parent so far, is now a static distractor. Same factors as seq_object_2.
# True MIST set: agent_x, agent_y, lamp, box_x, box_y.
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
reward_parents: [lamp, box_x, box_y]
reward: {kind: target, targets: {lamp: 0.5, box_x: -0.5, box_y: 0.5}}
seed: 0
draws: per_name
