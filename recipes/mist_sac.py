"""SAC (TorchRL's ``SACLoss``) on the MIST states of a trained MIST-WM world model.

    python recipes/mist_dreamer.py checkpoint.every=40000            # 1. a world model (its checkpoints)
    python recipes/mist_sac.py policy.world_model=runs/<date>/<time>/checkpoints   # 2. SAC on its MIST states
    python recipes/mist_sac.py policy.world_model=... policy.input=latent          # ... on the whole latent
    python recipes/mist_sac.py policy.input=observation env=metaworld env.task=reach   # ... on raw observations
    python recipes/mist_sac.py preset=debug policy.input=observation               # seconds

The paper trains its reported Meta-World and RoboSuite policies this way ("for Meta-World and
RoboSuite, they use SAC"), with its SAC table as this recipe's defaults. The loop: a TorchRL
``Collector`` (uniform random actions for ``collector.init_random_frames``) runs the actor in the
batched env, where :class:`~mist_torchrl.policies.mist_state.MistStateTransform` filters the frozen world
model online; transitions go to a ``ReplayBuffer``; after each batch, ``sac.utd_ratio`` updates
per env step of ``SACLoss`` (twin Q, learned temperature) with a ``SoftUpdate`` of the target
Q-networks. Evaluation and the result JSON are those of ``mist_ppo.py``.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))

from config_checks import CONFIG_DIR, in_run_folder, need, number, positive_int, resolve_device, run_cli, run_job
from dreamer_builders import build_logger
from policy_utils import POLICY_OBS, finish, load_world_model, policy_run, validate_policy_config
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import SACLoss, SoftUpdate

from mist_torchrl.policies import mlp_actor, mlp_qvalue
from mist_torchrl.training import seed_everything

SAC_CONFIG_DIR = CONFIG_DIR / "sac"


def validate_sac_config(cfg: DictConfig, *, check_world_model: bool = True) -> None:
    """Check every value the SAC recipe reads; raise :class:`ConfigError` on the first bad one
    (``check_world_model``: see :func:`policy_utils.validate_policy_config`)."""
    validate_policy_config(cfg, positive=("replay_buffer.size", "replay_buffer.batch_size", "sac.num_qvalue_nets"),
                           booleans=("sac.fixed_alpha",), check_world_model=check_world_model)
    positive_int(cfg, "collector.init_random_frames", minimum=0)
    rb = cfg.replay_buffer
    need(rb.size >= rb.batch_size, "replay_buffer.size", rb.size, f"must hold a batch (batch_size={rb.batch_size})")
    number(cfg, "sac.utd_ratio", 0.0, open_low=True)
    number(cfg, "sac.lr", 0.0, 1.0, open_low=True)
    number(cfg, "sac.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "sac.tau", 0.0, 1.0, open_low=True)
    number(cfg, "sac.alpha_init", 0.0, open_low=True)


@hydra.main(version_base="1.3", config_path="config/sac", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_sac_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """One SAC run (``run_dir``: default hydra's run folder); every env it builds is closed on the way out."""
    return in_run_folder(cfg, run_dir, _train)


def _train(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    c, p, s = cfg.collector, cfg.policy, cfg.sac
    run = policy_run(cfg, envs, load_world_model(cfg, device))
    train_env = run.train_env
    net = {"in_key": POLICY_OBS, "in_dim": run.in_dim, "num_cells": p.num_cells, "depth": p.depth, "device": device}
    actor = mlp_actor(action_spec=train_env.action_spec, **net)
    qvalue = mlp_qvalue(action_dim=int(train_env.action_spec.shape[-1]), **net)
    loss = SACLoss(actor, qvalue, num_qvalue_nets=s.num_qvalue_nets, loss_function="l2", alpha_init=s.alpha_init,
                   fixed_alpha=s.fixed_alpha, delay_qvalue=True)
    loss.make_value_estimator(gamma=s.gamma)
    target = SoftUpdate(loss, tau=s.tau)
    optimizer = torch.optim.Adam(loss.parameters(), lr=s.lr, betas=(0.9, 0.999))
    rb = cfg.replay_buffer
    buffer = ReplayBuffer(storage=LazyTensorStorage(rb.size, device=device), batch_size=rb.batch_size)
    logger = build_logger(cfg, run_dir)

    frames, updates, owed, metrics = 0, 0, 0.0, {}
    collector = Collector(train_env, actor, frames_per_batch=c.frames_per_batch, total_frames=c.total_frames,
                          init_random_frames=c.init_random_frames, policy_device=device, env_device="cpu",
                          storing_device=device)
    pbar = tqdm(total=c.total_frames, unit="frame", disable=not cfg.logger.progress, dynamic_ncols=True)
    try:
        for data in collector:
            frames += data.numel()
            buffer.extend(data.reshape(-1))
            if frames >= max(c.init_random_frames, rb.batch_size):
                owed += data.numel() * s.utd_ratio
                for _ in range(int(owed)):
                    terms = loss(buffer.sample())
                    (terms["loss_actor"] + terms["loss_qvalue"] + terms["loss_alpha"]).backward()
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                    target.step()
                    updates += 1
                owed -= int(owed)
                if updates:
                    metrics = {k: v.item() for k, v in terms.items() if k.startswith("loss_") or k == "alpha"}
                collector.update_policy_weights_()
            metrics.update(run.adapt(data))  # adapt.enabled: world-model updates on this batch
            run.after_batch(data, frames=frames, updates=updates, metrics=metrics, actor=actor, logger=logger,
                            pbar=pbar)
    finally:
        collector.shutdown()
        pbar.close()
    run.final_eval(actor, frames, logger)
    return finish(cfg, run, recipe="mist_sac", run_dir=run_dir, frames=frames, updates=updates,
                      wall=time.perf_counter() - start, metrics=metrics)


if __name__ == "__main__":
    run_cli(sys.argv[1:], config_dir=SAC_CONFIG_DIR, validate=validate_sac_config)
    main()
