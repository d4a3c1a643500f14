"""PPO (TorchRL's ``ClipPPOLoss`` and ``GAE``) on the MIST states of a trained MIST-WM world model.

    python recipes/mist_dreamer.py checkpoint.every=40000            # 1. a world model (its checkpoints)
    python recipes/mist_ppo.py policy.world_model=runs/<date>/<time>/checkpoints   # 2. PPO on its MIST states
    python recipes/mist_ppo.py policy.world_model=... policy.input=latent          # ... on the whole latent
    python recipes/mist_ppo.py policy.input=observation                            # ... on raw observations
    python recipes/mist_ppo.py preset=debug policy.input=observation               # seconds

The paper trains its reported DMC and Kitchen policies this way ("all methods use PPO"), with
the hyperparameters of its PPO table as this recipe's defaults. The loop: a TorchRL
``Collector`` runs the actor in the batched env, where :class:`~mist_torchrl.policies.mist_state.MistStateTransform`
filters the frozen world model online and writes the MIST states; ``VecNorm`` normalises the
policy input and the reward; each batch gets GAE advantages and ``ppo.epochs`` passes of
``ClipPPOLoss`` in minibatches. Evaluation runs the deterministic actor on fixed episodes next to
a random and (factored env) an oracle policy, as ``mist_dreamer.py`` does, and writes the same
result JSON.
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

from config_checks import CONFIG_DIR, in_run_folder, need, number, resolve_device, run_cli, run_job
from dreamer_builders import build_logger
from policy_utils import POLICY_OBS, finish, load_world_model, policy_run, validate_policy_config
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs import VecNorm
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from mist_torchrl import keys
from mist_torchrl.policies import mlp_actor, mlp_value
from mist_torchrl.training import seed_everything

PPO_CONFIG_DIR = CONFIG_DIR / "ppo"


def validate_ppo_config(cfg: DictConfig, *, check_world_model: bool = True) -> None:
    """Check every value the PPO recipe reads; raise :class:`ConfigError` on the first bad one
    (``check_world_model``: see :func:`policy_utils.validate_policy_config`)."""
    validate_policy_config(cfg, positive=("ppo.epochs", "ppo.minibatch_size"),
                           booleans=("policy.normalize_reward", "ppo.normalize_advantage"),
                           check_world_model=check_world_model)
    c = cfg.collector
    need(cfg.ppo.minibatch_size <= c.frames_per_batch, "ppo.minibatch_size", cfg.ppo.minibatch_size,
         f"must be at most collector.frames_per_batch={c.frames_per_batch}")
    number(cfg, "policy.reward_clip", 0.0, open_low=True)
    number(cfg, "ppo.clip_epsilon", 0.0, 1.0, open_low=True)
    for key in ("ppo.entropy_coef", "ppo.critic_coef"):
        number(cfg, key, 0.0)
    number(cfg, "ppo.gamma", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.gae_lambda", 0.0, 1.0)
    number(cfg, "ppo.lr", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.adam_eps", 0.0, 1.0, open_low=True)
    number(cfg, "ppo.max_grad_norm", 0.0, open_low=True)


@hydra.main(version_base="1.3", config_path="config/ppo", config_name="config")
def main(cfg: DictConfig) -> None:
    run_job(cfg, validate=validate_ppo_config, train=train)


def train(cfg: DictConfig, run_dir: Path | None = None) -> dict:
    """One PPO run (``run_dir``: default hydra's run folder); every env it builds is closed on the way out."""
    return in_run_folder(cfg, run_dir, _train)


def _train(cfg: DictConfig, envs: contextlib.ExitStack, run_dir: Path) -> dict:
    start = time.perf_counter()
    device = resolve_device(cfg)
    seed_everything(cfg.seed)
    c, p, o = cfg.collector, cfg.policy, cfg.ppo
    run = policy_run(cfg, envs, load_world_model(cfg, device))
    train_env = run.train_env
    if p.normalize_reward:
        train_env.append_transform(VecNorm(in_keys=[keys.REWARD], out_keys=["reward_norm"], new_api=True,
                                           decay=0.9999, reduce_batch_dims=True))
    net = {"in_key": POLICY_OBS, "in_dim": run.in_dim, "num_cells": p.num_cells, "depth": p.depth, "device": device}
    actor = mlp_actor(action_spec=train_env.action_spec, **net)
    critic = mlp_value(**net)
    advantage = GAE(gamma=o.gamma, lmbda=o.gae_lambda, value_network=critic, average_gae=False)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=o.clip_epsilon, entropy_coeff=o.entropy_coef,
                       critic_coeff=o.critic_coef, normalize_advantage=o.normalize_advantage, loss_critic_type="l2")
    if p.normalize_reward:
        advantage.set_keys(reward="reward_norm")
        loss.set_keys(reward="reward_norm")
    optimizer = torch.optim.Adam(loss.parameters(), lr=o.lr, eps=o.adam_eps)
    buffer = ReplayBuffer(storage=LazyTensorStorage(c.frames_per_batch, device=device),
                          sampler=SamplerWithoutReplacement(), batch_size=o.minibatch_size)
    logger = build_logger(cfg, run_dir)

    frames, updates, metrics = 0, 0, {}
    collector = Collector(train_env, actor, frames_per_batch=c.frames_per_batch, total_frames=c.total_frames,
                          policy_device=device, env_device="cpu", storing_device=device)
    pbar = tqdm(total=c.total_frames, unit="frame", disable=not cfg.logger.progress, dynamic_ncols=True)
    try:
        for data in collector:
            frames += data.numel()
            if p.normalize_reward:  # the paper's reward clipping, in standard deviations
                data["next", "reward_norm"] = data["next", "reward_norm"].clamp(-p.reward_clip, p.reward_clip)
            for _ in range(o.epochs):
                with torch.no_grad():
                    advantage(data)
                buffer.extend(data.reshape(-1))
                for _ in range(c.frames_per_batch // o.minibatch_size):
                    terms = loss(buffer.sample())
                    (terms["loss_objective"] + terms["loss_critic"] + terms["loss_entropy"]).backward()
                    torch.nn.utils.clip_grad_norm_(loss.parameters(), o.max_grad_norm)
                    optimizer.step()
                    optimizer.zero_grad(set_to_none=True)
                    updates += 1
            collector.update_policy_weights_()
            metrics = {k: v.item() for k, v in terms.items() if k.startswith("loss_") or k == "entropy"}
            metrics.update(run.adapt(data))  # adapt.enabled: world-model updates on this batch
            run.after_batch(data, frames=frames, updates=updates, metrics=metrics, actor=actor, logger=logger,
                            pbar=pbar)
    finally:
        collector.shutdown()
        pbar.close()
    run.final_eval(actor, frames, logger)
    return finish(cfg, run, recipe="mist_ppo", run_dir=run_dir, frames=frames, updates=updates,
                      wall=time.perf_counter() - start, metrics=metrics)


if __name__ == "__main__":
    run_cli(sys.argv[1:], config_dir=PPO_CONFIG_DIR, validate=validate_ppo_config)
    main()
