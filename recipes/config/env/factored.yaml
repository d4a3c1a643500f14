# The built-in factored POMDP (pure torch, known causal graph).
name: factored
task: default           # built-in spec: default | pixels | pair_reach | pair_lamp | distractors | chain | probe_mass | probe_switch
spec: null              # path of a spec YAML; overrides task when set
distractors:            # irrelevant processes added to the observation and to state_factors (0: none)
  random_walks: 0
  oscillators: 0
  controllable: 0
  mode: append          # append | mix (vector observations; pixels draw markers)
