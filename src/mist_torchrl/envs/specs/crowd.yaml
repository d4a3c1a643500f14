# A crowded reach: ten factors, four of them the task's. Two controllable distractors share the
# agent's actions (lamp moves with action 0, fan with action 1), one is static (shade), two are
# uncontrollable at different speeds (drift, gust), and a wide observation mixes all of them.
# Held out from tuning. True MIST set: agent_x, agent_y, goal_x, goal_y.
action_dim: 2
obs: {kind: vector, dim: 64}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  agent_y: {parents: [agent_y, "action:1"]}
  goal_x:  {parents: [goal_x], static: true, init: [-0.8, 0.8]}
  goal_y:  {parents: [goal_y], static: true, init: [-0.8, 0.8]}
  lamp:    {parents: [lamp, "action:0"]}
  fan:     {parents: [fan, "action:1"]}
  shade:   {parents: [shade], static: true}
  tint:    {parents: [tint], static: true}
  drift:   {parents: [drift], noise_std: 0.03}
  gust:    {parents: [gust], noise_std: 0.2}
reward_parents: [agent_x, agent_y, goal_x, goal_y]
reward: {kind: distance, pairs: [[agent_x, goal_x], [agent_y, goal_y]]}
seed: 3
