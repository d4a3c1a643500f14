# Probing scaffold (as the paper's probe scene places two cubes of different mass): two cubes that look
# the same and differ only in their mass, which is left out of the observation. A cube's mass shows only
# while the arm is lifted (lift >= -0.4) on that cube's side (cube a: agent_x >= -0.5, cube b: <= 0.5).
# lift starts low and moves slowly: uniform random actions random-walk it and rarely get it up within an
# episode, while a skill that holds the lift action gets there in about 40 steps. The masses are static,
# so once seen they can be remembered. True MIST set: agent_x, lift.
action_dim: 2
obs: {kind: vector, dim: 32}
episode_length: 200
factors:
  agent_x: {parents: [agent_x, "action:0"]}
  lift:    {parents: [lift, "action:1"], step: 0.025, init: [-1.0, -0.9]}
  mass_a:  {parents: [mass_a], static: true, observed: false, reveal: {lift: [-0.4, 1.0], agent_x: [-0.5, 1.0]}}
  mass_b:  {parents: [mass_b], static: true, observed: false, reveal: {lift: [-0.4, 1.0], agent_x: [-1.0, 0.5]}}
reward_parents: [agent_x, lift]
reward: {kind: target, targets: {agent_x: 0.5, lift: 0.8}}
seed: 0
