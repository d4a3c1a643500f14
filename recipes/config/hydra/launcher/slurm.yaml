# @package hydra.launcher
# SLURM through hydra's submitit launcher (pip install -e ".[scale]"): one SLURM job per run of a sweep,
#   python recipes/mist_dreamer.py -m hydra/launcher=slurm hydra.launcher.partition=<yours> seed=0,1,2
# Sized for one mist_dreamer run: the learner on one GPU, collector.workers env workers on the CPUs next to it.
# Every field is submitit's (hydra_submitit_launcher's SlurmQueueConf); override any on the command line.
defaults:
  - submitit_slurm

partition: null          # your cluster's partition (required by most clusters)
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8         # the learner plus collector.workers env workers (8 covers workers=4 with room for the envs)
mem_gb: 32
timeout_min: 720         # 12 h; the paper budget's runs take ~0.3 h (Kitchen) to ~43 h (RoboSuite) on CPU (README)
array_parallelism: 64    # at most this many runs of one sweep at once
name: ${hydra.job.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
