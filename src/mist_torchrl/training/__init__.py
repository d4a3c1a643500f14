"""Training: the learner step, optimizer, replay buffer, collectors, compile, checkpoints and logger of a run."""

from mist_torchrl.training.checkpoint import (
                                              collector_state,
                                              load_checkpoint,
                                              load_collector_state,
                                              read_state_file,
                                              resolve_checkpoint,
                                              rng_state,
                                              save_checkpoint,
                                              set_rng_state,
)
from mist_torchrl.training.collectors import make_collector, merge_worker_rows, worker_envs
from mist_torchrl.training.compile import (
                                              REGIONAL_COMPILE,
                                              compile_networks,
                                              compile_regions,
                                              compile_workarounds,
                                              fill_spec_cache,
)
from mist_torchrl.training.learner import DreamerLearner
from mist_torchrl.training.logger import LOGGER_BACKENDS, make_logger
from mist_torchrl.training.optim import ForeachDreamerV3Optimizer, dreamer_param_groups, make_dreamer_optimizer
from mist_torchrl.training.record import TRACED, RunRecord
from mist_torchrl.training.replay import TRAJ_KEY, SharedFrames, replay_keys, sequence_replay_buffer
from mist_torchrl.training.stepper import (
                                              CheckedOptimizationStepper,
                                              NonFiniteLossError,
                                              check_finite,
                                              closing_env,
                                              seed_everything,
)

__all__ = [
    "LOGGER_BACKENDS",
    "REGIONAL_COMPILE",
    "TRACED",
    "TRAJ_KEY",
    "CheckedOptimizationStepper",
    "DreamerLearner",
    "ForeachDreamerV3Optimizer",
    "NonFiniteLossError",
    "RunRecord",
    "SharedFrames",
    "check_finite",
    "closing_env",
    "collector_state",
    "compile_networks",
    "compile_regions",
    "compile_workarounds",
    "dreamer_param_groups",
    "fill_spec_cache",
    "load_checkpoint",
    "load_collector_state",
    "make_collector",
    "make_dreamer_optimizer",
    "make_logger",
    "merge_worker_rows",
    "read_state_file",
    "replay_keys",
    "resolve_checkpoint",
    "rng_state",
    "save_checkpoint",
    "seed_everything",
    "sequence_replay_buffer",
    "set_rng_state",
    "worker_envs",
]
