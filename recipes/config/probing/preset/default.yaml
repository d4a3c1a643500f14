# @package _global_
# The config's own sizes: 11-18 minutes per seed for random, metra and mist on 2 shared CPU cores (measured) (32000 env
# steps and 1500 world-model updates per method; mist: 28800 library steps, 2304 scoring steps (3 candidates x 2
# hidden factors x 8 envs x 48 steps), 896 with the kept skill).
