# Task sequence "object", task 0 of 3 (then seq_object_2, seq_object_3; SEQUENCES["object"]):
# reach a goal fixed within the episode, with a controllable distractor (lamp,
# driven by both actions) and an uncontrollable one (noise). The box of the
# later tasks does not exist yet. draws: per_name keeps each factor's dynamics
# and look the same in every task of the sequence.
# True MIST set: agent_x, agent_y, goal_x, goal_y.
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
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 0
draws: per_name
