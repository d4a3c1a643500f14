# The built-in factored POMDP (pure torch, known causal graph).
name: factored
task: default           # built-in spec: default | pixels | pair_reach | pair_lamp | distractors | chain
spec: null              # path of a spec YAML; overrides task when set
