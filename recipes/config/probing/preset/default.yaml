# @package _global_
# The config's own sizes: 11-18 minutes per seed for random, metra and mist on 2 shared CPU cores (measured) (32000 env
# steps and 1500 world-model updates per method; mist on probe_mass: 28800 library steps, 2208 scoring steps (3
# candidates x 8 envs x 92 steps, mist.scoring=joint, mist.rollout_length=auto), 992 with the kept skill).
