# @package _global_
# A shipped factored task sequence at the default network sizes, a quarter of the default budget per task:
# python recipes/mist_dreamer.py preset=sequence (three tasks of 10,000 steps: 12-25 minutes on 2 CPU cores, measured
# next to other trainings). sequence.prior=false: the baseline.
sequence:
  tasks: [seq_object_1, seq_object_2, seq_object_3]
collector:
  total_frames: 10000
eval:
  every: 2000
